"""The trace reset hook: generate a trace once per episode, cache it, put it in every obs."""

from __future__ import annotations

import time
from typing import Any, Callable, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ivlr_gym.contract import CAPTION_BYTES
from ivlr_gym.errors import TraceGeneratorError
from ivlr_gym.trace import KEYFRAME_MASK_KEY, KEYFRAMES_KEY, OBS_KEYS, STAGE_MASK_KEY, TEXT_KEY, Trace, find_wrapper

TraceGenerator = Union[Callable[[dict], Trace], Any]
"""A callable ``obs -> Trace`` or an object with ``generate_trace(obs) -> Trace``."""


def trace_spaces(max_stages: int, keyframe_size: tuple[int, int]) -> dict[str, spaces.Space]:
    h, w = keyframe_size
    return {
        TEXT_KEY: spaces.Box(0, 255, (max_stages, CAPTION_BYTES), np.uint8),
        KEYFRAMES_KEY: spaces.Box(0, 255, (max_stages, h, w, 3), np.uint8),
        STAGE_MASK_KEY: spaces.Box(0, 1, (max_stages,), np.int8),
        KEYFRAME_MASK_KEY: spaces.Box(0, 1, (max_stages,), np.int8),
    }


def generator_name(generator: TraceGenerator) -> str:
    return getattr(generator, "__qualname__", None) or type(generator).__name__


class TraceWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Calls ``trace_generator`` at every ``reset()`` and adds the cached trace to each obs.

    Adds ``trace_text`` (S, 128) UTF-8, ``trace_keyframes`` (S, h, w, 3),
    ``trace_stage_mask`` (S,) and ``trace_keyframe_mask`` (S,) with S = ``max_stages``;
    ``info`` of the reset carries the :class:`~ivlr_gym.trace.Trace` (``info["trace"]``) and
    the generation time (``info["trace_seconds"]``). Stages past ``max_stages`` are dropped and
    counted in ``info["trace_dropped_stages"]``.

    Example:
        >>> import numpy as np, gymnasium as gym
        >>> from ivlr_gym.trace import Trace, Stage
        >>> class Plan:
        ...     def generate_trace(self, obs):
        ...         return Trace([Stage("grasp the cube"), Stage("lift it")])
        >>> # env = TraceWrapper(gym.make("IVLR-ManiSkill-PickCube-v0"), Plan(), max_stages=4)
    """

    def __init__(
        self,
        env: gym.Env,
        trace_generator: TraceGenerator,
        max_stages: int = 8,
        keyframe_size: tuple[int, int] | int = (64, 64),
    ) -> None:
        # The generator is left out of the recorded args: gymnasium compares recorded wrapper
        # args when it rebuilds an env from its spec, and a copied generator never compares
        # equal. gym.make passes the generator to the entry point through the spec's kwargs.
        gym.utils.RecordConstructorArgs.__init__(self, max_stages=max_stages, keyframe_size=keyframe_size)
        gym.Wrapper.__init__(self, env)
        if isinstance(keyframe_size, int):
            keyframe_size = (keyframe_size, keyframe_size)
        if max_stages < 1:
            raise ValueError(f"max_stages must be >= 1, got {max_stages}")
        if not (callable(trace_generator) or hasattr(trace_generator, "generate_trace")):
            raise TypeError(
                f"trace_generator {generator_name(trace_generator)} is neither callable nor has "
                "generate_trace(obs) -> Trace"
            )
        base = env.observation_space
        if not isinstance(base, spaces.Dict):
            raise TypeError(f"TraceWrapper needs a Dict observation space, got {type(base).__name__}")
        clash = sorted(set(base.spaces) & set(OBS_KEYS))
        if clash:
            raise ValueError(f"observation already has trace keys {clash}: is the env wrapped twice?")
        self.trace_generator = trace_generator
        self.max_stages = int(max_stages)
        self.keyframe_size = (int(keyframe_size[0]), int(keyframe_size[1]))
        self.observation_space = spaces.Dict({**base.spaces, **trace_spaces(self.max_stages, self.keyframe_size)})
        self._trace: Trace | None = None
        self._arrays: dict[str, np.ndarray] | None = None

    @property
    def trace(self) -> Trace | None:
        """The trace cached for the current episode."""
        return self._trace

    def generate(self, obs: dict[str, np.ndarray]) -> Trace:
        gen = self.trace_generator
        fn = gen.generate_trace if hasattr(gen, "generate_trace") else gen
        try:
            trace = fn(obs)
        except Exception as exc:
            raise TraceGeneratorError(
                f"trace generator {generator_name(gen)} raised {type(exc).__name__}: {exc}"
            ) from exc
        if not isinstance(trace, Trace):
            raise TraceGeneratorError(
                f"trace generator {generator_name(gen)} returned {type(trace).__name__}, expected ivlr_gym.Trace"
            )
        return trace

    def set_trace(self, trace: Trace) -> None:
        """Replace the cached trace (replanning, stress tests); later obs carry the new one."""
        if not isinstance(trace, Trace):
            raise TypeError(f"set_trace expects an ivlr_gym.Trace, got {type(trace).__name__}")
        self._trace = trace
        self._arrays = trace.to_obs(self.max_stages, self.keyframe_size)

    def trace_obs(self) -> dict[str, np.ndarray]:
        """The observation entries of the cached trace (fresh arrays)."""
        if self._arrays is None:
            raise RuntimeError("call reset() first: no trace is cached yet")
        return {key: value.copy() for key, value in self._arrays.items()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        start = time.perf_counter()
        trace = self.generate(obs)
        info["trace_seconds"] = time.perf_counter() - start
        try:
            self.set_trace(trace)
        except Exception as exc:
            raise TraceGeneratorError(
                f"trace generator {generator_name(self.trace_generator)} returned a malformed "
                f"trace: {type(exc).__name__}: {exc}"
            ) from exc
        info["trace"] = trace
        info["trace_dropped_stages"] = max(len(trace) - self.max_stages, 0)
        return self._with_trace(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._with_trace(obs), reward, terminated, truncated, info

    def _with_trace(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**obs, **self.trace_obs()}  # fresh arrays per step: callers may write into obs


def find_trace_wrapper(env: gym.Env) -> TraceWrapper | None:
    """The TraceWrapper in ``env``'s wrapper chain, if any."""
    return find_wrapper(env, TraceWrapper)
