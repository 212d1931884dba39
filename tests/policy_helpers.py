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


class _OnEpisode(RandomPolicy):
    """Random, except that ``trigger()`` runs in the episode whose seed is ``target_seed``."""

    def __init__(self, target_seed: int):
        super().__init__(0)
        self.target_seed = target_seed
        self.current = None

    def _reset_episode(self, seed):
        super()._reset_episode(seed)
        self.current = seed

    def predict_chunk(self, obs):
        if self.current == self.target_seed:
            self.trigger()
        return super().predict_chunk(obs)

    def trigger(self) -> None:
        raise NotImplementedError


class CrashOnEpisode(_OnEpisode):
    """Kills its worker process in the target episode."""

    def trigger(self) -> None:
        os._exit(3)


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


class HangsOnEpisode(_OnEpisode):
    """Blocks (a stand-in for a hung simulator step) in the target episode."""

    def trigger(self) -> None:
        import time

        time.sleep(3600)


class DigestPolicy(RandomPolicy):
    """Its own trace generator, reading images, chunks of 3 drawn from its per-episode RNG; the
    record's ``extra["digest"]`` hashes every trace caption, decoded frame and chunk, so two runs
    agree only if each decode saw the same observation and RNG state."""

    uses_images = True

    def __init__(self):
        super().__init__(0, chunk_size=3)

    def _reset_episode(self, seed):
        import hashlib

        super()._reset_episode(seed)
        self._digest = hashlib.sha256()

    def generate_trace(self, obs):
        from ivlr_gym import Stage, Trace, decode_text

        words = [f"stage {int(i)}" for i in self._rng.integers(0, 100, 2)]
        self._digest.update(" ".join(words).encode())
        return Trace([Stage(w) for w in words], instruction=decode_text(obs["instruction"]))

    def predict_chunk(self, obs):
        self._digest.update(np.ascontiguousarray(obs["image"]).tobytes())
        self._digest.update(np.ascontiguousarray(obs["trace_text"]).tobytes())
        chunk = super().predict_chunk(obs)
        self._digest.update(chunk.tobytes())
        return chunk

    def episode_extra(self):
        return {"digest": self._digest.hexdigest()}
