"""The IVLR transformer's sequences as integer arrays: what each position is, where its
embedding comes from, whom it may attend to, what it must predict.

Why arrays and not lists of embeddings: a training batch then costs one embedding gather per
input kind, one attention mask built from three integer tensors, and one backbone call, however
many samples it packs; inference builds its rows with the same code, so training and inference
cannot drift apart.

Layout of one row (``t(τ)`` a timestep token, ``■`` an image block of ``n_img`` latent tokens
that attend to each other bidirectionally; the stage end is ``[IMG]`` when a keyframe follows
and ``[EOC]`` when it does not — text-only traces, or a masked keyframe)::

    [BOS] instruction                    shared prefix (never a loss target)
    t(1) ■ o_0                           (variants with a trace)
    per stage:  caption [IMG] (t(τ) ■ x_τ) t(1) ■ k    or    caption [EOC]
    [EOT]
    per action query j:  t(1) ■ o_t (one block per camera)  state  [ACT]

Attention: causal, bidirectional inside each block, and *segmented*: every position belongs to
the shared prefix (segment 0) or to a private segment. A private segment sees the shared
positions before it and itself; nothing sees into a private segment from outside. Two kinds of
private segments exist:

* the noisy copy ``t(τ) ■ x_τ`` of a keyframe (reasoning rows only): it carries the flow-matching
  input, sees the context up to its ``[IMG]`` and shares its position ids with the clean copy
  that follows — exactly what the ODE sampler's query sees at inference — while every later
  position sees the clean keyframe, as generation does after sampling it (train as you infer);
* each action query: it sees the whole prefix and itself and gets position ids that start where
  the prefix ends, exactly what a cached decode sees. Packing several queries behind one prefix
  therefore gives each of them the same hidden states as a sequence of its own.

In a *gated* layout (``IVLRConfig.trace_read``) an action query sees only the instruction part
of the prefix, and its position ids start right after the instruction, as in a no-trace row;
the trace (o_0 to ``[EOT]``, the ``trace`` column) reaches it through the gated reader after
the backbone.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np
import torch

KIND_PAD, KIND_TEXT, KIND_TIME, KIND_IMAGE, KIND_STATE, KIND_ACT = range(6)
SHARED = 0
"""Segment id of the shared prefix."""
IGNORE = -100
"""Target of positions that predict nothing (torch's cross-entropy ignore index)."""


@dataclass(frozen=True)
class SpecialIds:
    """Token ids the sequences need from the tokenizer."""

    bos: int
    eoc: int
    img: int
    eot: int
    mask: int
    pad: int


@dataclass
class Context:
    """The six inputs of one decode: P(a_t | o_t, I, z) with z = (o_0, captions, keyframes).

    Images are uint8 (H, W, 3) arrays; ``obs`` maps camera keys (``image``, ``wrist_image``) to
    the live frames. Only what a call needs must be set (``generate_trace`` reads the
    instruction and ``obs0``; ``build_prefix`` the trace too; a decode ``obs`` and ``state``).
    """

    instruction: str
    obs0: np.ndarray | None = None
    captions: Sequence[str] = ()
    keyframes: Sequence[np.ndarray | None] = ()
    obs: dict[str, np.ndarray] | None = None
    state: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.obs is not None and not isinstance(self.obs, dict):
            self.obs = {"image": self.obs}  # a bare frame is the third-person camera
        self.captions = list(self.captions)
        self.keyframes = list(self.keyframes) if len(self.keyframes) else [None] * len(self.captions)
        if len(self.keyframes) != len(self.captions):
            raise ValueError(
                f"Context has {len(self.captions)} captions but {len(self.keyframes)} keyframes; give one "
                "keyframe (or None) per stage"
            )

    @classmethod
    def from_trace(cls, instruction: str, obs0: np.ndarray, trace, **live) -> "Context":
        """The context of a :class:`~ivlr_gym.trace.Trace` (its captions and keyframes);
        ``live``: ``obs``/``state`` of a decode."""
        stages = trace.stages
        return cls(instruction, obs0, [s.caption for s in stages], [s.keyframe for s in stages], **live)


@dataclass
class StageInput:
    """One stage as the row builder takes it: token ids and latent tokens, already chosen."""

    caption_ids: Sequence[int]
    keyframe: torch.Tensor | np.ndarray | None
    """(n_img, token_dim) latent tokens, None when absent (masked or a text-only trace)."""
    noise: tuple[np.ndarray | torch.Tensor, float] | None = None
    """(x0, τ) of the keyframe's noisy copy — only in reasoning rows."""


@dataclass
class RowLayout:
    """What the model's variant puts in a row."""

    uses_trace: bool
    uses_captions: bool
    uses_keyframes: bool
    n_img: int
    keyframe_residual: bool = False
    """L_flow's target is each keyframe minus o_0 (``IVLRConfig.keyframe_residual``)."""
    gated_trace: bool = False
    """Action queries see only the instruction and start their position ids after it
    (``IVLRConfig.trace_read == "gated"``); they read the trace through the gated reader."""


class RowBuilder:
    """Appends the pieces of one row; :func:`collate` stacks finished rows into a batch.

    Images are referenced by their index in the builder's own list (``images``); the batch
    concatenates the lists of all rows.
    """

    def __init__(
        self, ids: SpecialIds, layout: RowLayout, start: int = 0, query_start: int | None = None, in_trace: bool = False
    ) -> None:
        """``start``: position id of the first new position (the length of a cached prefix the
        row continues; every cached position counts as shared). ``query_start``: where the
        cached instruction ends (the first position id of a gated layout's queries);
        ``in_trace``: the row continues a trace, so its shared positions are trace positions."""
        self.ids = ids
        self.layout = layout
        self._cols: dict[str, list[np.ndarray | int | float | bool]] = {name: [] for name in _COLUMNS}
        self._lengths: list[int] = []
        self.images: list[torch.Tensor | np.ndarray] = []
        self.states: list[np.ndarray] = []
        self.flows: list[tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor, float]] = []
        """(x0, x1, τ) of each noisy block, in position order."""
        self.actions: list[np.ndarray] = []
        self.action_pad: list[np.ndarray] = []
        self.aux: list[np.ndarray] = []
        """Each query's auxiliary targets (empty when the row has none)."""
        self.length = 0
        self.next_position = int(start)
        self.query_start = query_start
        """Position id after the instruction, where a gated layout's queries start."""
        self._in_trace = in_trace
        self._last_shared = -1
        self._blocks = 0
        self._segments = 0
        self._pending_target: list[tuple[int, int]] = []

    # ---- low-level pieces ---------------------------------------------------------------
    def _append(self, n: int, **cols: np.ndarray | int | float) -> int:
        """Append ``n`` positions; a scalar column value is kept as a scalar (spread over its
        ``n`` positions only in :meth:`columns`: rows are built per sample in the loader)."""
        start = self.length
        if self._in_trace and cols.get("segment", SHARED) == SHARED:
            cols["trace"] = True
        for name in _COLUMNS:
            value = cols.get(name, _DEFAULTS[name])
            if not isinstance(value, _SCALARS):
                value = np.asarray(value, dtype=_DTYPES[name])
                if value.ndim == 0:
                    value = value.item()
            self._cols[name].append(value)
        self._lengths.append(n)
        self.length += n
        return start

    def _shared_positions(self, n: int) -> np.ndarray:
        pos = np.arange(self.next_position, self.next_position + n)
        self.next_position += n
        return pos

    def text(self, ids: Sequence[int], predict: bool) -> None:
        """Shared text tokens; with ``predict`` each is the next-token target of the shared
        position before it (L_text)."""
        ids = [int(i) for i in ids]
        if not ids:
            return
        if predict:
            if self._last_shared < 0:
                raise ValueError("a predicted token cannot open the sequence")
            self._pending_target.append((self._last_shared, ids[0]))  # written by columns()
        targets = np.full(len(ids), IGNORE)
        if predict:
            targets[:-1] = ids[1:]
        start = self._append(
            len(ids), kind=KIND_TEXT, token=ids, position=self._shared_positions(len(ids)), target=targets
        )
        self._last_shared = start + len(ids) - 1

    def _image_block(
        self, tokens, tau: float, segment: int, positions: np.ndarray, noisy: bool = False, reader: bool = False
    ) -> tuple[int, int]:
        """Timestep token + one block; returns (start of the block tokens, image index)."""
        n = self.layout.n_img
        self.images.append(tokens)
        image_index = len(self.images) - 1
        self._append(1, kind=KIND_TIME, tau=tau, segment=segment, position=positions[0], reader=reader)
        start = self._append(
            n,
            kind=KIND_IMAGE,
            image=image_index * n + np.arange(n),
            patch=np.arange(n),
            tau=tau,
            segment=segment,
            block=self._blocks,
            position=positions[1:],
            noisy=int(noisy),
            reader=reader,
        )
        self._blocks += 1
        return start, image_index

    def shared_image(self, tokens) -> int:
        """A clean image (o_0 or a keyframe) in the shared prefix; returns its image index."""
        positions = self._shared_positions(1 + self.layout.n_img)
        start, index = self._image_block(tokens, 1.0, SHARED, positions)
        self._last_shared = start + self.layout.n_img - 1
        return index

    def private_image(self, tokens, tau: float, noisy: bool = False) -> None:
        """An image block in a private segment of its own, with the position ids the next
        shared image will get (the query of one ODE velocity step at inference)."""
        self._segments += 1
        positions = np.arange(self.next_position, self.next_position + 1 + self.layout.n_img)
        self._image_block(tokens, tau, self._segments, positions, noisy=noisy)

    def noisy_image(self, x0, x1, tau: float) -> None:
        """The flow-matching copy x_τ = τ·x1 + (1 − τ)·x0 of the keyframe x1 that follows."""
        x_tau = tau * _as_float(x1) + (1.0 - tau) * _as_float(x0)
        self.private_image(x_tau, tau, noisy=True)
        self.flows.append((x0, x1, float(tau)))

    def begin_trace(self) -> None:
        """The instruction ends here: shared positions from now on are the trace's (o_0
        included), hidden from the queries of a gated layout."""
        self.query_start = self.next_position
        self._in_trace = True

    # ---- rows ------------------------------------------------------------------------------
    def prefix(self, instruction_ids: Sequence[int], obs0, stages: Sequence[StageInput], predict: bool) -> None:
        """Instruction, o_0 and the trace up to [EOT]; ``predict`` makes the trace a target."""
        lay, ids = self.layout, self.ids
        self.text([ids.bos, *instruction_ids], predict=False)
        if not lay.uses_trace:
            return
        if obs0 is None:
            raise ValueError("variants with a trace need o_0")
        self.begin_trace()
        self.shared_image(obs0)
        for stage in stages:
            has_kf = lay.uses_keyframes and stage.keyframe is not None
            caption = list(stage.caption_ids) if lay.uses_captions else []
            self.text(caption + [ids.img if has_kf else ids.eoc], predict)
            if has_kf:
                if stage.noise is not None:
                    target = _as_float(stage.keyframe) - _as_float(obs0) if lay.keyframe_residual else stage.keyframe
                    self.noisy_image(stage.noise[0], target, stage.noise[1])
                self.shared_image(stage.keyframe)
        self.text([ids.eot], predict)
        self._in_trace = False

    def query(self, obs_tokens: Sequence, state: np.ndarray, aux: np.ndarray | None = None) -> None:
        """One action query (a private segment): a block per camera, the state, [ACT];
        ``aux``: the query's auxiliary targets (``IVLRConfig.aux_dim``), if it has any."""
        self._segments += 1
        seg = self._segments
        gated = self.layout.gated_trace and self.query_start is not None
        base = self.query_start if gated else self.next_position
        offset = 0
        for tokens in obs_tokens:
            positions = np.arange(base + offset, base + offset + 1 + self.layout.n_img)
            self._image_block(tokens, 1.0, seg, positions, reader=True)
            offset += 1 + self.layout.n_img
        self.states.append(np.asarray(state, dtype=np.float32))
        if aux is not None:
            self.aux.append(np.asarray(aux, dtype=np.float32))
        self._append(1, kind=KIND_STATE, segment=seg, position=base + offset, reader=True)
        self._append(1, kind=KIND_ACT, segment=seg, position=base + offset + 1, reader=True)

    def action_target(self, actions: np.ndarray, pad: np.ndarray) -> None:
        """The (K, A) chunk the last query must predict; ``pad`` marks steps past the episode."""
        self.actions.append(np.asarray(actions, dtype=np.float32))
        self.action_pad.append(np.asarray(pad, dtype=bool))

    def columns(self) -> dict[str, np.ndarray]:
        lengths = np.asarray(self._lengths, dtype=np.int64)
        part_of = np.repeat(np.arange(len(lengths)), lengths)  # which append each position came from
        starts = np.cumsum(lengths) - lengths
        cols = {}
        for name, parts in self._cols.items():
            scalars = np.array([0 if isinstance(p, np.ndarray) else p for p in parts], dtype=_DTYPES[name])
            out = scalars[part_of] if len(parts) else np.zeros(0, _DTYPES[name])
            for i, p in enumerate(parts):
                if isinstance(p, np.ndarray):
                    out[starts[i] : starts[i] + lengths[i]] = p
            cols[name] = out
        for index, token in self._pending_target:
            cols["target"][index] = token
        return cols


