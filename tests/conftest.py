"""Shared fixtures. Real simulators are expensive to create (LIBERO ≈ 5 s, ManiSkill ≈ 3 s),
so env fixtures are module-scoped and tests reset them with explicit episode options."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym
from ivlr_gym.envs.base import EpisodeSpec, SuiteEnv
from ivlr_gym.trace import Stage, Trace


class FakeSuiteEnv(SuiteEnv):
    """A pure-numpy adapter for unit tests of wrapper/evaluator logic only.

    Success after ``success_at`` steps; the image encodes the step count so tests can tell
    fresh renders from skipped ones. Never a stand-in for the real suites' tests.
    """

    suite = "Fake"
    has_wrist = False

    def __init__(
        self,
        success_at: int = 5,
        max_episode_steps: int = 10,
        tasks: int = 2,
        success_until: int | None = None,
        success_rule: str | None = None,
    ):
        super().__init__(
            [f"task{i}" for i in range(tasks)], None, (16, 16), max_episode_steps, success_rule=success_rule
        )
        self.success_at = success_at
        self.success_until = success_until  # success holds on steps [success_at, success_until): done, then undone
        self.renders = 0

    def _instruction(self, task_id: int) -> str:
        return f"do fake task {task_id}"

    def _reset_backend(self, episode: EpisodeSpec) -> None:
        self.t = 0

    def _backend_step(self, action: np.ndarray) -> None:
        self.t += 1

    def _proprio(self) -> np.ndarray:
        return np.full(8, self.t, np.float32)

    def _render(self) -> dict[str, np.ndarray]:
        self.renders += 1
        return {"image": np.full((16, 16, 3), self.t % 256, np.uint8)}

    def _success(self) -> bool:
        return self.t >= self.success_at and (self.success_until is None or self.t < self.success_until)

    def _perturb_eef(self, delta: np.ndarray) -> np.ndarray:
        return delta


class ListTraceGenerator:
    """Returns a fixed trace whose first keyframe is the observation image."""

    def __init__(self, n: int = 3):
        self.n = n
        self.calls = 0

    def generate_trace(self, obs):
        self.calls += 1
        stages = [Stage(f"stage {i}: grasp the cube", keyframe=np.array(obs["image"])) for i in range(self.n)]
        return Trace(stages, instruction=ivlr_gym.decode_text(obs["instruction"]))


@pytest.fixture
def fake_env() -> FakeSuiteEnv:
    return FakeSuiteEnv()


@pytest.fixture(scope="module")
def stackcube_env():
    env = gym.make("IVLR-ManiSkill-StackCube-v0", wrist=False)
    yield env
    env.close()


@pytest.fixture(scope="module")
def libero_long_env():
    env = gym.make("IVLR-LiberoLong-v0", task_id=0)
    yield env
    env.close()
