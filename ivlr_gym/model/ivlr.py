"""The IVLR model: one multimodal transformer that writes the trace and decodes actions.

Sequence layout (one row per segment; ``t(τ)`` is a timestep token, ``■`` an image block of
``n_img`` latent-patch tokens that attend to each other bidirectionally):

    [BOS] instruction tokens                      the task (never a loss target)
    t(1) ■ o_0                                    first observation
    per stage i:  caption tokens [IMG] t(τ) ■ k_i  (full)
                  caption tokens [EOC]             (text_only)
                  [IMG] t(τ) ■ k_i                 (vision_only)
    [EOT]                                         end of trace
    ── execution (after the cached prefix) ──
    t(1) ■ o_t   state   [ACT]                    live observation, proprioception, query

``no_trace`` keeps only the instruction and the execution segment. Attention is causal across
the sequence and bidirectional inside each image block (Show-o2's omni-attention); ``[ACT]``
attends to everything before it. Caption tokens, ``[IMG]``/``[EOC]`` and ``[EOT]`` are
next-token targets (L_text); keyframe blocks carry x_τ and their hidden states condition the
flow head (L_flow, τ ~ logit-normal; later tokens see the noisy block, as in Transfusion, and
at inference the clean sampled block with τ = 1); the ``[ACT]`` hidden state goes through an
MLP to K normalised actions (L_action, L1).

At inference the prefix (instruction, o_0, trace) is run once into a key/value cache; every
decode runs only the execution segment against it and crops the cache back, so a step costs
the same however long the trace is.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ivlr_gym.model.config import IVLRConfig
from ivlr_gym.model.flow import FlowHead, FlowHeadConfig, flow_loss, noisy_latents, ode_sample, timestep_embedding
from ivlr_gym.model.tokenizer import TRACE_TOKENS

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TOKENIZER_FILE = "tokenizer.json"


@dataclass
class TraceSample:
    """One training example: reasoning targets (the pseudo-trace) and an action chunk."""

    instruction: str
    obs0: np.ndarray
    """uint8 (H, W, 3) first observation."""
    captions: list[str]
    keyframes: list[np.ndarray]
    """uint8 (H, W, 3) per stage (same count as captions)."""
    obs: np.ndarray | None = None
    """uint8 (H, W, 3) live observation o_t of the action sample."""
    state: np.ndarray | None = None
    actions: np.ndarray | None = None
    """(K, 7) the chunk that follows o_t."""


@dataclass
class _Segments:
    """A sequence under construction: embeddings plus what each position is for."""

    embeds: list[torch.Tensor] = field(default_factory=list)
    block: list[int] = field(default_factory=list)
    """Image-block id per position (−1: not in a block)."""
    target: list[int] = field(default_factory=list)
    """Token id this position must predict next (−100: none)."""
    flow: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]] = field(default_factory=list)
    """(start, x0, x1, τ) of each noised keyframe block."""
    act_pos: int = -1
    n_blocks: int = 0

    def __len__(self) -> int:
        return len(self.block)


class IVLRModel(nn.Module):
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
        self.patch_in = nn.Linear(self.token_dim, d)
        self.patch_pos = nn.Parameter(torch.randn(self.n_img, d) * 0.02)
        self.time_in = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.state_in = nn.Linear(config.state_dim, d)
        self.act_query = nn.Parameter(torch.randn(d) * 0.02)
        self.lm_head = nn.Linear(d, vocab, bias=False)
        self.tied_lm_head = bool(getattr(backbone.config, "tie_word_embeddings", False))
        if self.tied_lm_head:  # Qwen2.5-1.5B shares its input embedding with the LM head
            self.lm_head.weight = backbone.get_input_embeddings().weight
        self.flow_head = FlowHead(
            FlowHeadConfig(self.token_dim, d, config.flow_hidden, config.flow_depth, config.flow_heads)
        )
        self.action_head = nn.Sequential(
            nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, config.chunk_size * config.action_dim)
        )
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))
        ids = tokenizer.convert_tokens_to_ids(list(TRACE_TOKENS))
        self.eoc_id, self.img_id, self.eot_id = ids
        self.bos_id = tokenizer.bos_token_id
        self.pad_id = tokenizer.pad_token_id

    # ---- small pieces -------------------------------------------------------------------
    @property
    def hidden(self) -> int:
        return self.backbone.config.hidden_size

    @property
    def device(self) -> torch.device:
        return self.act_query.device

    @property
    def _codec_dtype(self) -> torch.dtype:
        return next(self.codec.parameters()).dtype

    def set_action_stats(self, mean: Sequence[float], std: Sequence[float]) -> None:
        """μ/σ of the training actions; predictions are de-normalised with them."""
        std_t = torch.as_tensor(np.asarray(std, dtype=np.float32)).clamp_min(1e-6)
        self.action_mean.copy_(torch.as_tensor(np.asarray(mean, dtype=np.float32)))
        self.action_std.copy_(std_t)

    def _tokens(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False).input_ids[: self.config.max_caption_tokens]

    def _embed_ids(self, ids: Sequence[int]) -> torch.Tensor:
        table = self.backbone.get_input_embeddings()
        return table(torch.as_tensor(list(ids), dtype=torch.long, device=table.weight.device))

    def _time_token(self, tau: float | torch.Tensor) -> torch.Tensor:
        tau_t = torch.as_tensor([float(tau)]) if not torch.is_tensor(tau) else tau.reshape(1)
        emb = timestep_embedding(tau_t.to(self.device), self.hidden)
        return self.time_in(emb.to(self.act_query.dtype))

    @torch.no_grad()
    def encode_images(self, images: np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) → latent tokens (B, n_img, token_dim) at ``image_size``."""
        from ivlr_gym.model.codec import images_to_tensor

        x = images_to_tensor(np.asarray(images)).to(self.device, self._codec_dtype)
        size = self.config.image_size
        if x.shape[-2:] != (size, size):
            x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return self.patchify(self.codec.encode(x)).to(self.act_query.dtype)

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

    # ---- sequence construction ----------------------------------------------------------
    def _add_text(self, seq: _Segments, ids: Sequence[int], predict: bool) -> None:
        if not ids:
            return
        if predict:  # the position before each token predicts it
            if len(seq) == 0:
                raise ValueError("a predicted token cannot open the sequence")
            seq.target[-1] = ids[0]
        seq.embeds.append(self._embed_ids(ids))
        seq.block.extend([-1] * len(ids))
        seq.target.extend(list(ids[1:]) + [-100] if predict else [-100] * len(ids))

    def _add_image(self, seq: _Segments, tokens: torch.Tensor, tau: float | torch.Tensor = 1.0) -> int:
        """Timestep token + one image block of latent tokens (n_img, token_dim); returns its start."""
        seq.embeds.append(self._time_token(tau))
        seq.block.append(-1)
        seq.target.append(-100)
        start = len(seq)
        seq.embeds.append(self.patch_in(tokens) + self.patch_pos)
        seq.block.extend([seq.n_blocks] * self.n_img)
        seq.target.extend([-100] * self.n_img)
        seq.n_blocks += 1
        return start

    def _prefix(self, instruction: str, obs0_tokens: torch.Tensor | None) -> _Segments:
        seq = _Segments()
        self._add_text(seq, [self.bos_id] + self._tokens(instruction), predict=False)
        if self.config.uses_trace and obs0_tokens is not None:
            self._add_image(seq, obs0_tokens)
        return seq

    def _add_trace(
        self,
        seq: _Segments,
        captions: Sequence[str],
        keyframe_tokens: Sequence[torch.Tensor | None],
        predict: bool,
        noise: bool,
        generator: torch.Generator | None = None,
    ) -> None:
        """Append the stages and [EOT]; with ``noise`` each keyframe block carries x_τ for L_flow."""
        cfg = self.config
        if not cfg.uses_trace:
            return
        for caption, kf in zip(captions, keyframe_tokens):
            if cfg.uses_captions:
                end = self.img_id if cfg.uses_keyframes and kf is not None else self.eoc_id
                self._add_text(seq, self._tokens(caption) + [end], predict)
            if cfg.uses_keyframes and kf is not None:
                if not cfg.uses_captions:
                    self._add_text(seq, [self.img_id], predict)
                if noise:
                    x0, tau, x_tau = noisy_latents(kf[None], generator)
                    start = self._add_image(seq, x_tau[0], tau[0])
                    seq.flow.append((start, x0[0], kf, tau[0]))
                else:
                    self._add_image(seq, kf)
        self._add_text(seq, [self.eot_id], predict)

    def _add_execution(self, seq: _Segments, obs_tokens: torch.Tensor, state: np.ndarray) -> None:
        self._add_image(seq, obs_tokens)
        state_t = torch.as_tensor(np.asarray(state, dtype=np.float32)).reshape(1, -1)
        seq.embeds.append(self.state_in(state_t.to(self.device, self.act_query.dtype)))
        seq.embeds.append(self.act_query[None])
        seq.block.extend([-1, -1])
        seq.target.extend([-100, -100])
        seq.act_pos = len(seq) - 1

    # ---- backbone ----------------------------------------------------------------------
    @staticmethod
    def attention_bias(
        blocks: torch.Tensor, past: int = 0, valid: torch.Tensor | None = None, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """Additive mask (B, 1, n, past + n): causal + bidirectional within each image block.

        ``blocks`` (B, n) holds the block id of each new position (−1 outside blocks); every
        query sees the whole cached past; ``valid`` (B, n) masks right padding out as keys.
        """
        b, n = blocks.shape
        q = torch.arange(n)[:, None]
        k = torch.arange(n)[None, :]
        same = (blocks[:, :, None] == blocks[:, None, :]) & (blocks[:, :, None] >= 0)
        allowed = (k <= q)[None] | same
        if valid is not None:
            allowed = allowed & valid[:, None, :].cpu()
        allowed = torch.cat([torch.ones(b, n, past, dtype=torch.bool), allowed], dim=-1)
        bias = torch.zeros(b, 1, n, past + n, dtype=dtype)
        return bias.masked_fill(~allowed[:, None], torch.finfo(dtype).min)

    def run(self, embeds: torch.Tensor, blocks: torch.Tensor, cache=None, valid: torch.Tensor | None = None):
        """Backbone over new positions (B, n, d) after ``cache`` (appended to in place)."""
        past = cache.get_seq_length() if cache is not None else 0
        n = embeds.shape[1]
        positions = (torch.arange(n, device=embeds.device) + past)[None].expand(embeds.shape[0], n)
        bias = self.attention_bias(blocks.cpu(), past, valid, embeds.dtype).to(embeds.device)
        out = self.backbone(
            inputs_embeds=embeds,
            attention_mask=bias,
            position_ids=positions,
            cache=cache,
            use_cache=cache is not None,
        )
        return out.last_hidden_state

    def _run_segments(self, seqs: Sequence[_Segments]):
        """Right-pad a batch of sequences and run them (no cache) → hidden (B, L, d), lengths."""
        lengths = [len(s) for s in seqs]
        width = max(lengths)
        embeds = torch.zeros(len(seqs), width, self.hidden, device=self.device, dtype=self.act_query.dtype)
        blocks = torch.full((len(seqs), width), -1, dtype=torch.long)
        valid = torch.zeros(len(seqs), width, dtype=torch.bool)
        for i, s in enumerate(seqs):
            embeds[i, : lengths[i]] = torch.cat(s.embeds, dim=0)
            blocks[i, : lengths[i]] = torch.as_tensor(s.block)
            valid[i, : lengths[i]] = True
        return self.run(embeds, blocks, valid=valid)

    def new_cache(self):
        from transformers import DynamicCache

        return DynamicCache(config=self.backbone.config)

    # ---- training -----------------------------------------------------------------------
    def compute_losses(self, samples: Sequence[TraceSample], generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """L_text, L_flow (reasoning samples) and L_action (action samples) and their total."""
        cfg = self.config
        losses: dict[str, torch.Tensor] = {}
        zero = torch.zeros((), device=self.device)
        if cfg.uses_trace:
            seqs = []
            for s in samples:
                seq = self._prefix(s.instruction, self.encode_images(s.obs0[None])[0])
                kfs = self._keyframe_tokens(s.keyframes, len(s.captions))
                self._add_trace(seq, s.captions, kfs, predict=True, noise=True, generator=generator)
                seqs.append(seq)
            hidden = self._run_segments(seqs)
            targets = torch.full(hidden.shape[:2], -100, dtype=torch.long)
            for i, s in enumerate(seqs):
                targets[i, : len(s)] = torch.as_tensor(s.target)
            targets = targets.to(self.device)
            logits = self.lm_head(hidden)
            losses["text"] = nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=-100)
            flows = [(i, f) for i, s in enumerate(seqs) for f in s.flow]
            if flows:
                x_tau = torch.stack([(1 - f[3]) * f[1] + f[3] * f[2] for _, f in flows])
                cond = torch.stack([hidden[i, f[0] : f[0] + self.n_img] for i, f in flows])
                tau = torch.stack([f[3] for _, f in flows])
                v = self.flow_head(x_tau, tau, cond)
                losses["flow"] = flow_loss(v, torch.stack([f[1] for _, f in flows]), torch.stack([f[2] for _, f in flows]))
            else:
                losses["flow"] = zero
        else:
            losses["text"] = losses["flow"] = zero
        act_samples = [s for s in samples if s.actions is not None]
        if act_samples:
            seqs = [self._action_sequence(s.instruction, s.obs0, s.captions, s.keyframes, s.obs, s.state) for s in act_samples]
            hidden = self._run_segments(seqs)
            h = torch.stack([hidden[i, s.act_pos] for i, s in enumerate(seqs)])
            pred = self.action_head(h).reshape(len(seqs), cfg.chunk_size, cfg.action_dim)
            target = torch.stack([torch.as_tensor(np.asarray(s.actions, dtype=np.float32)) for s in act_samples])
            target = (target.to(self.device) - self.action_mean) / self.action_std
            losses["action"] = torch.mean(torch.abs(pred - target))
        else:
            losses["action"] = zero
        losses["total"] = cfg.text_weight * losses["text"] + cfg.flow_weight * losses["flow"] + cfg.action_weight * losses["action"]
        return losses

    def _keyframe_tokens(self, keyframes: Sequence[np.ndarray | None], n: int) -> list[torch.Tensor | None]:
        """Latent tokens per stage (None where a keyframe is absent or the variant has none)."""
        if not self.config.uses_keyframes:
            return [None] * n
        return [None if k is None else self.encode_images(np.asarray(k)[None])[0] for k in keyframes]

    def _context(self, instruction, obs0, captions, keyframes) -> _Segments:
        """Instruction, o_0 and the clean trace: the prefix every decode conditions on."""
        o0 = self.encode_images(np.asarray(obs0)[None])[0] if self.config.uses_trace else None
        seq = self._prefix(instruction, o0)
        self._add_trace(seq, captions, self._keyframe_tokens(keyframes, len(captions)), predict=False, noise=False)
        return seq

    def _action_sequence(self, instruction, obs0, captions, keyframes, obs, state) -> _Segments:
        """The full (uncached) context of one decode: prefix + clean trace + execution segment."""
        seq = self._context(instruction, obs0, captions, keyframes)
        self._add_execution(seq, self.encode_images(np.asarray(obs)[None])[0], state)
        return seq

    # ---- inference: actions ---------------------------------------------------------------
    def _actions_from_hidden(self, h: torch.Tensor) -> np.ndarray:
        cfg = self.config
        chunk = self.action_head(h).reshape(cfg.chunk_size, cfg.action_dim)
        return (chunk * self.action_std + self.action_mean).float().cpu().numpy()

    @torch.no_grad()
    def build_prefix(self, instruction: str, obs0: np.ndarray, captions: Sequence[str], keyframes: Sequence[np.ndarray | None]):
        """Run instruction, o_0 and the trace once into a KV cache (the cached context z)."""
        seq = self._context(instruction, obs0, captions, keyframes)
        cache = self.new_cache()
        self.run(torch.cat(seq.embeds)[None], torch.as_tensor(seq.block)[None], cache=cache)
        return cache

    @torch.no_grad()
    def decode_actions(self, cache, obs: np.ndarray, state: np.ndarray) -> np.ndarray:
        """P(a_t | o_t, I, z): run only o_t, state and [ACT] against the cached prefix → (K, 7)."""
        past = cache.get_seq_length()
        seq = _Segments()
        self._add_execution(seq, self.encode_images(np.asarray(obs)[None])[0], state)
        hidden = self.run(torch.cat(seq.embeds)[None], torch.as_tensor(seq.block)[None], cache=cache)
        truncate_cache(cache, past)
        return self._actions_from_hidden(hidden[0, seq.act_pos])

    @torch.no_grad()
    def decode_actions_uncached(self, instruction, obs0, captions, keyframes, obs, state) -> np.ndarray:
        """The same prediction from the full context, for tests and the caching benchmark."""
        seq = self._action_sequence(instruction, obs0, captions, keyframes, obs, state)
        hidden = self._run_segments([seq])
        return self._actions_from_hidden(hidden[0, seq.act_pos])

    # ---- inference: the trace -------------------------------------------------------------
    @torch.no_grad()
    def generate_trace(
        self,
        instruction: str,
        obs0: np.ndarray,
        temperature: float = 0.0,
        generator: torch.Generator | None = None,
        max_stages: int | None = None,
    ):
        """Alternate caption decoding and keyframe ODE sampling up to [EOT] or ``max_stages``.

        Returns ``(Trace, cache)``; the cache holds the whole prefix (instruction, o_0, trace).
        """
        from ivlr_gym.trace import Stage, Trace

        cfg = self.config
        max_stages = max_stages or cfg.max_stages
        cache = self.new_cache()
        o0 = self.encode_images(np.asarray(obs0)[None])[0]
        seq = self._prefix(instruction, o0 if cfg.uses_trace else None)
        hidden = self.run(torch.cat(seq.embeds)[None], torch.as_tensor(seq.block)[None], cache=cache)
        last = hidden[0, -1]
        stages: list[Stage] = []
        if not cfg.uses_trace:
            return Trace([], instruction=instruction, metadata={"variant": cfg.variant}), cache
        while len(stages) < max_stages:
            caption_ids: list[int] = []
            if cfg.uses_captions:
                tok = self._pick(self.lm_head(last), self._allowed_tokens(first=True), temperature, generator)
                if tok == self.eot_id:
                    break
                while tok not in (self.img_id, self.eoc_id) and len(caption_ids) < cfg.max_caption_tokens:
                    caption_ids.append(tok)
                    last = self._feed_token(cache, tok)
                    tok = self._pick(self.lm_head(last), self._allowed_tokens(first=False), temperature, generator)
                end = self.img_id if cfg.uses_keyframes else self.eoc_id  # forced at the length cap
            else:
                end = self._pick(self.lm_head(last), [self.img_id, self.eot_id], temperature, generator)
                if end == self.eot_id:
                    break
            last = self._feed_token(cache, end)
            keyframe = None
            if cfg.uses_keyframes:
                tokens = self._sample_keyframe(cache, generator)
                last = self._feed_block(cache, tokens)
                keyframe = self.decode_tokens(tokens[None])[0]
            stages.append(Stage(caption=self.tokenizer.decode(caption_ids).strip(), keyframe=keyframe))
        self._feed_token(cache, self.eot_id)
        return Trace(stages, instruction=instruction, metadata={"variant": cfg.variant}), cache

    def _allowed_tokens(self, first: bool) -> list[int]:
        """Vocabulary open to caption decoding: never pad/bos/unk; the stage end per variant.
        [EOT] only opens a stage (ending the trace), never inside a caption. Cached: the
        list spans the whole vocabulary (152 k entries for Qwen2.5)."""
        cached = self.__dict__.setdefault("_allowed_cache", {})
        if first not in cached:
            banned = {self.pad_id, self.bos_id, self.tokenizer.unk_token_id}
            banned.add(self.eoc_id if self.config.uses_keyframes else self.img_id)
            if not first:
                banned.add(self.eot_id)
            cached[first] = [i for i in range(self.lm_head.out_features) if i not in banned]
        return cached[first]

    @staticmethod
    def _pick(logits: torch.Tensor, allowed: list[int] | None, temperature: float, generator) -> int:
        if allowed is not None:
            mask = torch.full_like(logits, float("-inf"))
            mask[allowed] = 0.0
            logits = logits + mask
        if temperature <= 0:
            return int(torch.argmax(logits))
        probs = torch.softmax(logits / temperature, dim=-1)
        return int(torch.multinomial(probs, 1, generator=generator))

    def _feed_token(self, cache, tok: int) -> torch.Tensor:
        hidden = self.run(self._embed_ids([tok])[None], torch.full((1, 1), -1), cache=cache)
        return hidden[0, -1]

    def _block_inputs(self, tokens: torch.Tensor, tau: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Timestep token + one image block as a new segment (block ids only matter within it)."""
        embeds = torch.cat([self._time_token(tau), self.patch_in(tokens) + self.patch_pos])[None]
        return embeds, torch.tensor([[-1] + [0] * self.n_img])

    def _feed_block(self, cache, tokens: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
        return self.run(*self._block_inputs(tokens, tau), cache=cache)[0, -1]

    def _sample_keyframe(self, cache, generator) -> torch.Tensor:
        """ODE from noise to a keyframe latent; each velocity call runs the noisy block
        against the cached context and crops the cache back afterwards."""
        past = cache.get_seq_length()

        def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            hidden = self.run(*self._block_inputs(x[0], tau[0]), cache=cache)[:, 1:]
            truncate_cache(cache, past)
            return self.flow_head(x, tau, hidden)

        x0 = torch.randn((1, self.n_img, self.token_dim), generator=generator).to(self.device, self.act_query.dtype)
        cfg = self.config
        return ode_sample(velocity, x0, steps=cfg.flow_steps, method=cfg.sampler, shift=cfg.time_shift)[0]

    # ---- persistence --------------------------------------------------------------------
    @classmethod
    def from_backbone(cls, path: str | os.PathLike, config: IVLRConfig, codec=None) -> "IVLRModel":
        """Start from a local Hugging Face Qwen2 directory (e.g. Show-o2's / Qwen2.5-1.5B's LM):
        its weights and tokenizer; the trace tokens are added and the embeddings resized."""
        from transformers import Qwen2ForCausalLM

        from ivlr_gym.model.tokenizer import load_tokenizer

        path = Path(path)
        if not (path / CONFIG_FILE).exists():
            raise CheckpointError(f"{path} is not a Hugging Face model directory (no {CONFIG_FILE})")
        tokenizer = load_tokenizer(path)
        lm = Qwen2ForCausalLM.from_pretrained(str(path), local_files_only=True, attn_implementation="sdpa")
        lm.resize_token_embeddings(len(tokenizer))
        backbone_cfg = {k: v for k, v in lm.config.to_dict().items() if k in config.backbone or k in _QWEN_SHAPE_KEYS}
        config = IVLRConfig.from_dict({**config.to_dict(), "backbone": backbone_cfg})
        model = cls(config, tokenizer, codec=codec, backbone=lm.model)
        if not model.tied_lm_head:
            model.lm_head.weight.data.copy_(lm.lm_head.weight.data)
        return model

    def save_pretrained(self, folder: str | os.PathLike) -> Path:
        """config.json + model.safetensors (codec and action statistics included) + tokenizer."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        meta = {
            "ivlr": self.config.to_dict(),
            "backbone": self.backbone.config.to_dict(),
            "codec": self.codec.config_dict(),
            "action_mean": self.action_mean.tolist(),
            "action_std": self.action_std.tolist(),
            "format": 1,
        }
        (folder / CONFIG_FILE).write_text(json.dumps(meta, indent=2, default=str))
        state = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        if self.tied_lm_head:  # safetensors stores no shared tensors; it is re-tied on load
            state.pop("lm_head.weight")
        save_file(state, str(folder / WEIGHTS_FILE), metadata={"format": "pt"})
        self.tokenizer.save_pretrained(str(folder))
        return folder

    @classmethod
    def from_pretrained(cls, folder: str | os.PathLike, variant: str | None = None) -> "IVLRModel":
        """Rebuild from :meth:`save_pretrained`; missing files or mismatched tensors raise
        :class:`CheckpointError` naming the file and the mismatch."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file
        from transformers import Qwen2Config, Qwen2Model

        from ivlr_gym.model.codec import build_codec
        from ivlr_gym.model.tokenizer import load_tokenizer

        folder = Path(folder)
        for name in (CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE):
            if not (folder / name).exists():
                raise CheckpointError(f"checkpoint {folder} has no {name}; save it with IVLRModel.save_pretrained")
        try:
            meta = json.loads((folder / CONFIG_FILE).read_text())
            config = IVLRConfig.from_dict(meta["ivlr"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{folder / CONFIG_FILE} is not an IVLR config: {exc}") from exc
        if variant is not None and variant != config.variant:
            raise CheckpointError(
                f"{folder / CONFIG_FILE} is a {config.variant!r} checkpoint, but variant {variant!r} was asked for"
            )
        tokenizer = load_tokenizer(folder)
        qcfg = Qwen2Config(**{k: v for k, v in meta["backbone"].items() if k not in ("transformers_version",)})
        qcfg._attn_implementation = "sdpa"
        model = cls(config, tokenizer, codec=build_codec(meta["codec"]), backbone=Qwen2Model(qcfg))
        try:
            state = load_file(str(folder / WEIGHTS_FILE))
        except (SafetensorError, OSError, RuntimeError) as exc:
            raise CheckpointError(f"{folder / WEIGHTS_FILE} is not a readable safetensors file: {exc}") from exc
        expected = model.state_dict()
        if model.tied_lm_head:
            expected.pop("lm_head.weight")
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        wrong = [
            f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
            for k in expected
            if k in state and state[k].shape != expected[k].shape
        ]
        if missing or unexpected or wrong:
            raise CheckpointError(
                f"{folder / WEIGHTS_FILE} does not match its config: "
                + "; ".join(
                    part
                    for part in (
                        f"missing {missing[:5]}" if missing else "",
                        f"unexpected {unexpected[:5]}" if unexpected else "",
                        f"wrong shapes {wrong[:5]}" if wrong else "",
                    )
                    if part
                )
            )
        model.load_state_dict(state, strict=not model.tied_lm_head)
        model.eval()
        return model

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


def truncate_cache(cache, length: int) -> None:
    """Drop cached positions past ``length`` (transformers 5 crops by a negative count)."""
    extra = cache.get_seq_length() - length
    if extra > 0:
        cache.crop(-extra)


_QWEN_SHAPE_KEYS = (
    "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads",
    "max_position_embeddings", "rms_norm_eps", "rope_theta", "vocab_size", "tie_word_embeddings",
)


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded (missing file, corrupt weights, mismatch)."""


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
    parts = {
        "backbone": sum(p.numel() for p in model.backbone.parameters()),
        "codec": sum(p.numel() for p in model.codec.parameters()),
        "heads": sum(  # the LM head is not counted again when tied to the input embedding
            p.numel()
            for m in (model.flow_head, model.action_head, model.patch_in, model.time_in, model.state_in)
            + (() if model.tied_lm_head else (model.lm_head,))
            for p in m.parameters()
        ),
    }
    parts["total"] = sum(p.numel() for p in model.parameters())
    return parts

