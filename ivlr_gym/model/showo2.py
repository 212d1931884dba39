"""Show-o2's image and flow parts, rebuilt on transformers' classes so its weights load as they are.

Show-o2 (showlab/Show-o, ``show-o2/``, Apache-2.0) embeds every image *latent* twice — a
patch projection for generation, and a semantic path (patch projection, position embedding,
a SigLIP encoder with its last layer removed) — and fuses both; each image block opens with a
timestep token; and its flow head is a second transformer that runs over the *whole* sequence
with the same attention mask, its norms shifted/scaled/gated by the flow time at image
positions only (adaLN). Module and parameter names below are Show-o2's, so the released
checkpoint maps onto them by prefix alone (:mod:`ivlr_gym.model.convert_showo2`).

One layout detail matters for loading trained weights: the head's ``p·p·c`` outputs of token
``k`` are the velocities of latent pixels ``4k … 4k+3`` in raster order (Show-o2's unpatchify),
not of the 2 × 2 patch that token ``k`` embedded. :func:`head_output_permutation` maps them to
this package's token layout.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

from ivlr_gym.model.config import SemanticConfig, SequenceHeadConfig
from ivlr_gym.model.flow import KeyframeFlowHead, timestep_embedding
from ivlr_gym.model.sequence import KIND_IMAGE, KIND_TIME, attention_allowed

if TYPE_CHECKING:
    from ivlr_gym.model.config import IVLRConfig
    from ivlr_gym.model.sequence import PackedBatch


class PatchEmbed(nn.Module):
    """(N, C, H, W) latents → (N, (H/p)·(W/p), d) by a stride-p convolution (tokens in raster order)."""

    def __init__(self, channels: int, dim: int, patch: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, dim, kernel_size=patch, stride=patch)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        return self.proj(latents).flatten(2).transpose(1, 2)


class DualPathImageEmbedder(nn.Module):
    """Show-o2's image embedding: fusion of a generation patch path and a semantic SigLIP path."""

    def __init__(self, channels: int, patch: int, hidden: int, semantic: SemanticConfig) -> None:
        super().__init__()
        from transformers import SiglipVisionConfig
        from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm
        from transformers.models.siglip.modeling_siglip import SiglipEncoder

        self.image_embedder_gen = PatchEmbed(channels, hidden, patch)
        self.image_embedder_und = PatchEmbed(channels, semantic.width, patch)
        self.position_embedding = nn.Embedding(semantic.positions, semantic.width)
        siglip = SiglipVisionConfig(
            hidden_size=semantic.width,
            intermediate_size=semantic.intermediate,
            num_hidden_layers=semantic.layers,
            num_attention_heads=semantic.heads,
            hidden_act="gelu_pytorch_tanh",
            layer_norm_eps=1e-6,
        )
        siglip._attn_implementation = "sdpa"
        self.und_trans = SiglipEncoder(siglip)
        both = semantic.width + hidden
        self.fusion_proj = nn.Sequential(
            Qwen2RMSNorm(both, eps=1e-6), nn.Linear(both, hidden), nn.GELU(), nn.Linear(hidden, hidden)
        )

    def positions(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """(1, grid_h·grid_w, width) position embeddings; bicubic resize for another grid."""
        table = self.position_embedding.weight
        n = table.shape[0]
        if grid_h * grid_w == n:
            return table[None]
        side = math.isqrt(n)
        grid = table.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        grid = nn.functional.interpolate(grid.float(), size=(grid_h, grid_w), mode="bicubic", align_corners=False)
        return grid.to(table.dtype).permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)

    def semantic_features(self, latents: torch.Tensor) -> torch.Tensor:
        """(N, tokens, width): the semantic path alone (the und_trans output)."""
        x = self.image_embedder_und(latents)
        p = self.image_embedder_und.proj.stride[0]
        x = x + self.positions(latents.shape[-2] // p, latents.shape[-1] // p)
        return self.und_trans(inputs_embeds=x).last_hidden_state

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        und = self.semantic_features(latents)
        gen = self.image_embedder_gen(latents)
        return self.fusion_proj(torch.cat([und, gen], dim=-1))


class TimestepMLP(nn.Module):
    """Sinusoid of τ ∈ [0, 1] (unscaled, cos then sin) → MLP, Show-o2's ``TimestepEmbedder``."""

    def __init__(self, dim: int, frequency_dim: int = 256) -> None:
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        dtype = self.mlp[0].weight.dtype  # τ in the weights' dtype first, as the model has always fed it
        freq = timestep_embedding(tau.reshape(-1).to(dtype), self.frequency_dim, scale=1.0)
        return self.mlp(freq.to(dtype))


class TimeEmbedder(nn.Module):
    """τ → the flow head's adaLN condition (``time_embed``) and the backbone's timestep token
    (``time_embed_proj`` of it, when the widths differ)."""

    def __init__(self, cond_dim: int, hidden: int, frequency_dim: int = 256) -> None:
        super().__init__()
        self.time_embed = TimestepMLP(cond_dim, frequency_dim)
        self.time_embed_proj = nn.Linear(cond_dim, hidden) if cond_dim != hidden else nn.Identity()

    def condition(self, tau: torch.Tensor) -> torch.Tensor:
        return self.time_embed(tau)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return self.time_embed_proj(self.time_embed(tau))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return (x.float() * (1 + scale.float()) + shift.float()).to(x.dtype)


def _per_position(values: torch.Tensor, owner: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """(n_blocks, k) → (B, L, k): each position takes its block's row, others ``identity``."""
    if values.shape[0] == 0:  # no image block among these positions (e.g. one text token)
        return identity.to(values.dtype).expand(*owner.shape, -1)
    picked = values[owner.clamp_min(0)]
    return torch.where((owner >= 0)[..., None], picked, identity.to(picked.dtype))


class ModulatedBlock(nn.Module):
    """Pre-norm attention + SwiGLU block whose norms are modulated at image positions only."""

    def __init__(self, config, layer_idx: int) -> None:
        super().__init__()
        from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm
        from transformers.models.qwen3.modeling_qwen3 import Qwen3Attention, Qwen3MLP

        h = config.hidden_size
        self.self_attn = Qwen3Attention(config, layer_idx)
        self.self_attn.q_norm.variance_epsilon = 1e-6  # Show-o2's q/k RMSNorm keeps its default eps
        self.self_attn.k_norm.variance_epsilon = 1e-6
        self.mlp = Qwen3MLP(config)
        self.input_layernorm = Qwen2RMSNorm(h, eps=config.rms_norm_eps)
        self.post_attention_layernorm = Qwen2RMSNorm(h, eps=config.rms_norm_eps)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(h, 6 * h))
        nn.init.zeros_(self.adaLN_modulation[1].weight)
        nn.init.zeros_(self.adaLN_modulation[1].bias)

    def forward(self, x, cond, owner, rope, mask, cache=None) -> torch.Tensor:
        h = x.shape[-1]
        identity = torch.cat([x.new_zeros(2 * h), x.new_ones(h), x.new_zeros(2 * h), x.new_ones(h)])
        mod = _per_position(self.adaLN_modulation(cond), owner, identity)
        shift1, scale1, gate1, shift2, scale2, gate2 = mod.chunk(6, dim=-1)
        y, _ = self.self_attn(_modulate(self.input_layernorm(x), shift1, scale1), rope, mask, cache=cache)
        x = x + gate1 * y
        y = self.mlp(_modulate(self.post_attention_layernorm(x), shift2, scale2))
        return x + gate2 * y


class FinalLayer(nn.Module):
    """RMSNorm, adaLN shift/scale at image positions, linear to ``p·p·c`` velocities."""

    def __init__(self, hidden: int, out_dim: int) -> None:
        super().__init__()
        from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm

        self.norm_final = Qwen2RMSNorm(hidden, eps=1e-6)
        self.linear = nn.Linear(hidden, out_dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))
        for p in (*self.linear.parameters(), *self.adaLN_modulation[1].parameters()):
            nn.init.zeros_(p)

    def forward(self, x, cond, owner) -> torch.Tensor:
        mod = _per_position(self.adaLN_modulation(cond), owner, x.new_zeros(2 * x.shape[-1]))
        shift, scale = mod.chunk(2, dim=-1)
        return self.linear(_modulate(self.norm_final(x), shift, scale))


