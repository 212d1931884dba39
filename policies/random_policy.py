"""Uniform random actions: the floor every success table should beat."""

from __future__ import annotations

import numpy as np

from ivlr_gym.contract import ACTION_DIM
from policies.base import ChunkedPolicy


class RandomPolicy(ChunkedPolicy):
    """Samples each action uniformly in [-1, 1]^7; reseeded per episode for reproducible tables."""

    uses_images = False

    def __init__(self, seed: int = 0, chunk_size: int = 1) -> None:
        super().__init__(chunk_size)
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def _reset_episode(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(self.seed if seed is None else [self.seed, seed])

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, (self.chunk_size, ACTION_DIM)).astype(np.float32)
