"""Universal Visual Decomposer (UVD; Zhang et al. 2024): stage boundaries from frame embeddings.

The pseudo-trace pipeline (paper §3.4) cuts each demonstration into stages with UVD and takes
each segment's last frame as the stage's keyframe.

What is implemented (following UVD's reference ``embedding_decomp``, "embed" defaults):

1. Start with the goal ``g`` = the last frame ``T-1``; it is always the final boundary.
2. Distance curve *to the current goal*: ``d_g(t) = ||e_t - e_g||`` for ``t = 0..g``.
3. Smooth it: Nadaraya–Watson kernel regression with the RBF kernel
   ``exp(-gamma * (i - j)^2)`` over **frame indices** (UVD's default ``gamma = 0.08``, i.e. a
   Gaussian with σ = 1/√(2γ) ≈ 2.5 frames); Savitzky–Golay (UVD: window 85, order 2,
   ``mode="nearest"``) as an option, or none.
4. Local maxima of the smoothed curve (strictly greater than both neighbours).
5. Scan them from the latest backwards; the first maximum ``m`` with ``g - m > min_interval``
   and ``m > min_interval`` becomes the new goal (a subgoal boundary).
6. Repeat from 2 with the new goal — the curve is **recomputed relative to the new goal's
   embedding** over the frames before it — until no maximum qualifies or ``g <= min_interval``.
7. Return the goals in ascending order.

Why a maximum is a boundary: within the last phase the scene moves monotonically towards the
goal, so ``d_g`` decreases monotonically up to ``g``. Going backwards from ``g`` the distance
rises until the frame where that monotone approach *began*; before it the robot was doing
something else (approaching another object), which need not move it away from or towards
``g`` consistently, so ``d_g`` stops rising: a local maximum. That frame is where the previous
phase ended. The previous phase's own monotone approach is only visible relative to *its*
goal, hence step 6.

Note on ``gamma``: UVD applies it to frame indices, not to time normalised to [0, 1]. On
normalised time ``exp(-0.08 Δ²)`` with Δ ≤ 1 is nearly constant, so the "smoothed" curve
would be the curve's mean and have no maxima. This module follows the reference code.

:func:`decompose` takes the distances in one of three forms: a (T, T) matrix
``D[t, g] = dist(frame t, frame g)`` (exact UVD), a callable ``goal -> d_goal[0..goal]``
(exact, no T² memory), or a single (T,) curve. A single curve cannot be recomputed for a new
goal, so it is reused for every goal (truncated to ``[0..g]`` and re-smoothed): that is the
non-recursive reading "take the maxima of one curve", useful for synthetic tests and for
curves that were computed elsewhere. Real demos should go through :func:`segment_frames`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Literal, Sequence, Union

import numpy as np

from ivlr_gym.data.annotate.embedders import Embedder, PooledColorEmbedder, check_frames

if TYPE_CHECKING:
    from ivlr_gym.data.io.demo import Demo

Smoothing = Literal["kernel", "savgol"] | None
Distances = Union[np.ndarray, Callable[[int], np.ndarray]]


@dataclass
class UVDConfig:
    """Decomposition settings; defaults are UVD's ("embed" method)."""

    min_interval: int = 18
    """A boundary must be more than this many frames after the previous one (and after 0)."""
    smoothing: Smoothing = "kernel"
    """"kernel" (Nadaraya–Watson, RBF ``gamma``), "savgol" or None (raw curve)."""
    gamma: float = 0.08
    """RBF kernel ``exp(-gamma·Δ²)`` with Δ in frames."""
    savgol_window: int = 85
    """Savitzky–Golay window (shrunk to the largest odd length that fits a short curve)."""
    savgol_polyorder: int = 2
    normalize: bool = False
    """Divide each curve by its first value (cosmetic; does not move maxima)."""
    max_boundaries: int | None = None
    """Stop after this many subgoals besides the final frame (UVD's ``keypoint_num``)."""

    def __post_init__(self) -> None:
        if int(self.min_interval) < 0:
            raise ValueError(f"min_interval must be >= 0, got {self.min_interval}")
        if self.smoothing not in ("kernel", "savgol", None):
            raise ValueError(f"smoothing must be 'kernel', 'savgol' or None, got {self.smoothing!r}")
        if self.smoothing == "kernel" and not self.gamma > 0:
            raise ValueError(f"gamma must be > 0 for kernel smoothing, got {self.gamma}")
        if self.smoothing == "savgol" and self.savgol_window <= self.savgol_polyorder:
            raise ValueError(f"savgol_window={self.savgol_window} must exceed savgol_polyorder={self.savgol_polyorder}")


