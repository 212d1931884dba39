"""The gated trace reader: how ``[ACT]`` reads the trace when ``IVLRConfig.trace_read`` is
``gated``.

Why a separate path: with the trace in the backbone's shared prefix, a tiny StackCube policy gave
the ~105 trace positions 0.7 of its ``[ACT]`` attention, fitted the demos' actions worse than its
no-trace twin and acted worse (issue 18). In the gated layout the backbone's action queries see
only the instruction — the no-trace computation — and this block adds what the trace says: one
cross-attention from each ``[ACT]`` state to the trace's last-layer states and a feed-forward,
each a residual branch whose output layer starts at zero (Flamingo's gated cross-attention
(Alayrac et al., 2022) with ControlNet's zero-initialised layers in place of its scalar gates).
At initialisation the block is the identity, so a model warm-started from its no-trace twin acts
exactly as the twin; the output layers get gradient from the first step and grow as far as the
trace helps the action loss. Scalar tanh gates at 0 did not: the branch behind a closed gate
gets no gradient, and on StackCube the gates wandered within ±1e-3 for 300 steps.
"""

from __future__ import annotations

import torch
from torch import nn


class GatedTraceReader(nn.Module):
    """``h + CrossAttn(h, trace)``, then ``+ FFN``; both branches' output layers start at 0."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.norm_query = nn.LayerNorm(hidden)
        self.norm_trace = nn.LayerNorm(hidden)
        self.attention = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(hidden)
        self.ff = nn.Sequential(nn.Linear(hidden, 2 * hidden), nn.GELU(), nn.Linear(2 * hidden, hidden))
        for layer in (self.attention.out_proj, self.ff[-1]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, h: torch.Tensor, trace: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        """``h`` (R, Q, d) each row's ``[ACT]`` states; ``trace`` (R, M, d) the trace states that
        row's queries read; ``pad`` (R, M) True where a row's trace is shorter than M."""
        kv = self.norm_trace(trace)
        read, _ = self.attention(self.norm_query(h), kv, kv, key_padding_mask=pad, need_weights=False)
        h = h + read
        return h + self.ff(self.norm_ff(h))

    @property
    def output_norms(self) -> tuple[float, float]:
        """Frobenius norms of the two output layers: how far the trace gets in (0: not at all)."""
        return tuple(float(layer.weight.detach().norm()) for layer in (self.attention.out_proj, self.ff[-1]))
