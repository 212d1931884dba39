"""The policy protocol every evaluator in ivlr-gym talks to, and a base class with a chunk queue.

A policy is anything with ``reset(seed=None)``, ``act(obs) -> action`` (7-D, the harness
convention) and stable-baselines3's ``predict``, so
``stable_baselines3.common.evaluation.evaluate_policy`` works unchanged. Optional hooks:

* ``generate_trace(obs) -> Trace`` — the policy is its own trace generator;
* ``bind(env)`` — privileged policies (scripted experts) get the env they act in; evaluate()
  calls it in every worker process;
* ``needs_images() -> bool`` — whether the *next* ``act`` reads camera images; the
  evaluator skips rendering on steps where it returns False.
"""

from __future__ import annotations

import inspect
from collections import deque
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ivlr_gym.contract import ACTION_DIM


@runtime_checkable
class Policy(Protocol):
    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...


class ChunkedPolicy:
    """Base class: ``predict_chunk`` returns (K, 7) actions; ``act`` hands them out one by one.

    The queue is cleared on ``reset`` together with anything a subclass caches per episode
    (override ``_reset_episode``), so no action of one episode leaks into the next.
    """

    uses_images: bool = True
    """Whether ``predict_chunk`` reads ``image``/``wrist_image`` (False lets envs skip rendering)."""

    def __init__(self, chunk_size: int = 1, temporal_ensemble: float | None = None) -> None:
        """``temporal_ensemble``: ACT's temporal ensembling (Zhao et al. 2023) with this weight
        decay ``m`` (ACT: 0.01): a chunk is decoded on every step and the action executed is the
        mean of every live chunk's prediction for that step, weighted ``exp(-m·i)`` with ``i = 0``
        the oldest. None: execute ``chunk_size`` actions of each chunk, open loop."""
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        if temporal_ensemble is not None:
            if isinstance(temporal_ensemble, bool) or not isinstance(temporal_ensemble, (int, float)):
                raise ValueError(f"temporal_ensemble must be a number >= 0 or None, got {temporal_ensemble!r}")
            if not temporal_ensemble >= 0:
                raise ValueError(f"temporal_ensemble must be >= 0 (ACT uses 0.01), got {temporal_ensemble}")
        self.chunk_size = int(chunk_size)
        self.temporal_ensemble = temporal_ensemble
        self._queues: dict[int, deque[np.ndarray]] = {}
        self._live_chunks: dict[int, list[np.ndarray]] = {}
        self._slot_aware = "slot" in inspect.signature(self.predict_chunk).parameters

    def __deepcopy__(self, memo: dict) -> "ChunkedPolicy":
        """Shared, not copied: gymnasium deep-copies ``env.spec`` kwargs (where a policy passed
        as ``trace_generator`` lives) on every ``env.spec`` access and re-make; copying a model
        there would cost memory and split per-episode state (RNG, caches) between copies."""
        return self

    # ---- subclass hooks -------------------------------------------------------------------
    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(K, 7) actions for ``obs``; policies with per-env caches take ``slot`` too."""
        raise NotImplementedError

    def _reset_episode(self, seed: int | None) -> None:
        """Drop per-episode caches (traces, plans)."""

    def _reset_slot(self, slot: int) -> None:
        """One env of a batch (SB3 VecEnv) starts a new episode: drop that slot's caches."""

    # ---- protocol -------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        self._queues.clear()
        self._live_chunks.clear()
        self._reset_episode(seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._act(obs, slot=0)

    def needs_images(self) -> bool:
        return self.uses_images and (self.temporal_ensemble is not None or not self._queues.get(0))

    def _chunk(self, obs: dict[str, np.ndarray], slot: int) -> np.ndarray:
        chunk = self.predict_chunk(obs, slot) if self._slot_aware else self.predict_chunk(obs)
        chunk = np.asarray(chunk, dtype=np.float32).reshape(-1, ACTION_DIM)
        if len(chunk) == 0:
            raise RuntimeError(f"{type(self).__name__}.predict_chunk returned an empty chunk")
        return chunk

    def _act(self, obs: dict[str, np.ndarray], slot: int) -> np.ndarray:
        if self.temporal_ensemble is not None:
            return self._ensembled_act(obs, slot)
        queue = self._queues.setdefault(slot, deque())
        if not queue:
            queue.extend(self._chunk(obs, slot)[: self.chunk_size])
        return queue.popleft()

    def _ensembled_act(self, obs: dict[str, np.ndarray], slot: int) -> np.ndarray:
        """One new chunk per step; each live chunk's row for this step, oldest first, averaged."""
        live = self._live_chunks.setdefault(slot, [])
        live.append(self._chunk(obs, slot))
        rows = np.stack([chunk[0] for chunk in live])
        weights = np.exp(-self.temporal_ensemble * np.arange(len(rows)))
        action = (weights[:, None] * rows).sum(0) / weights.sum()
        self._live_chunks[slot] = [chunk[1:] for chunk in live if len(chunk) > 1]
        return action.astype(np.float32)

    def _drop_slot(self, slot: int) -> None:
        self._queues.pop(slot, None)
        self._live_chunks.pop(slot, None)
        self._reset_slot(slot)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's interface; a leading batch axis (VecEnv) gets one queue per env."""
        batched = np.asarray(observation["state"]).ndim == 2
        if not batched:
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self._drop_slot(0)
            return self._act(observation, slot=0), state
        n = len(observation["state"])
        starts = np.zeros(n, bool) if episode_start is None else np.asarray(episode_start, bool)
        actions = []
        for i in range(n):
            if starts[i]:
                self._drop_slot(i)
            actions.append(self._act({k: v[i] for k, v in observation.items()}, slot=i))
        return np.stack(actions), state