class SequenceFlowHead(KeyframeFlowHead):
    """Show-o2's flow head: ``diff_proj`` → modulated blocks over the whole sequence → final layer.

    It sees every position the backbone saw, under the same attention mask; at the timestep
    token and latent tokens of an image block, the block's τ modulates it. ``forward`` returns
    the raw ``p·p·c`` outputs of every position (see the module docstring for their order);
    :meth:`to_tokens` puts an image block's outputs in this package's token layout. While a
    trace is generated it keeps a KV cache of its own, in step with the backbone's.
    """

    def __init__(self, backbone_hidden: int, config: SequenceHeadConfig, grid: int, patch: int, channels: int) -> None:
        super().__init__()
        from transformers.models.qwen3.modeling_qwen3 import Qwen3RotaryEmbedding

        self.qwen3_config = config.qwen3_config()
        h = config.hidden
        if backbone_hidden != h:
            self.diff_proj = nn.Sequential(nn.Linear(backbone_hidden, h), nn.GELU(), nn.Linear(h, h))
        else:
            self.diff_proj = nn.Identity()
        self.diffusion_head_a = nn.ModuleList(ModulatedBlock(self.qwen3_config, i) for i in range(config.layers))
        self.diffusion_head_b = FinalLayer(h, patch * patch * channels)
        self.rotary = Qwen3RotaryEmbedding(self.qwen3_config)
        self.register_buffer("head_perm", head_output_permutation(grid, patch, channels), persistent=False)

    @classmethod
    def time_embedder(cls, config: "IVLRConfig", hidden: int) -> nn.Module:
        """Show-o2's timestep embedder: its ``time_embed`` conditions this head, its projection
        makes the backbone's timestep tokens."""
        head = SequenceHeadConfig(**config.sequence_head)
        return TimeEmbedder(head.hidden, hidden, head.frequency_dim)

    @classmethod
    def from_config(
        cls, config: "IVLRConfig", hidden: int, token_dim: int, grid: int, channels: int
    ) -> "SequenceFlowHead":
        return cls(hidden, SequenceHeadConfig(**config.sequence_head), grid, config.patch_size, channels)

    def new_cache(self):
        from transformers import DynamicCache

        return DynamicCache(config=self.qwen3_config)

    def forward(self, hidden, owner, cond, position, mask, cache=None) -> torch.Tensor:
        """hidden (B, L, d) backbone states; ``owner`` (B, L) from :func:`block_owners`; ``cond``
        (n_blocks, hidden) the blocks' adaLN conditions; ``position`` (B, L) position ids; mask
        (B, L, past + L) bool, True = may attend; ``cache`` the head's own KV cache (generation)."""
        x = self.diff_proj(hidden)
        rope = self.rotary(x, position)
        m = mask[:, None]
        for block in self.diffusion_head_a:
            x = block(x, cond, owner, rope, m, cache)
        return self.diffusion_head_b(x, cond, owner)

    def outputs(
        self, hidden: torch.Tensor, batch: "PackedBatch", time: nn.Module, past: int = 0, cache=None
    ) -> torch.Tensor:
        """The raw (B, L, token_dim) outputs at every position of ``batch`` (``past``: positions
        already in ``cache``); ``time.condition`` turns the blocks' τ into their adaLN condition."""
        owner = block_owners(batch.kind, batch.patch)
        cond = time.condition(batch.tau[batch.kind == KIND_TIME])
        mask = attention_allowed(batch.segment, batch.block, batch.valid, past)
        return self(hidden, owner, cond, batch.position, mask, cache)

    def to_tokens(self, raw: torch.Tensor) -> torch.Tensor:
        """(N, n_img, token_dim) outputs of image blocks, Show-o2's order → latent tokens."""
        return raw.reshape(raw.shape[0], -1)[:, self.head_perm].reshape(raw.shape)

    def velocity(
        self, hidden: torch.Tensor, batch: "PackedBatch", x_tau: torch.Tensor, tau: torch.Tensor, time: nn.Module,
        past: int = 0, cache=None,
    ) -> torch.Tensor:  # fmt: skip
        # the noisy latents reach this head through the sequence (x_tau gives their shape only);
        # the head runs up to the last noisy position, which suffices
        noisy = batch.noisy
        end = int(noisy.any(0).nonzero().max()) + 1
        raw = self.outputs(hidden[:, :end], batch.slice(end), time, past, cache)
        return self.to_tokens(raw[noisy[:, :end]].reshape(x_tau.shape))

    def extend_cache(self, hidden: torch.Tensor, batch: "PackedBatch", time: nn.Module, past: int, cache) -> None:
        self.outputs(hidden, batch, time, past, cache)


