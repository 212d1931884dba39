"""Trace augmentations of paper §3.5 — random trace noise and dynamic context masking — and
the masking the stress tests reuse, written once.

Masking never reorders or drops a stage: a masked caption token becomes ``[MASK]`` (same
count, same place), a masked keyframe leaves its stage with the caption alone (the stage then
ends with ``[EOC]``, which the model meets in training through this very code). Training masks
element by element with a probability (Bernoulli); the stress test masks an exact fraction
(``exact=True``). Numpy only: the wrappers use it without torch.

Example:
    >>> rng = np.random.default_rng(0)
    >>> mask_tokens([["grasp", "the", "cube"], ["lift", "it"]], 0.4, rng, "[MASK]", exact=True)
    [['grasp', '[MASK]', 'cube'], ['[MASK]', 'it']]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, TypeVar

import numpy as np

from ivlr_gym.model.tokenizer import MASK_TOKEN
from ivlr_gym.trace import Stage, Trace

T = TypeVar("T")


@dataclass
class AugmentConfig:
    """What the action rows of a training batch see instead of the clean pseudo-trace."""

    trace_noise: bool = True
    """Perturb keyframe latents (generated keyframes are never the clean encodings)."""
    trace_noise_prob: float = 0.5
    """Probability that one keyframe of an action row is perturbed."""
    trace_noise_std: float = 0.5
    """The perturbation is σ·ε with ε ~ N(0, I) and σ ~ U(0, trace_noise_std) (latents have unit variance)."""
    context_mask: bool = True
    """Dynamic context masking of caption tokens and whole keyframes."""
    mask_prob: float = 0.5
    """Probability that an action row's trace is masked at all."""
    text_mask_rate: float = 0.3
    """In a masked row, the probability that one caption token becomes ``[MASK]``."""
    keyframe_mask_rate: float = 0.3
    """In a masked row, the probability that one keyframe is dropped."""
    obs_shift: int = 1
    """Random shift of each live observation by up to this many latent cells in x and y
    (edges replicated; 0: off) — the random-crop augmentation of image BC, applied to cached
    latents. One cell of the tiny codec is 4 px of a 64 px frame."""
    prefix_shift: bool = False
    """Also shift a context row's trace prefix — o_0 and each keyframe, each by its own draw of
    up to ``obs_shift`` cells. Off, the prefix holds a training scene's exact latents, which the
    shifted live frames do not: a route for a trace variant to recall its demos rather than read
    the scene. Reasoning rows (o_0 as the planner's condition, keyframes as its targets) are
    never shifted."""

    def __post_init__(self) -> None:
        for name in ("trace_noise_prob", "mask_prob", "text_mask_rate", "keyframe_mask_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {value}")
        if self.obs_shift < 0:
            raise ValueError(f"AugmentConfig.obs_shift must be >= 0, got {self.obs_shift}")
        if self.trace_noise_std < 0:
            raise ValueError(f"AugmentConfig.trace_noise_std must be >= 0, got {self.trace_noise_std}")


def choose(n: int, rate: float, rng: np.random.Generator, exact: bool = False) -> np.ndarray:
    """Boolean (n,): which of n elements to mask — each with probability ``rate``, or exactly
    ``round(rate · n)`` of them chosen uniformly when ``exact``."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"mask rate must be in [0, 1], got {rate}")
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    if exact:
        out[rng.choice(n, size=int(round(rate * n)), replace=False)] = True
    else:
        out[:] = rng.random(n) < rate
    return out


def mask_tokens(
    stages: Sequence[Sequence[T]], rate: float, rng: np.random.Generator, mask: T, exact: bool = False
) -> list[list[T]]:
    """Replace caption tokens (ids or words) by ``mask``; the rate applies over the whole trace."""
    lengths = [len(s) for s in stages]
    chosen = choose(sum(lengths), rate, rng, exact)
    out, start = [], 0
    for stage, n in zip(stages, lengths):
        flags = chosen[start : start + n]
        out.append([mask if f else tok for tok, f in zip(stage, flags)])
        start += n
    return out


def mask_keyframes(present: Sequence[bool], rate: float, rng: np.random.Generator, exact: bool = False) -> list[bool]:
    """Which keyframes remain: ``rate`` of the present ones are dropped, the stages stay."""
    present = np.asarray(present, dtype=bool)
    keep = present.copy()
    idx = np.flatnonzero(present)
    keep[idx[choose(len(idx), rate, rng, exact)]] = False
    return keep.tolist()


def mask_trace(
    trace: Trace, text_rate: float, keyframe_rate: float, rng: np.random.Generator, exact: bool = True
) -> Trace:
    """The trace with caption words masked (``[MASK]``) and keyframes dropped, stage order kept
    — the trace-mask stress test, at exact fractions by default."""
    words = mask_tokens([s.caption.split() for s in trace.stages], text_rate, rng, MASK_TOKEN, exact)
    keep = mask_keyframes([s.keyframe is not None for s in trace.stages], keyframe_rate, rng, exact)
    stages = [
        Stage(
            caption=" ".join(w),
            keyframe=s.keyframe if k else None,
            objects=list(s.objects),
            gripper_action=s.gripper_action,
            spatial_relation=s.spatial_relation,
            keyframe_index=s.keyframe_index if k else None,
        )
        for s, w, k in zip(trace.stages, words, keep)
    ]
    return Trace(
        stages, instruction=trace.instruction, metadata={**trace.metadata, "masked": [text_rate, keyframe_rate]}
    )


def perturb_latents(tokens: np.ndarray, max_std: float, rng: np.random.Generator) -> np.ndarray:
    """Trace noise: tokens + σ·ε, σ ~ U(0, max_std), ε ~ N(0, I) (float32)."""
    sigma = rng.uniform(0.0, max_std)
    return np.asarray(tokens, dtype=np.float32) + sigma * rng.standard_normal(np.shape(tokens)).astype(np.float32)


def shift_latent_tokens(
    tokens: np.ndarray, grid: int, patch: int, max_shift: int, rng: np.random.Generator
) -> np.ndarray:
    """Shift patchified latent tokens (grid², C·patch²) by a random (dy, dx) ∈ [−s, s]² latent
    cells, replicating the edges, and patchify again."""
    if max_shift == 0:
        return tokens
    size = grid * patch
    channels = tokens.shape[-1] // (patch * patch)
    lat = np.asarray(tokens, dtype=np.float32).reshape(grid, grid, channels, patch, patch)
    lat = lat.transpose(2, 0, 3, 1, 4).reshape(channels, size, size)
    dy, dx = rng.integers(-max_shift, max_shift + 1, size=2)
    cells = np.arange(size)
    rows, cols = np.clip(cells + dy, 0, size - 1), np.clip(cells + dx, 0, size - 1)  # edges replicated
    lat = lat[:, rows[:, None], cols[None, :]]
    out = lat.reshape(channels, grid, patch, grid, patch).transpose(1, 3, 0, 2, 4)
    return out.reshape(grid * grid, channels * patch * patch)
