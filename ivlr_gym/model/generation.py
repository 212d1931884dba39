"""Inference: generate the trace from (I, o_0), cache it, decode action chunks against it.

At reset the prefix (instruction, o_0, trace) is run once into a key/value cache; every decode
runs only the live observation, the state and ``[ACT]`` against it and crops the cache back,
so a step costs the same however long the trace is. Every piece is built with the same
:class:`~ivlr_gym.model.sequence.RowBuilder` as the training rows, so what the decoder meets
here is what it was trained on: clean keyframes after sampling, an ODE query that sees the
context up to its ``[IMG]``, an action query that sees the prefix and itself. The flow head
and the action head are asked through their interfaces
(:class:`~ivlr_gym.model.flow.KeyframeFlowHead`, :class:`~ivlr_gym.model.action_head.ActionHead`),
whichever flow head the config names.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from transformers import DynamicCache

from ivlr_gym.model.flow import ode_sample
from ivlr_gym.model.sequence import Context, PackedBatch, RowBuilder, collate

if TYPE_CHECKING:
    from ivlr_gym.trace import Trace


def check_keyframe_sampling(flow_steps: int | None, keyframe_noise: float) -> None:
    """Refuse keyframe-sampler settings ``generate_trace`` cannot honour (policies check them at
    construction, before any episode runs)."""
    if flow_steps is not None and (isinstance(flow_steps, bool) or not isinstance(flow_steps, int) or flow_steps < 1):
        raise ValueError(f"flow_steps must be an integer >= 1 (or unset: the model's), got {flow_steps!r}")
    if isinstance(keyframe_noise, bool) or not isinstance(keyframe_noise, (int, float)) or not keyframe_noise >= 0:
        raise ValueError(f"keyframe_noise must be a number >= 0 (1: the learnt distribution), got {keyframe_noise!r}")


class GenerationMixin:
    """Trace generation and cached decoding of :class:`~ivlr_gym.model.ivlr.IVLRModel`."""

    def new_cache(self, with_flow_head: bool = False):
        """The backbone's KV cache; ``with_flow_head`` adds the flow head's own cache if it has
        one (kept in step with it), which keyframe sampling needs while a trace is generated."""
        return PrefixCache(self.backbone.config, self.flow_head.new_cache() if with_flow_head else None)

    def _run_row(self, row: RowBuilder, cache=None) -> torch.Tensor:
        """Hidden states (n, d) of one row's new positions after ``cache`` (appended to it, and
        to the flow head's cache it carries: that head must see every position)."""
        hidden, batch, past = self._forward_row(row, cache)
        if isinstance(cache, PrefixCache) and self.trace_reader is not None:
            cache.add_trace(hidden[0][batch.trace[0]], row.query_start)
        head_cache = getattr(cache, "head", None)
        if head_cache is not None:
            self.flow_head.extend_cache(hidden, batch, self.time_embedder, past, head_cache)
        return hidden[0]

    def _forward_row(self, row: RowBuilder, cache=None) -> tuple[torch.Tensor, PackedBatch, int]:
        """The backbone alone over one row after ``cache``: hidden states (1, n, d), the row as a
        batch on the model's device, and the number of positions cached before it."""
        batch = collate([row], self.token_dim).to(self.device)
        past = cache.get_seq_length() if cache is not None else 0
        return self.run(self.embed(batch), batch, cache=cache), batch, past

    def context_row(self, ctx: Context, start: int = 0) -> RowBuilder:
        """Instruction, o_0 and the clean trace of ``ctx`` as one row (the cached context z)."""
        row = self.new_row(start)
        obs0 = self.encode_images(np.asarray(ctx.obs0)[None])[0] if self.config.uses_trace else None
        row.prefix(self.tokens(ctx.instruction), obs0, self.stage_inputs(ctx), predict=False)
        return row

    # ---- actions ----------------------------------------------------------------------------
    @torch.no_grad()
    def build_prefix(self, ctx: Context):
        """Run instruction, o_0 and the trace once into a KV cache."""
        cache = self.new_cache()
        self._run_row(self.context_row(ctx), cache)
        return cache

    @torch.no_grad()
    def decode_actions(self, cache, obs: dict[str, np.ndarray] | np.ndarray, state: np.ndarray) -> np.ndarray:
        """P(a_t | o_t, I, z): run only o_t, state and [ACT] against the cached prefix → (K, 7)."""
        past = cache.get_seq_length()
        row = self.new_row(start=past, query_start=getattr(cache, "query_start", None))
        row.query(self.observation_tokens(Context("", obs=obs).obs), state)
        hidden = self._run_row(row, cache)
        truncate_cache(cache, past)
        return self.action_head.decode(self._read_trace(hidden[-1], getattr(cache, "trace", None)))

    @torch.no_grad()
    def decode_actions_uncached(self, ctx: Context) -> np.ndarray:
        """The same prediction from the full context in one pass, for tests and benchmarks."""
        row = self.context_row(ctx)
        row.query(self.observation_tokens(ctx.obs), ctx.state)
        hidden, batch, _ = self._forward_row(row)
        return self.action_head.decode(self._read_trace(hidden[0, -1], hidden[0][batch.trace[0]]))

    def _read_trace(self, state: torch.Tensor, trace: torch.Tensor | None) -> torch.Tensor:
        """One ``[ACT]`` state (d,) through the gated reader over the trace states (M, d)."""
        if self.trace_reader is None:
            return state
        return self.trace_reader(state[None, None], trace[None])[0, 0]

    # ---- the trace --------------------------------------------------------------------------
    @torch.no_grad()
    def generate_trace(
        self,
        instruction: str,
        obs0: np.ndarray,
        temperature: float = 0.0,
        generator: torch.Generator | None = None,
        max_stages: int | None = None,
        flow_steps: int | None = None,
        keyframe_noise: float = 1.0,
    ) -> tuple["Trace", object]:
        """Alternate caption decoding and keyframe ODE sampling up to [EOT] or ``max_stages``.

        ``flow_steps`` replaces the config's ODE step count; ``keyframe_noise`` scales the ODE's
        starting noise (a temperature: 1 samples the learnt distribution, 0 its deterministic
        image of the mean noise, between them closer to its mode).
        Returns ``(Trace, cache)``; the cache holds the whole prefix (instruction, o_0, trace).
        """
        check_keyframe_sampling(flow_steps, keyframe_noise)
        from ivlr_gym.trace import Stage, Trace

        cfg, ids = self.config, self.special
        max_stages = max_stages or cfg.max_stages
        cache = self.new_cache(with_flow_head=cfg.uses_keyframes)
        row = self.new_row()
        row.text([ids.bos, *self.tokens(instruction)], predict=False)
        if not cfg.uses_trace:
            self._run_row(row, cache)
            return Trace([], instruction=instruction, metadata={"variant": cfg.variant}), cache
        obs0_tokens = self.encode_images(np.asarray(obs0)[None])[0]
        row.begin_trace()
        row.shared_image(obs0_tokens)
        last = self._run_row(row, cache)[-1]
        origin = obs0_tokens if cfg.keyframe_residual else None
        stages: list[Stage] = []
        while len(stages) < max_stages:
            caption_ids: list[int] = []
            if cfg.uses_captions:
                tok = self._pick(self.lm_head(last), self._allowed_tokens(first=True), temperature, generator)
                if tok == ids.eot:
                    break
                while tok not in (ids.img, ids.eoc) and len(caption_ids) < cfg.max_caption_tokens:
                    caption_ids.append(tok)
                    last = self._feed_token(cache, tok)
                    tok = self._pick(self.lm_head(last), self._allowed_tokens(first=False), temperature, generator)
                end = ids.img if cfg.uses_keyframes else ids.eoc  # forced at the length cap
            else:
                end = self._pick(self.lm_head(last), [ids.img, ids.eot], temperature, generator)
                if end == ids.eot:
                    break
            last = self._feed_token(cache, end)
            keyframe = None
            if cfg.uses_keyframes:
                tokens = self._sample_keyframe(cache, generator, flow_steps, keyframe_noise, origin)
                row = self.new_row(start=cache.get_seq_length(), in_trace=True)
                row.shared_image(tokens)
                last = self._run_row(row, cache)[-1]
                keyframe = self.decode_tokens(tokens[None])[0]
            stages.append(Stage(caption=self.tokenizer.decode(caption_ids).strip(), keyframe=keyframe))
        self._feed_token(cache, ids.eot)
        cache.head = None  # action decoding needs the backbone's cache only
        return Trace(stages, instruction=instruction, metadata={"variant": cfg.variant}), cache

    def _allowed_tokens(self, first: bool) -> torch.Tensor:
        """Vocabulary open to caption decoding: never pad/bos/unk/[MASK]; the stage end per
        variant. [EOT] only opens a stage (ending the trace), never inside a caption. Cached as
        an index tensor on the model's device: it spans the whole vocabulary (152 k entries for
        Qwen2.5), which as a Python list would be converted and copied to the GPU every token."""
        cached = self.__dict__.setdefault("_allowed_cache", {})
        key = (first, str(self.device))
        if key not in cached:
            ids = self.special
            banned = {ids.pad, ids.bos, ids.mask, self.tokenizer.unk_token_id}
            banned.add(ids.eoc if self.config.uses_keyframes else ids.img)
            if not first:
                banned.add(ids.eot)
            allowed = [i for i in range(self.lm_head.out_features) if i not in banned]
            cached[key] = torch.tensor(allowed, dtype=torch.long, device=self.device)
        return cached[key]

    @staticmethod
    def _pick(logits: torch.Tensor, allowed: list[int] | torch.Tensor | None, temperature: float, generator) -> int:
        if allowed is not None:
            mask = torch.full_like(logits, float("-inf"))
            mask[allowed] = 0.0
            logits = logits + mask
        if temperature <= 0:
            return int(torch.argmax(logits))
        probs = torch.softmax(logits.float() / temperature, dim=-1).cpu()
        return int(torch.multinomial(probs, 1, generator=generator))

    def _feed_token(self, cache, tok: int) -> torch.Tensor:
        """One trace token into the cache; returns its hidden state."""
        row = self.new_row(start=cache.get_seq_length(), in_trace=True)
        row.text([tok], predict=False)
        return self._run_row(row, cache)[-1]

    def _sample_keyframe(
        self, cache, generator, steps: int | None = None, noise: float = 1.0, origin: torch.Tensor | None = None
    ) -> torch.Tensor:
        """ODE from noise to a keyframe latent; each velocity call runs the noisy block in a
        private segment against the cached context and crops the cache back afterwards. With
        ``origin`` (o_0's tokens, ``keyframe_residual``) the ODE draws the offset from it."""
        past = cache.get_seq_length()

        def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            row = self.new_row(start=past)
            row.private_image(x[0], float(tau[0]), noisy=True)
            hidden, batch, _ = self._forward_row(row, cache)
            v = self.flow_head.velocity(hidden, batch, x, tau.to(x.dtype), self.time_embedder, past, cache.head)
            truncate_cache(cache, past)
            return v

        x0 = noise * torch.randn((1, self.n_img, self.token_dim), generator=generator).to(self.device, self.dtype)
        cfg = self.config
        x1 = ode_sample(velocity, x0, steps=steps or cfg.flow_steps, method=cfg.sampler, shift=cfg.time_shift)[0]
        return x1 if origin is None else x1 + origin.to(x1)


class PrefixCache(DynamicCache):
    """The backbone's KV cache, plus (``head``) the sequence flow head's while a trace is being
    generated; cropping crops both, so a private ODE query leaves neither behind. A gated
    model's cache also keeps the trace's last-layer states (``trace``, what its reader reads)
    and where the instruction ends (``query_start``)."""

    def __init__(self, config, head: DynamicCache | None = None) -> None:
        super().__init__(config=config)
        self.head = head
        self.trace: torch.Tensor | None = None
        self.query_start: int | None = None

    def add_trace(self, states: torch.Tensor, query_start: int | None) -> None:
        """Append a row's trace states (shared positions: a crop never removes them)."""
        if query_start is not None:
            self.query_start = query_start
        if len(states):
            self.trace = states if self.trace is None else torch.cat([self.trace, states])

    def crop(self, max_length: int) -> None:
        super().crop(max_length)
        if self.head is not None:
            self.head.crop(max_length)


def truncate_cache(cache, length: int) -> None:
    """Drop cached positions past ``length`` (transformers 5 crops by a negative count)."""
    extra = cache.get_seq_length() - length
    if extra > 0:
        cache.crop(-extra)
