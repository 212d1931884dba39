"""Flow matching for keyframe latents: the velocity head, the training target and ODE samplers.

Rectified-flow convention (the paper's L_flow): x_τ = (1 − τ)·x0 + τ·x1 with x0 ~ N(0, I) and
x1 the clean latent, target velocity x1 − x0, sampling integrates dx/dτ = v from τ = 0 to 1.
The head sees the noisy latent tokens, the flow time and the backbone's hidden states at the
same positions (the multimodal context C); adaLN blocks inject the time as in DiT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn


@dataclass
class FlowHeadConfig:
    token_dim: int
    """Channels of one latent token (latent channels × patch²)."""
    cond_dim: int
    """Backbone hidden size."""
    hidden: int = 128
    depth: int = 2
    heads: int = 4

    def __post_init__(self) -> None:
        if self.hidden % self.heads:
            raise ValueError(f"FlowHeadConfig.hidden={self.hidden} must be divisible by heads={self.heads}")


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0, scale: float = 1000.0) -> torch.Tensor:
    """Sinusoidal embedding of times in [0, 1], multiplied by ``scale`` first (1000 as in
    diffusion models; Show-o2 embeds τ itself, ``scale=1``)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = scale * t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return emb if dim % 2 == 0 else torch.nn.functional.pad(emb, (0, 1))


class AdaLNBlock(nn.Module):
    """Transformer block whose norms are shifted/scaled/gated by the time embedding (DiT)."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(hidden, 4 * hidden), nn.GELU(), nn.Linear(4 * hidden, hidden))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(c)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.mlp(h)


class FlowHead(nn.Module):
    """v(τ, x_τ, C): predicts the velocity of every latent token of one keyframe."""

    def __init__(self, config: FlowHeadConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden
        self.x_in = nn.Linear(config.token_dim, h)
        self.c_in = nn.Linear(config.cond_dim, h)
        self.t_in = nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, h))
        self.blocks = nn.ModuleList(AdaLNBlock(h, config.heads) for _ in range(config.depth))
        self.norm_out = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.out = nn.Linear(h, config.token_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x_t (B, L, token_dim), t (B,), cond (B, L, cond_dim) → velocity (B, L, token_dim)."""
        temb = self.t_in(timestep_embedding(t, self.config.hidden).to(x_t.dtype))
        x = self.x_in(x_t) + self.c_in(cond)
        for block in self.blocks:
            x = block(x, temb)
        return self.out(self.norm_out(x))


def shift_time(t: torch.Tensor, shift: float | None) -> torch.Tensor:
    """Show-o2/SD3 time shift: spends more of the schedule at high noise when shift > 1.

    SD3 shifts the noise level σ = 1 − τ as σ' = sσ / (1 + (s − 1)σ); in this module's
    convention (τ = 0 is noise) that is τ' = τ / (τ + s(1 − τ)).
    """
    if shift is None or shift == 1.0:
        return t
    return t / (t + shift * (1 - t))


def noisy_latents(x1: torch.Tensor, generator: torch.Generator | None = None):
    """Sample (x0, τ, x_τ) for the flow loss; τ is logit-normal as in SD3 (mid-noise weighted)."""
    # drawn on the CPU (where the generator lives), then moved: reproducible on any device
    x0 = torch.randn(x1.shape, generator=generator).to(x1)
    tau = torch.sigmoid(torch.randn(x1.shape[0], generator=generator)).to(x1)
    x_tau = (1 - tau)[:, None, None] * x0 + tau[:, None, None] * x1
    return x0, tau, x_tau


def flow_loss(v_pred: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """L_flow = ‖v − (x1 − x0)‖² (mean over tokens and channels)."""
    return torch.mean((v_pred - (x1 - x0)) ** 2)


def ode_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    steps: int = 10,
    method: str = "euler",
    shift: float | None = None,
) -> torch.Tensor:
    """Integrate dx/dτ = velocity(x, τ) from τ = 0 (noise) to 1 with Euler or Heun steps."""
    if method not in ("euler", "heun"):
        raise ValueError(f"ode sampler method must be 'euler' or 'heun', got {method!r}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    grid = shift_time(torch.linspace(0.0, 1.0, steps + 1), shift)
    x = x0
    batch = x0.shape[0]
    for i in range(steps):
        t0, t1 = float(grid[i]), float(grid[i + 1])
        v0 = velocity(x, torch.full((batch,), t0, device=x.device))
        if method == "euler":
            x = x + (t1 - t0) * v0
        else:
            x_pred = x + (t1 - t0) * v0
            v1 = velocity(x_pred, torch.full((batch,), t1, device=x.device))
            x = x + (t1 - t0) * 0.5 * (v0 + v1)
    return x
