"""The IVLR model: one multimodal transformer that writes the trace and decodes actions.

This module holds the network — backbone (transformers' Qwen2), latent-patch input, timestep
tokens, the LM, flow and action heads — and its losses. Two sets of image/time/flow parts share
everything else, chosen by config: the light ones of the tiny preset, and Show-o2 1.5B's
(:mod:`ivlr_gym.model.showo2`: dual-path image embedding, its timestep embedder, the flow head
over the whole sequence). The flow heads are interchangeable behind
:class:`~ivlr_gym.model.flow.KeyframeFlowHead` (:data:`FLOW_HEADS`, each with the timestep
embedder it pairs with); the action head, its normalisation, loss and decoding are
:mod:`ivlr_gym.model.action_head`. The sequence layout and attention rules live in
:mod:`ivlr_gym.model.sequence`, trace generation and cached decoding in
:mod:`ivlr_gym.model.generation`, saving and loading in :mod:`ivlr_gym.model.persistence`.

Losses (paper §3.5): ``L_text`` is next-token cross-entropy on the trace's tokens (captions,
``[IMG]``/``[EOC]``, ``[EOT]``); ``L_flow`` the flow-matching MSE on the noisy copies of the
keyframes (τ logit-normal, optionally time-shifted); ``L_action`` the L1 distance between the
``[ACT]`` head's chunk and the normalised target chunk (padding past the episode end excluded).
Each loss is a mean over its own targets, so packing more queries behind one prefix does not
change it. A model with ``aux_dim`` adds ``L_aux``, the MSE of an auxiliary head on each
``[ACT]`` hidden state against the query's normalised privileged targets (training only).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from ivlr_gym.model.action_head import ActionHead, pad_chunk
from ivlr_gym.model.config import IVLRConfig, SemanticConfig
from ivlr_gym.model.flow import FlowHead, KeyframeFlowHead, flow_loss, interpolate, shift_time
from ivlr_gym.model.generation import GenerationMixin
from ivlr_gym.model.persistence import (
    CheckpointError,
    load_backbone,
    load_pretrained,
    rename_legacy_keys,
    save_pretrained,
)
from ivlr_gym.model.sequence import (
    IGNORE,
    KIND_ACT,
    KIND_IMAGE,
    KIND_STATE,
    KIND_TEXT,
    KIND_TIME,
    Context,
    PackedBatch,
    RowBuilder,
    RowLayout,
    SpecialIds,
    StageInput,
    attention_allowed,
    collate,
)
from ivlr_gym.model.showo2 import DualPathImageEmbedder, SequenceFlowHead
from ivlr_gym.model.tokenizer import MASK_TOKEN, TRACE_TOKENS, add_words
from ivlr_gym.model.trace_reader import GatedTraceReader

__all__ = ["CheckpointError", "FLOW_HEADS", "IVLRModel", "LossWeights", "TraceSample", "count_parameters_meta"]

FLOW_HEADS: dict[str, type[KeyframeFlowHead]] = {"token": FlowHead, "sequence": SequenceFlowHead}
"""The flow head of each ``IVLRConfig.flow_head_type``."""


@dataclass
class LossWeights:
    """L = text·L_text + flow·L_flow + action·L_action. Defaults: the paper's Appendix B scales,
    0.1 for the reasoning (VLM) supervision and 1.0 for actions."""

    text: float = 0.1
    flow: float = 0.1
    action: float = 1.0
    aux: float = 1.0
    """Of L_aux, the auxiliary regression of a model with ``aux_dim`` (absent otherwise)."""

    def total(self, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        total = self.text * losses["text"] + self.flow * losses["flow"] + self.action * losses["action"]
        return total + self.aux * losses["aux"] if "aux" in losses else total


@dataclass
class TraceSample(Context):
    """One training example of the per-sample API (:meth:`IVLRModel.compute_losses`): the
    context, the pseudo-trace as reasoning target, and optionally an action chunk after o_t."""

    actions: np.ndarray | None = None
    """(K', 7) the chunk that follows o_t (K' ≤ K; the rest counts as padding)."""
    reasoning: bool = True
    """Whether the trace is a reasoning target (L_text, L_flow) or only context."""


class LatentEncoder(nn.Module):
    """The semantic image path: (N, C, H, W) latents → (N, tokens, d) per-patch features."""

    def __init__(self, channels: int, width: int, patch: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, width, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(width, width, patch, stride=patch),
            nn.GELU(),
        )
        self.out = nn.Linear(width, out_dim)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        x = self.net(latents)  # (N, width, grid, grid)
        return self.out(x.flatten(2).transpose(1, 2))


class IVLRModel(GenerationMixin, nn.Module):
    """Backbone (transformers' Qwen2) + latent patch I/O + LM, flow and action heads."""

    def __init__(self, config: IVLRConfig, tokenizer, codec=None, backbone=None) -> None:
        super().__init__()
        from transformers import Qwen2Config, Qwen2Model

        from ivlr_gym.model.codec import build_codec

        self.config = config
        self.tokenizer = tokenizer
        if backbone is None:
            kwargs = dict(config.backbone)
            kwargs.setdefault("vocab_size", len(tokenizer))
            qcfg = Qwen2Config(**kwargs)
            qcfg._attn_implementation = "sdpa"
            backbone = Qwen2Model(qcfg)
        if backbone.get_input_embeddings().num_embeddings < len(tokenizer):
            backbone.resize_token_embeddings(len(tokenizer))
        self.backbone = backbone
        d = backbone.config.hidden_size
        self.codec = codec if codec is not None else build_codec(dict(config.codec))
        for p in self.codec.parameters():
            p.requires_grad_(False)
        f, p = self.codec.downsample, config.patch_size
        if config.image_size % (f * p):
            raise ValueError(
                f"image_size={config.image_size} must be divisible by codec downsample ({f}) × patch_size ({p})"
            )
        self.grid = config.image_size // (f * p)
        self.n_img = self.grid * self.grid
        self.token_dim = self.codec.latent_channels * p * p
        vocab = backbone.get_input_embeddings().num_embeddings
        channels = self.codec.latent_channels
        self.patch_in = self.image_encoder = self.patch_pos = self.image_embedder = None
        if config.image_embedder == "dual_path":  # Show-o2's: generation patches + SigLIP path, fused
            self.image_embedder = DualPathImageEmbedder(channels, p, d, SemanticConfig(**config.semantic))
        else:
            self.patch_in = nn.Linear(self.token_dim, d)
            width = config.image_encoder_width
            self.image_encoder = LatentEncoder(channels, width, p, d) if width else None
            self.patch_pos = nn.Parameter(torch.randn(self.n_img, d) * 0.02)
        flow_head = FLOW_HEADS[config.flow_head_type]
        self.time_embedder = flow_head.time_embedder(config, d)
        self.state_in = nn.Linear(self.state_features_dim, d)
        self.act_query = nn.Parameter(torch.randn(d) * 0.02)
        self.lm_head = nn.Linear(d, vocab, bias=False)
        self.tied_lm_head = bool(getattr(backbone.config, "tie_word_embeddings", False))
        if self.tied_lm_head:  # Qwen2.5-1.5B shares its input embedding with the LM head
            self.lm_head.weight = backbone.get_input_embeddings().weight
        self.flow_head = flow_head.from_config(config, d, self.token_dim, self.grid, channels)
        self.action_head = ActionHead(d, config.chunk_size, config.action_dim, config.binary_action_dims)
        self.aux_head = nn.Linear(d, config.aux_dim) if config.aux_dim else None
        self.trace_reader = self._new_trace_reader() if config.gated_trace else None
        self.register_buffer("state_mean", torch.zeros(self.state_features_dim))
        self.register_buffer("state_std", torch.ones(self.state_features_dim))
        eoc, img, eot = tokenizer.convert_tokens_to_ids(list(TRACE_TOKENS))
        self.special = SpecialIds(
            bos=tokenizer.bos_token_id,
            eoc=eoc,
            img=img,
            eot=eot,
            mask=tokenizer.convert_tokens_to_ids(MASK_TOKEN),
            pad=tokenizer.pad_token_id,
        )
        self.layout = self._row_layout()
        self.register_load_state_dict_pre_hook(_rename_legacy_keys)  # old checkpoints and training states
        self.env_hint: dict | None = None
        """``{"id": env id, "kwargs": make kwargs}`` of the env the model was trained for (saved
        with it), so an evaluation renders what training saw (e.g. 64 px frames)."""

    # ---- small pieces -------------------------------------------------------------------
    def _row_layout(self) -> RowLayout:
        c = self.config
        flags = (c.uses_trace, c.uses_captions, c.uses_keyframes)
        return RowLayout(*flags, self.n_img, c.keyframe_residual, c.gated_trace)

    def _new_trace_reader(self) -> GatedTraceReader:
        cfg = self.backbone.config
        return GatedTraceReader(cfg.hidden_size, cfg.num_attention_heads)

    @property
    def hidden(self) -> int:
        return self.backbone.config.hidden_size

    @property
    def device(self) -> torch.device:
        return self.act_query.device

    @property
    def dtype(self) -> torch.dtype:
        return self.act_query.dtype

    @property
    def _codec_dtype(self) -> torch.dtype:
        return next(self.codec.parameters()).dtype

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by the paper's learning-rate groups: ``backbone`` (the
        transformer), ``action`` (state input, ``[ACT]`` query, action head) and ``other``
        (image/time interfaces, LM and flow heads); the auxiliary head and the gated trace reader
        count as action. A tied LM head counts as backbone."""
        groups: dict[str, list[nn.Parameter]] = {"backbone": [], "action": [], "other": []}
        seen: set[int] = set()
        for name, param in self.named_parameters():
            if not param.requires_grad or id(param) in seen:
                continue
            seen.add(id(param))
            if name.startswith("backbone."):
                groups["backbone"].append(param)
            elif name.startswith(("action_head.", "aux_head.", "trace_reader.", "state_in.", "act_query")):
                groups["action"].append(param)
            else:
                groups["other"].append(param)
        return groups

    @property
    def state_features_dim(self) -> int:
        return self.config.state_dim + (3 if self.config.state_rotation == "rot6d" else 0)

    def state_features(self, states: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(..., state_dim) harness states → what ``state_in`` reads: with ``rot6d`` the
        axis-angle (3:6) becomes the first two columns of its rotation matrix."""
        x = torch.as_tensor(np.asarray(states, dtype=np.float32) if not torch.is_tensor(states) else states)
        if self.config.state_rotation == "raw":
            return x
        return torch.cat([x[..., :3], axis_angle_to_rot6d(x[..., 3:6]), x[..., 6:]], dim=-1)

    def set_state_stats(self, mean: Sequence[float], std: Sequence[float]) -> None:
        """μ/σ of the training state features (:meth:`state_features`); the input is normalised with them."""
        self.state_mean.copy_(torch.as_tensor(np.asarray(mean, dtype=np.float32)))
        self.state_std.copy_(torch.as_tensor(np.asarray(std, dtype=np.float32)).clamp_min(1e-6))

    def tokens(self, text: str) -> list[int]:
        """Token ids of a caption or instruction, cut at ``max_caption_tokens``."""
        return self.tokenizer(text, add_special_tokens=False).input_ids[: self.config.max_caption_tokens]

    def new_row(self, start: int = 0, **kwargs) -> RowBuilder:
        """A row after ``start`` cached positions (``kwargs``: :class:`RowBuilder`'s)."""
        return RowBuilder(self.special, self.layout, start=start, **kwargs)

    @torch.no_grad()
    def encode_images(self, images: np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) → latent tokens (B, n_img, token_dim) at ``image_size``."""
        from ivlr_gym.model.codec import images_to_tensor

        x = images_to_tensor(np.asarray(images)).to(self.device, self._codec_dtype)
        size = self.config.image_size
        if x.shape[-2:] != (size, size):
            x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return self.patchify(self.codec.encode(x)).to(self.dtype)

    def patchify(self, latents: torch.Tensor) -> torch.Tensor:
        b, c, h, w = latents.shape
        p = self.config.patch_size
        x = latents.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
        return x.reshape(b, (h // p) * (w // p), c * p * p)

    def unpatchify(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        p, g, c = self.config.patch_size, self.grid, self.codec.latent_channels
        x = tokens.reshape(b, g, g, c, p, p).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, c, g * p, g * p)

    @torch.no_grad()
    def decode_tokens(self, tokens: torch.Tensor) -> np.ndarray:
        from ivlr_gym.model.codec import tensor_to_images

        return tensor_to_images(self.codec.decode(self.unpatchify(tokens).to(self._codec_dtype)).float().cpu())

    def time_tokens(self, tau: torch.Tensor) -> torch.Tensor:
        """(n,) flow times → (n, d) timestep-token embeddings."""
        return self.time_embedder(tau.reshape(-1).to(self.device))

    def image_embeddings(self, images: torch.Tensor) -> torch.Tensor:
        """(N, n_img, token_dim) latent tokens → (N, n_img, d) input embeddings."""
        if self.image_embedder is not None:
            return self.image_embedder(self.unpatchify(images))
        tokens = self.patch_in(images)
        if self.image_encoder is not None:  # the semantic path, once per image of the batch
            tokens = tokens + self.image_encoder(self.unpatchify(images))
        return tokens + self.patch_pos

    # ---- the network ----------------------------------------------------------------------
    def embed(self, batch: PackedBatch) -> torch.Tensor:
        """(B, L, d) input embeddings: one gather or projection per kind of position."""
        kind = batch.kind
        h = torch.zeros(*kind.shape, self.hidden, device=self.device, dtype=self.dtype)
        text = kind == KIND_TEXT
        h[text] = self.backbone.get_input_embeddings()(batch.token[text])
        image = kind == KIND_IMAGE
        if image.any():
            tokens = self.image_embeddings(batch.images.to(self.dtype))  # once per image of the batch
            h[image] = tokens.reshape(-1, self.hidden)[batch.image[image]].to(h.dtype)  # autocast: bf16 into fp32
        time = kind == KIND_TIME
        if time.any():
            h[time] = self.time_tokens(batch.tau[time]).to(h.dtype)
        state = kind == KIND_STATE
        if state.any():
            # normalised in float32 (a bf16 model would round the statistics), then cast
            normed = (self.state_features(batch.states.float()) - self.state_mean.float()) / self.state_std.float()
            h[state] = self.state_in(normed.to(self.dtype)).to(h.dtype)
        act = kind == KIND_ACT
        h[act] = self.act_query.expand(int(act.sum()), -1).to(h.dtype)
        return h

    def attention_allowed(self, batch: PackedBatch, cache=None) -> torch.Tensor:
        """Boolean (B, n, past + n): whom each of the batch's positions may attend to after
        ``cache`` (:func:`~ivlr_gym.model.sequence.attention_allowed`; in a gated layout the
        action queries see none of the trace)."""
        past = cache.get_seq_length() if cache is not None else 0
        hide = None
        if self.config.gated_trace:
            start = getattr(cache, "query_start", None)
            past_trace = None
            if past and start is not None:
                past_trace = (torch.arange(past, device=self.device) >= start)[None].expand(len(batch.kind), -1)
            hide = (batch.reader, batch.trace, past_trace)
        return attention_allowed(batch.segment, batch.block, batch.valid, past, hide)

    def run(self, embeds: torch.Tensor, batch: PackedBatch, cache=None) -> torch.Tensor:
        """Backbone over the batch's positions after ``cache`` (appended to in place)."""
        allowed = self.attention_allowed(batch, cache)
        out = self.backbone(
            inputs_embeds=embeds,
            attention_mask={"full_attention": allowed[:, None]},
            position_ids=batch.position,
            cache=cache,
            use_cache=cache is not None,
        )
        return out.last_hidden_state

    def action_states(self, hidden: torch.Tensor, batch: PackedBatch) -> torch.Tensor:
        """(Q, d) the states the action (and auxiliary) heads read: each ``[ACT]`` position's,
        through the gated reader over its own row's trace states when the layout is gated."""
        act = batch.kind == KIND_ACT
        if self.trace_reader is None or not act.any():
            return hidden[act]
        # rows that hold an [ACT] position, each padded to the longest trace and query run: the
        # reader attends per row, so no query carries its own copy of its row's trace states;
        # the unpadded query slots, read row by row, are hidden[act]'s order
        has_act = act.any(1)
        act, trace, hidden = act[has_act], (batch.trace & batch.valid)[has_act], hidden[has_act]
        memory, pad = _gather_runs(hidden, trace)
        queries, query_pad = _gather_runs(hidden, act)
        return self.trace_reader(queries, memory, pad)[~query_pad]

    def forward(self, batch: PackedBatch) -> dict[str, torch.Tensor]:
        """L_text, L_flow, L_action (and L_aux) of a packed batch (see the module docstring)."""
        batch = batch.to(self.device)
        hidden = self.run(self.embed(batch), batch)
        zero = hidden[:1, :1]  # heads without targets still join the graph (DDP needs every grad)
        losses: dict[str, torch.Tensor] = {}

        predicted = batch.target != IGNORE
        if predicted.any():
            logits = self.lm_head(hidden[predicted]).float()
            losses["text"] = nn.functional.cross_entropy(logits, batch.target[predicted])
        else:
            losses["text"] = self.lm_head(zero).sum() * 0.0

        if batch.flow_x1 is not None:
            x0, x1 = batch.flow_x0.to(self.dtype), batch.flow_x1.to(self.dtype)
            tau = batch.flow_tau.to(self.dtype)
            v = self.flow_head.velocity(hidden, batch, interpolate(x0, x1, tau), tau, self.time_embedder)
            losses["flow"] = flow_loss(v.float(), x0.float(), x1.float())
        else:
            losses["flow"] = sum(p.sum() for p in self.flow_head.parameters()) * 0.0

        act = batch.kind == KIND_ACT
        states = self.action_states(hidden, batch) if act.any() else None
        if act.any() and batch.actions is not None:
            losses["action"] = self.action_head.loss(states, batch.actions, batch.action_pad)
        else:
            losses["action"] = self.action_head(zero).sum() * 0.0
            if self.trace_reader is not None:  # DDP needs every grad
                losses["action"] = losses["action"] + sum(p.sum() for p in self.trace_reader.parameters()) * 0.0
        if self.aux_head is not None:
            if act.any() and batch.aux_targets is not None:
                predicted = self.aux_head(states).float()
                losses["aux"] = nn.functional.mse_loss(predicted, batch.aux_targets.float())
            else:
                losses["aux"] = self.aux_head(zero).sum() * 0.0
        return losses

    def add_aux_head(self, dim: int) -> None:
        """A fresh auxiliary head of width ``dim`` (``IVLRConfig.aux_dim``) on a model that has
        none, e.g. a ``model.init`` fine-tune that switches ``data.aux_targets`` on."""
        self.config.aux_dim = int(dim)
        self.aux_head = nn.Linear(self.hidden, dim).to(self.device, self.dtype) if dim else None

    def warm_start(self, variant: str, trace_read: str, texts: Sequence[str] = ()) -> list[str]:
        """Turn this model into ``variant`` with ``trace_read`` for a fine-tune: a no-trace model
        may become a trace variant (the planner's parts train from here on), and the trace reader
        is added fresh (output layers at 0) or dropped. Words of ``texts`` (the captions) that a
        word-level tokenizer lacks get new ids and embedding rows after the old ones. With a
        gated reader the result acts exactly as before. Returns the words added."""
        cfg = self.config
        if variant != cfg.variant and cfg.uses_trace:
            raise ValueError(
                f"only a no_trace model can be warm-started as another variant; this one is {cfg.variant!r}"
            )
        IVLRConfig(**{**cfg.to_dict(), "variant": variant, "trace_read": trace_read})  # validates before changing
        cfg.variant, cfg.trace_read = variant, trace_read
        self.layout = self._row_layout()
        gated = cfg.gated_trace
        if gated and self.trace_reader is None:
            self.trace_reader = self._new_trace_reader().to(self.device, self.dtype)
        elif not gated:
            self.trace_reader = None
        tokenizer, added = add_words(self.tokenizer, texts)
        if added:
            self.tokenizer = tokenizer
            self._grow_vocabulary(len(tokenizer))
        return added

    def _grow_vocabulary(self, size: int) -> None:
        """Embedding and LM-head rows for ``size`` ids; the old rows keep their weights."""
        self.backbone.resize_token_embeddings(size)
        old = self.lm_head
        self.lm_head = nn.Linear(self.hidden, size, bias=False).to(old.weight)
        if self.tied_lm_head:
            self.lm_head.weight = self.backbone.get_input_embeddings().weight
        else:
            with torch.no_grad():
                self.lm_head.weight[: old.out_features] = old.weight
        self.__dict__.pop("_allowed_cache", None)

    # ---- the per-sample reference path ---------------------------------------------------
    def compute_losses(
        self,
        samples: Sequence[TraceSample],
        generator: torch.Generator | None = None,
        weights: LossWeights | None = None,
    ) -> dict[str, torch.Tensor]:
        """Losses of raw samples, one row each: every image goes through the codec, every
        sample's context is built and run for its own query. The simple path (and the
        baseline of ``ivlr-gym bench train``); training uses packed batches of cached latents.
        """
        rows = []
        for s in samples:
            row = self.new_row()
            obs0 = self.encode_images(np.asarray(s.obs0)[None])[0] if self.config.uses_trace else None
            stages = self.stage_inputs(s, noise=s.reasoning, generator=generator)
            row.prefix(self.tokens(s.instruction), obs0, stages, predict=s.reasoning)
            if s.actions is not None:
                row.query(self.observation_tokens(s.obs), s.state)
                row.action_target(*pad_chunk(s.actions, self.config.chunk_size))
            rows.append(row)
        losses = self(collate(rows, self.token_dim))
        losses["total"] = (weights or LossWeights()).total(losses)
        return losses

    def stage_inputs(
        self, ctx: Context, noise: bool = False, generator: torch.Generator | None = None
    ) -> list[StageInput]:
        """Token ids and encoded keyframes of a context's trace; with ``noise`` each keyframe
        also gets a noisy copy for L_flow (τ ~ logit-normal, time-shifted, from ``generator``)."""
        cfg = self.config
        stages = []
        for caption, keyframe in zip(ctx.captions, ctx.keyframes):
            tokens = None
            flow_noise = None
            if cfg.uses_keyframes and keyframe is not None:
                tokens = self.encode_images(np.asarray(keyframe)[None])[0]
                if noise:
                    x0, tau = sample_flow_noise(tokens.shape, generator, cfg.training_time_shift)
                    flow_noise = (x0.to(tokens), tau)
            stages.append(StageInput(self.tokens(caption) if cfg.uses_captions else [], tokens, flow_noise))
        return stages

    def observation_tokens(self, obs: dict[str, np.ndarray]) -> list[torch.Tensor]:
        """Latent tokens of the live cameras the model reads (``config.observation_keys``)."""
        missing = [k for k in self.config.observation_keys if k not in obs]
        if missing:
            raise KeyError(
                f"observation has no {missing} (keys: {sorted(obs)}); this model reads "
                f"{list(self.config.observation_keys)} — make the env with those cameras (e.g. wrist=True)"
            )
        frames = np.stack([np.asarray(obs[k]) for k in self.config.observation_keys])
        return list(self.encode_images(frames))

    # ---- persistence --------------------------------------------------------------------
    @classmethod
    def from_backbone(cls, path: str | os.PathLike, config: IVLRConfig, codec=None) -> "IVLRModel":
        """Start from a local Hugging Face Qwen2 directory (e.g. Show-o2's / Qwen2.5-1.5B's LM):
        its weights and tokenizer; the trace tokens are added and the embeddings resized."""
        return load_backbone(cls, path, config, codec)

    @classmethod
    def from_showo2(
        cls, folder: str | os.PathLike, llm: str | os.PathLike | None = None, codec=None, vae=None, **overrides
    ) -> "IVLRModel":
        """Start from the released Show-o2 1.5B checkpoint in ``folder``, with the Qwen2.5
        directory ``llm`` (LM config + tokenizer; default: the checkpoint's ``llm_model_path``
        if local) and the Wan2.1 VAE (``codec`` or a diffusers folder ``vae``); every key is
        mapped or the error names it. See
        :mod:`ivlr_gym.model.convert_showo2`."""
        from ivlr_gym.model.convert_showo2 import load_showo2

        return load_showo2(cls, folder, llm, codec=codec, vae=vae, **overrides)

    def save_pretrained(self, folder: str | os.PathLike, state_dict: dict | None = None) -> Path:
        """config.json + model.safetensors (codec and normalisation statistics included) + tokenizer."""
        return save_pretrained(self, folder, state_dict)

    @classmethod
    def from_pretrained(cls, folder: str | os.PathLike, variant: str | None = None) -> "IVLRModel":
        """Rebuild from :meth:`save_pretrained`; missing files or mismatched tensors raise
        :class:`CheckpointError` naming the file and the mismatch."""
        return load_pretrained(cls, folder, variant)

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