def smooth_curve(curve: np.ndarray, config: UVDConfig | None = None) -> np.ndarray:
    """Smooth a 1-D curve as :func:`decompose` does before looking for maxima."""
    cfg = config or UVDConfig()
    y = np.asarray(curve, dtype=np.float64)
    if cfg.smoothing is None or len(y) < 3:
        return y
    if cfg.smoothing == "kernel":
        radius = int(np.ceil(np.sqrt(40.0 / cfg.gamma)))  # exp(-40) ≈ 4e-18: exact to fp
        offsets = np.arange(-radius, radius + 1)
        kernel = np.exp(-cfg.gamma * offsets.astype(np.float64) ** 2)
        num = np.convolve(y, kernel, mode="full")[radius : radius + len(y)]
        den = np.convolve(np.ones_like(y), kernel, mode="full")[radius : radius + len(y)]
        return num / den
    from scipy.signal import savgol_filter

    window = min(cfg.savgol_window, len(y) if len(y) % 2 else len(y) - 1)
    if window <= cfg.savgol_polyorder:
        return y
    return savgol_filter(y, window_length=window, polyorder=cfg.savgol_polyorder, mode="nearest")


def local_maxima(curve: np.ndarray) -> np.ndarray:
    """Indices strictly greater than both neighbours (``argrelextrema(.., np.greater)``)."""
    y = np.asarray(curve)
    if len(y) < 3:
        return np.zeros(0, dtype=int)
    return np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] > y[2:])) + 1


def decompose_with_curves(distances: Distances, config: UVDConfig | None = None) -> tuple[list[int], list[np.ndarray]]:
    """:func:`decompose` that also returns each iteration's smoothed curve (for plots)."""
    cfg = config or UVDConfig()
    curve_for, length = _curve_source(distances)
    goal = length - 1
    boundaries = [goal]
    curves: list[np.ndarray] = []
    while goal > cfg.min_interval:
        if cfg.max_boundaries is not None and len(boundaries) - 1 >= cfg.max_boundaries:
            break
        curve = np.asarray(curve_for(goal), dtype=np.float64)
        if curve.shape != (goal + 1,):
            raise ValueError(f"distance curve for goal {goal} has shape {curve.shape}, expected ({goal + 1},)")
        if cfg.normalize and curve[0] > 0:
            curve = curve / curve[0]
        smoothed = smooth_curve(curve, cfg)
        curves.append(smoothed)
        new_goal = None
        for m in local_maxima(smoothed)[::-1]:
            if goal - m > cfg.min_interval and m > cfg.min_interval:
                new_goal = int(m)
                break
        if new_goal is None:
            break
        goal = new_goal
        boundaries.append(goal)
    return boundaries[::-1], curves


def decompose(
    distances: Distances,
    min_interval: int = 18,
    smoothing: Smoothing = "kernel",
    gamma: float = 0.08,
    config: UVDConfig | None = None,
    **kwargs: object,
) -> list[int]:
    """Stage boundaries (ascending frame indices; the last frame is always the last one).

    Args:
        distances: (T, T) matrix ``D[t, g]`` (frame t to goal g), a callable ``goal ->
            (goal + 1,)`` curve, or one (T,) curve reused for every goal (see module doc).
        min_interval, smoothing, gamma: see :class:`UVDConfig` (ignored if ``config`` given).
        config: full settings; ``kwargs`` are further :class:`UVDConfig` fields.

    Example:
        >>> t = np.arange(100.0)
        >>> curve = np.where(t < 50, t, 100 - t)  # away from the goal until 50, then towards
        >>> decompose(curve, min_interval=10)
        [50, 99]
    """
    cfg = config or UVDConfig(min_interval=min_interval, smoothing=smoothing, gamma=gamma, **kwargs)
    return decompose_with_curves(distances, cfg)[0]