_SCALARS = (int, float, bool, np.integer, np.floating, np.bool_)
_COLUMNS = (
    "kind", "token", "image", "patch", "tau", "segment", "block", "position", "target", "noisy", "trace", "reader",
)  # fmt: skip
_DTYPES = {
    "kind": np.int64, "token": np.int64, "image": np.int64, "patch": np.int64, "tau": np.float32,
    "segment": np.int64, "block": np.int64, "position": np.int64, "target": np.int64, "noisy": np.bool_,
    "trace": np.bool_, "reader": np.bool_,
}  # fmt: skip
_DEFAULTS = {
    "kind": KIND_PAD, "token": 0, "image": -1, "patch": 0, "tau": 1.0, "segment": SHARED, "block": -1,
    "position": 0, "target": IGNORE, "noisy": False, "trace": False, "reader": False,
}  # fmt: skip


@dataclass
class PackedBatch:
    """A batch of rows as tensors (B rows, L positions), ready for ``IVLRModel.embed``.

    Per-position columns are (B, L); ``images`` holds every latent image the batch references
    ((N, n_img, token_dim); a position's ``image`` indexes its flattened tokens), ``states`` the
    query states and ``actions`` / ``action_pad`` the query targets, each in row-major order of
    their positions; ``flow_*`` describe the noisy keyframe blocks in the same order.
    """

    kind: torch.Tensor
    token: torch.Tensor
    image: torch.Tensor
    patch: torch.Tensor
    tau: torch.Tensor
    segment: torch.Tensor
    block: torch.Tensor
    position: torch.Tensor
    target: torch.Tensor
    noisy: torch.Tensor
    """True on the image tokens of noisy keyframe copies (the flow head's inputs)."""
    trace: torch.Tensor
    """True on the trace's shared positions (o_0 to ``[EOT]``): what a gated reader reads."""
    reader: torch.Tensor
    """True on the positions of action queries."""
    images: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor | None = None
    action_pad: torch.Tensor | None = None
    flow_x0: torch.Tensor | None = None
    flow_x1: torch.Tensor | None = None
    flow_tau: torch.Tensor | None = None
    aux_targets: torch.Tensor | None = None
    """(queries, aux_dim) auxiliary targets, in the order of the [ACT] positions."""
    sample_ids: list[str] = field(default_factory=list)

    @property
    def valid(self) -> torch.Tensor:
        return self.kind != KIND_PAD

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> "PackedBatch":
        """Tensors on ``device``; float tensors in ``dtype`` (positions and ids stay integers)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if torch.is_tensor(value):
                value = value.to(device)
                if dtype is not None and value.is_floating_point():
                    value = value.to(dtype)
            out[f.name] = value
        return PackedBatch(**out)

    def slice(self, end: int) -> "PackedBatch":
        """The first ``end`` positions of every row (the per-sample tensors are kept whole)."""
        per_position = {name: getattr(self, name)[:, :end] for name in _COLUMNS}
        return PackedBatch(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **per_position})

    @property
    def num_queries(self) -> int:
        return int((self.kind == KIND_ACT).sum())


def collate(rows: Sequence[RowBuilder], token_dim: int, sample_ids: Sequence[str] = ()) -> PackedBatch:
    """Right-pad finished rows into one :class:`PackedBatch`."""
    if not rows:
        raise ValueError("collate needs at least one row")
    cols = [r.columns() for r in rows]
    width = max(len(c["kind"]) for c in cols)
    out: dict[str, np.ndarray] = {}
    n_img = rows[0].layout.n_img
    image_offset = 0
    for name in _COLUMNS:
        out[name] = np.full((len(rows), width), _DEFAULTS[name], dtype=_DTYPES[name])
    for i, (row, c) in enumerate(zip(rows, cols)):
        n = len(c["kind"])
        for name in _COLUMNS:
            out[name][i, :n] = c[name]
        img = out["image"][i, :n]
        img[img >= 0] += image_offset * n_img
        image_offset += len(row.images)
    images = [_as_float(im) for r in rows for im in r.images]
    batch = {name: torch.from_numpy(arr) for name, arr in out.items()}
    states = [s for r in rows for s in r.states]
    flows = [f for r in rows for f in r.flows]
    actions = [a for r in rows for a in r.actions]
    pads = [p for r in rows for p in r.action_pad]
    aux = [a for r in rows for a in r.aux]
    if aux and len(aux) != len(states):
        raise ValueError(f"{len(aux)} of {len(states)} queries carry auxiliary targets; give every query some or none")
    return PackedBatch(
        **batch,
        images=torch.stack(images) if images else torch.zeros(0, n_img, token_dim),
        states=torch.as_tensor(np.stack(states)) if states else torch.zeros(0, 0),
        actions=torch.as_tensor(np.stack(actions)) if actions else None,
        action_pad=torch.as_tensor(np.stack(pads)) if pads else None,
        flow_x0=torch.stack([_as_float(f[0]) for f in flows]) if flows else None,
        flow_x1=torch.stack([_as_float(f[1]) for f in flows]) if flows else None,
        flow_tau=torch.tensor([f[2] for f in flows], dtype=torch.float32) if flows else None,
        aux_targets=torch.as_tensor(np.stack(aux)) if aux else None,
        sample_ids=list(sample_ids),
    )


def _as_float(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Latent tokens as a float32 tensor (the cache stores float16 numpy arrays)."""
    return x.float() if torch.is_tensor(x) else torch.from_numpy(np.asarray(x, dtype=np.float32))


