"""Picklable test policies (worker processes import this module by name)."""

import os

import numpy as np

from policies import RandomPolicy


class CountingPolicy(RandomPolicy):
    """Random policy that counts episodes, to prove resumed runs skip finished ones."""

    def __init__(self, seed: int = 0):
        super().__init__(seed)
        self.resets = 0

    def _reset_episode(self, seed):
        super()._reset_episode(seed)
        self.resets += 1


class CrashOnEpisode(RandomPolicy):
    """Kills its worker process in the episode whose seed is ``crash_seed``."""

    def __init__(self, crash_seed: int):
        super().__init__(0)
        self.crash_seed = crash_seed
        self.current = None

    def _reset_episode(self, seed):
        super()._reset_episode(seed)
        self.current = seed

    def predict_chunk(self, obs):
        if self.current == self.crash_seed:
            os._exit(3)
        return super().predict_chunk(obs)


class RaisesPolicy(RandomPolicy):
    def predict_chunk(self, obs):
        raise RuntimeError("policy bug")


class ImageChecker(RandomPolicy):
    """Chunks of 4 that read images: records whether each decode step saw a rendered image."""

    uses_images = True

    def __init__(self):
        super().__init__(0, chunk_size=4)
        self.saw = []

    def predict_chunk(self, obs):
        self.saw.append(bool(np.asarray(obs["image"]).any()))
        return super().predict_chunk(obs)


class FlakyPolicy(CountingPolicy):
    """Fails every episode while ``fail`` is set (a transient bug), then behaves."""

    def __init__(self, fail: bool):
        super().__init__()
        self.fail = fail

    def predict_chunk(self, obs):
        if self.fail:
            raise RuntimeError("transient failure")
        return super().predict_chunk(obs)


class HangsOnEpisode(RandomPolicy):
    """Blocks forever (a stand-in for a hung simulator step) in the episode whose seed is ``hang_seed``."""

    def __init__(self, hang_seed: int):
        super().__init__(0)
        self.hang_seed = hang_seed
        self.current = None

    def _reset_episode(self, seed):
        super()._reset_episode(seed)
        self.current = seed

    def predict_chunk(self, obs):
        if self.current == self.hang_seed:
            import time

            time.sleep(3600)
        return super().predict_chunk(obs)
