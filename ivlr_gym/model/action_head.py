"""The ``[ACT]`` head: hidden state → a chunk of K actions, and everything about its units.

One home for the action chunk: the MLP, the training actions' μ/σ it predicts in units of
(saved with it), the L1 loss against a normalised target (paper §3.5, ``L_action``) and the
de-normalisation of a decoded chunk. Entries named binary (the gripper, when the config asks)
are logits instead: a logistic loss on the target's sign, decoded to exactly ±1. It is an
``nn.Sequential`` so the MLP's parameters keep the names checkpoints store
(``action_head.0.weight`` …).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn


class ActionHead(nn.Sequential):
    """MLP on the ``[ACT]`` position's hidden state, in units of the training actions' μ/σ."""

    def __init__(self, hidden: int, chunk_size: int, action_dim: int, binary_dims: Sequence[int] = ()) -> None:
        super().__init__(nn.Linear(hidden, 2 * hidden), nn.GELU(), nn.Linear(2 * hidden, chunk_size * action_dim))
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.register_buffer("binary", torch.zeros(action_dim, dtype=torch.bool), persistent=False)
        self.set_binary(binary_dims)
        self.register_buffer("mean", torch.zeros(action_dim))
        self.register_buffer("std", torch.ones(action_dim))

    def set_binary(self, dims: Sequence[int]) -> None:
        """Which entries are two-way choices (from the config, not stored with the weights)."""
        self.binary.zero_()
        self.binary[list(dims)] = True

    def set_stats(self, mean: Sequence[float], std: Sequence[float]) -> None:
        """μ/σ of the training actions; targets are normalised and predictions de-normalised with them."""
        self.mean.copy_(torch.as_tensor(np.asarray(mean, dtype=np.float32)))
        self.std.copy_(torch.as_tensor(np.asarray(std, dtype=np.float32)).clamp_min(1e-6))

    def loss(self, hidden: torch.Tensor, actions: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """L_action: mean L1 between the chunks of ``hidden`` (n, d) and the normalised target
        ``actions`` (n, K, A), steps marked in ``pad`` (n, K) (past the episode end) left out;
        binary entries add their logistic loss on ``actions > 0`` to the same mean."""
        pred = self(hidden).reshape(-1, self.chunk_size, self.action_dim).float()
        target = (actions.float() - self.mean) / self.std
        per_entry = torch.abs(pred - target)
        if self.binary.any():
            closes = (actions.float() > 0).float()
            logistic = nn.functional.binary_cross_entropy_with_logits(pred, closes, reduction="none")
            per_entry = torch.where(self.binary, logistic, per_entry)
        keep = (~pad)[..., None].expand_as(pred)
        return per_entry[keep].mean()

    def decode(self, hidden: torch.Tensor) -> np.ndarray:
        """(d,) hidden state of one ``[ACT]`` → the (K, A) chunk in the env's units."""
        chunk = self(hidden).reshape(self.chunk_size, self.action_dim).float()
        # de-normalise in float32 whatever the model's dtype: in bf16 the statistics and the sum
        # would round to 8 significant bits (≈ 0.4 % of an action)
        out = chunk * self.std.float() + self.mean.float()
        out = torch.where(self.binary, torch.where(chunk > 0, 1.0, -1.0), out)
        return out.cpu().numpy()


def pad_chunk(actions: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """A (≤ K, A) chunk → (K, A) with the last action repeated, and the padding mask."""
    actions = np.asarray(actions, dtype=np.float32)
    if len(actions) == 0:
        raise ValueError("an action target needs at least one action")
    n = min(len(actions), chunk)
    out = np.repeat(actions[n - 1 : n], chunk, axis=0)
    out[:n] = actions[:n]
    pad = np.arange(chunk) >= n
    return out, pad