def _gather_runs(hidden: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The positions ``mask`` picks in each row of ``hidden`` (R, L, d), left-aligned into
    (R, W, d) with W the longest run (at least 1), and (R, W) True where a row has fewer."""
    rows = torch.arange(len(mask), device=mask.device)[:, None].expand_as(mask)
    rank = mask.long().cumsum(1) - 1
    width = max(int(mask.sum(1).max()) if len(mask) else 0, 1)
    out = hidden.new_zeros(len(mask), width, hidden.shape[-1])
    pad = torch.ones(len(mask), width, dtype=torch.bool, device=mask.device)
    out[rows[mask], rank[mask]] = hidden[mask]
    pad[rows[mask], rank[mask]] = False
    return out, pad


def sample_flow_noise(shape, generator: torch.Generator | None, time_shift: float | None) -> tuple[torch.Tensor, float]:
    """(x0, τ) of one keyframe's flow-matching copy: x0 ~ N(0, I), τ = shift(sigmoid(N(0, 1)))."""
    x0 = torch.randn(tuple(shape), generator=generator)
    tau = shift_time(torch.sigmoid(torch.randn(1, generator=generator)), time_shift)
    return x0, float(tau)


def axis_angle_to_rot6d(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle → (..., 6): the first two columns of the rotation matrix (Rodrigues),
    a continuous representation of rotations (Zhou et al., 2019)."""
    theta = rotvec.norm(dim=-1, keepdim=True)
    axis = rotvec / theta.clamp_min(1e-8)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*rotvec.shape[:-1], 3, 3)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    rot = eye + s * k + (1 - c) * (k @ k)
    return rot[..., :, :2].transpose(-1, -2).reshape(*rotvec.shape[:-1], 6)


def _rename_legacy_keys(module: nn.Module, state: dict, prefix: str, *args) -> None:
    """Load-state pre-hook: tensors saved under names they have since left keep loading."""
    rename_legacy_keys(state, prefix)


def count_parameters_meta(config: IVLRConfig, vocab_size: int | None = None) -> dict[str, int]:
    """Parameter counts of a configuration without allocating it (meta device)."""
    from transformers import Qwen2Config, Qwen2Model

    from ivlr_gym.model.codec import build_codec
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    tok = build_word_tokenizer(["a"])
    small_codec = config.codec.get("type") == "ConvAutoencoder"  # tiny, and it reads its buffers
    codec = build_codec(dict(config.codec)) if small_codec else None
    with torch.device("meta"):
        kwargs = dict(config.backbone)
        if vocab_size is not None:
            kwargs["vocab_size"] = vocab_size
        kwargs.setdefault("vocab_size", len(tok))
        backbone = Qwen2Model(Qwen2Config(**kwargs))
        model = IVLRModel(config, tok, codec=codec, backbone=backbone)

    def count(*modules) -> int:
        return sum(
            p.numel()
            for m in modules
            if m is not None
            for p in (m.parameters() if isinstance(m, torch.nn.Module) else [m])
        )

    parts = {
        "backbone": count(model.backbone),
        "lm_head": 0 if model.tied_lm_head else count(model.lm_head),  # a tied head is the input embedding
        "image_input": count(model.patch_in, model.image_encoder, model.patch_pos, model.image_embedder),
        "time_input": count(model.time_embedder),
        "flow_head": count(model.flow_head),
        "action": count(model.state_in, model.act_query, model.action_head, model.aux_head, model.trace_reader),
        "codec": count(model.codec),
    }
    parts["total"] = sum(p.numel() for p in model.parameters())
    return parts