def embedding_distances(embeddings: np.ndarray) -> Callable[[int], np.ndarray]:
    """Callable ``goal -> ||e_t - e_goal||, t = 0..goal`` over (T, D) embeddings."""
    emb = np.asarray(embeddings, dtype=np.float32)
    if emb.ndim != 2 or len(emb) == 0:
        raise ValueError(f"embeddings must be (T, D) with T >= 1, got shape {emb.shape}")

    def curve(goal: int) -> np.ndarray:
        return np.linalg.norm(emb[: goal + 1] - emb[goal], axis=1)

    curve.length = len(emb)  # type: ignore[attr-defined]
    return curve


def decompose_embeddings(embeddings: np.ndarray, config: UVDConfig | None = None) -> list[int]:
    """UVD on (T, D) embeddings, recomputing the distance curve for every new goal."""
    return decompose_with_curves(embedding_distances(embeddings), config)[0]


def segment_frames(frames: np.ndarray, embedder: Embedder | None = None, config: UVDConfig | None = None) -> list[int]:
    """Embed uint8 frames (T, H, W, 3) and decompose them; default embedder is weight-free."""
    frames = check_frames(frames)
    embedder = embedder if embedder is not None else PooledColorEmbedder()
    embeddings = np.asarray(embedder(frames))
    if embeddings.shape[:1] != (len(frames),) or embeddings.ndim != 2:
        raise ValueError(
            f"{type(embedder).__name__} returned shape {embeddings.shape} for {len(frames)} frames; "
            "an Embedder must return (T, D)"
        )
    return decompose_embeddings(embeddings, config)


def segment_demo(
    demo: "Demo",
    embedder: Embedder | None = None,
    config: UVDConfig | None = None,
    camera: str | None = None,
) -> list[int]:
    """:func:`segment_frames` on a demo's camera (default: its third-person view)."""
    return segment_frames(demo.frames(camera), embedder, config)


def keyframes(boundaries: Sequence[int]) -> list[int]:
    """Keyframe index of each stage: its segment's last frame, i.e. the boundary itself.

    The paper takes the final frame of each segment "because it is the first stable
    observation after the segment's interaction has completed" (Appendix A).
    """
    b = [int(i) for i in boundaries]
    if not b or b[0] < 0 or any(x >= y for x, y in zip(b, b[1:])):
        raise ValueError(f"boundaries must be non-empty, >= 0 and strictly increasing, got {b}")
    return b


def segments(boundaries: Sequence[int]) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` frame ranges of the stages: ``[(0, b0), (b0 + 1, b1), ...]``."""
    b = keyframes(boundaries)
    return [(0 if i == 0 else b[i - 1] + 1, end) for i, end in enumerate(b)]


def _curve_source(distances: Distances) -> tuple[Callable[[int], np.ndarray], int]:
    if callable(distances):
        length = getattr(distances, "length", None)
        if length is None:
            raise ValueError(
                "a distance callable needs a .length attribute (number of frames); "
                "build one with embedding_distances(embeddings)"
            )
        return distances, int(length)
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim == 1 and len(d) >= 1:
        return (lambda goal: d[: goal + 1]), len(d)
    if d.ndim == 2 and d.shape[0] == d.shape[1] and len(d) >= 1:
        return (lambda goal: d[: goal + 1, goal]), len(d)
    raise ValueError(f"distances must be a (T,) curve, a (T, T) matrix or a callable, got shape {d.shape}")