def block_owners(kind: torch.Tensor, patch: torch.Tensor) -> torch.Tensor:
    """(B, L) index of each position's image block among the batch's timestep tokens (row-major),
    −1 outside image blocks. A block is its timestep token and the ``n_img`` tokens after it."""
    is_time = kind == KIND_TIME
    rank = torch.cumsum(is_time.flatten().long(), 0).reshape(kind.shape) - 1
    flat = torch.arange(kind.numel(), device=kind.device).reshape(kind.shape)
    time_index = torch.where(kind == KIND_IMAGE, flat - patch - 1, flat)
    owner = rank.flatten()[time_index.clamp_min(0).flatten()].reshape(kind.shape)
    return torch.where(is_time | (kind == KIND_IMAGE), owner, torch.full_like(owner, -1))


def head_output_permutation(grid: int, patch: int, channels: int) -> torch.Tensor:
    """Index ``perm`` with ``tokens.flatten() = head_out.flatten()[perm]`` for one image: from
    Show-o2's output order (token k → the p² raster latent pixels from p²·k on, channel last)
    to this package's tokens (raster patches, each ``(c, p, p)``)."""
    n, side = grid * grid, grid * patch
    order = torch.arange(n * patch * patch * channels)
    latent = order.reshape(side * side, channels).T.reshape(channels, side, side)  # Show-o2's unpatchify
    x = latent.reshape(channels, grid, patch, grid, patch).permute(1, 3, 0, 2, 4)  # this package's patchify
    return x.reshape(-1)
