"""Flow matching for keyframe latents: the velocity head, the training target and ODE samplers.

Rectified-flow convention (the paper's L_flow): x_τ = (1 − τ)·x0 + τ·x1 with x0 ~ N(0, I) and
x1 the clean latent, target velocity x1 − x0, sampling integrates dx/dτ = v from τ = 0 to 1.
The head sees the noisy latent tokens, the flow time and the backbone's hidden states at the
same positions (the multimodal context C); adaLN blocks inject the time as in DiT.

:class:`KeyframeFlowHead` is what the model's loss and trace generation ask of a flow head,
whichever the config names: this module's per-keyframe :class:`FlowHead`, or Show-o2's head
over the whole sequence (:class:`~ivlr_gym.model.showo2.SequenceFlowHead`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import torch
from torch import nn

if TYPE_CHECKING:
    from ivlr_gym.model.config import IVLRConfig
    from ivlr_gym.model.sequence import PackedBatch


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


class KeyframeFlowHead(nn.Module, ABC):
    """A flow head behind the one interface the model uses, so the model's loss and trace
    generation never ask which head is configured. ``time`` is the model's time embedder (the one this head
    type builds, :meth:`time_embedder`), which a head may condition on."""

    @classmethod
    @abstractmethod
    def time_embedder(cls, config: "IVLRConfig", hidden: int) -> nn.Module:
        """τ (n,) → (n, hidden) timestep tokens for the backbone, as this head type pairs with."""

    @classmethod
    @abstractmethod
    def from_config(
        cls, config: "IVLRConfig", hidden: int, token_dim: int, grid: int, channels: int
    ) -> "KeyframeFlowHead":
        """The head of ``config`` for a backbone of width ``hidden`` and ``grid`` × ``grid``
        latent tokens of ``token_dim`` = ``channels`` × patch² channels."""

    @abstractmethod
    def velocity(
        self,
        hidden: torch.Tensor,
        batch: "PackedBatch",
        x_tau: torch.Tensor,
        tau: torch.Tensor,
        time: nn.Module,
        past: int = 0,
        cache=None,
    ) -> torch.Tensor:
        """Velocities (N, n_img, token_dim) of the batch's noisy blocks (``batch.noisy``), whose
        latents are ``x_tau`` (N, n_img, token_dim) at flow times ``tau`` (N,); ``hidden`` (B, L, d)
        the backbone's states of ``batch``, after ``past`` positions held in ``cache`` (the head's
        own, :meth:`new_cache`) while a trace is generated."""

    def new_cache(self):
        """The head's own KV cache for trace generation; None: it reads the backbone's states only."""
        return None

    def extend_cache(self, hidden: torch.Tensor, batch: "PackedBatch", time: nn.Module, past: int, cache) -> None:
        """Keep the head's own cache in step with positions the backbone has just run."""


class TimestepTokens(nn.Sequential):
    """τ → the backbone's timestep token: a sinusoid of 1000·τ, then an MLP."""

    def __init__(self, hidden: int) -> None:
        super().__init__(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.hidden = hidden

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return super().forward(timestep_embedding(tau, self.hidden).to(self[0].weight.dtype))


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


class FlowHead(KeyframeFlowHead):
    """v(τ, x_τ, C): predicts the velocity of every latent token of one keyframe, from the
    backbone's states at that keyframe's noisy block (C)."""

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

    @classmethod
    def time_embedder(cls, config: "IVLRConfig", hidden: int) -> nn.Module:
        return TimestepTokens(hidden)

    @classmethod
    def from_config(cls, config: "IVLRConfig", hidden: int, token_dim: int, grid: int, channels: int) -> "FlowHead":
        return cls(FlowHeadConfig(token_dim, hidden, config.flow_hidden, config.flow_depth, config.flow_heads))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x_t (B, L, token_dim), t (B,), cond (B, L, cond_dim) → velocity (B, L, token_dim)."""
        temb = self.t_in(timestep_embedding(t, self.config.hidden).to(x_t.dtype))
        x = self.x_in(x_t) + self.c_in(cond)
        for block in self.blocks:
            x = block(x, temb)
        return self.out(self.norm_out(x))

    def velocity(
        self, hidden: torch.Tensor, batch: "PackedBatch", x_tau: torch.Tensor, tau: torch.Tensor, time: nn.Module,
        past: int = 0, cache=None,
    ) -> torch.Tensor:  # fmt: skip
        cond = hidden[batch.noisy].reshape(*x_tau.shape[:2], hidden.shape[-1])
        return self(x_tau, tau, cond)


def shift_time(t: torch.Tensor, shift: float | None) -> torch.Tensor:
    """Show-o2/SD3 time shift: spends more of the schedule at high noise when shift > 1.

    SD3 shifts the noise level σ = 1 − τ as σ' = sσ / (1 + (s − 1)σ); in this module's
    convention (τ = 0 is noise) that is τ' = τ / (τ + s(1 − τ)).
    """
    if shift is None or shift == 1.0:
        return t
    return t / (t + shift * (1 - t))


def interpolate(x0: torch.Tensor, x1: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_τ = τ·x1 + (1 − τ)·x0 of (N, L, C) latents at times τ (N,)."""
    t = tau[:, None, None]
    return t * x1 + (1 - t) * x0


def noisy_latents(x1: torch.Tensor, generator: torch.Generator | None = None):
    """Sample (x0, τ, x_τ) for the flow loss; τ is logit-normal as in SD3 (mid-noise weighted)."""
    # drawn on the CPU (where the generator lives), then moved: reproducible on any device
    x0 = torch.randn(x1.shape, generator=generator).to(x1)
    tau = torch.sigmoid(torch.randn(x1.shape[0], generator=generator)).to(x1)
    return x0, tau, interpolate(x0, x1, tau)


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