def attention_allowed(
    segment: torch.Tensor,
    block: torch.Tensor,
    valid: torch.Tensor,
    past: int = 0,
    hide_trace: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None,
) -> torch.Tensor:
    """Boolean (B, n, past + n): who each new position may attend to (see the module docstring).

    ``past`` cached positions (a shared prefix) are visible to every new position. Padding
    positions see only themselves, so no softmax row is empty. ``hide_trace``: ``(reader,
    trace, past_trace)`` of a gated layout — the positions of action queries (B, n) see none of
    the trace positions, new (B, n) or cached (B, past).
    """
    b, n = segment.shape
    q = torch.arange(n, device=segment.device)[:, None]
    k = torch.arange(n, device=segment.device)[None, :]
    seg_q, seg_k = segment[:, :, None], segment[:, None, :]
    same_block = (block[:, :, None] == block[:, None, :]) & (block[:, :, None] >= 0)
    allowed = ((seg_k == SHARED) | (seg_k == seg_q)) & ((k <= q)[None] | same_block) & valid[:, None, :]
    reader = None
    if hide_trace is not None:
        reader, trace, past_trace = hide_trace
        allowed = allowed & ~(reader[:, :, None] & trace[:, None, :])
    allowed = allowed | torch.eye(n, dtype=torch.bool, device=segment.device)[None]
    if past:
        seen = torch.ones(b, n, past, dtype=torch.bool, device=segment.device)
        if reader is not None and past_trace is not None:
            seen = ~(reader[:, :, None] & past_trace[:, None, :])
        allowed = torch.cat([seen, allowed], dim=-1)
    return allowed


def attention_bias(allowed: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Additive mask (B, 1, n, m) for the backbone from a boolean one."""
    bias = torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)
    return bias.masked_fill(~allowed, torch.finfo(dtype).min)[:, None]
