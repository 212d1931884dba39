"""Frame embedders for UVD: anything that maps uint8 frames (T, H, W, 3) to (T, D) float32.

UVD only needs an embedding in which "closer to the goal frame" means "further along the
task". Two are provided:

* :class:`PooledColorEmbedder` (the default) needs no weights. It box-averages the frame to
  32×32 and concatenates

  - a spatial pyramid of Gaussian-weighted mean colours on 2×2, 4×4, 8×8 and 16×16 grids
    (σ = one cell, so neighbouring cells overlap), each level weighted by 1/√cells so every
    scale counts the same, and
  - a global joint colour histogram (4×4×4 RGB bins, as fractions of the image).

  Why it works on simulator frames: the camera is fixed and lighting is static, so the only
  things that change a frame are the robot and the objects it moves. Gaussian pooling is a
  blur: the pooled image changes smoothly with an object's position, and the distance
  between two blurred blobs grows monotonically with their displacement (up to a few σ; the
  coarse levels cover large moves, the fine levels small ones). So the distance to the goal
  frame shrinks while an object approaches its goal placement — the monotone-progress
  property UVD's boundary rule relies on. Hard box cells would not do: a blob straddling two
  cells has a smaller squared norm than one inside a cell, which puts spurious bumps (and
  UVD boundaries) into the curve. The histogram sees changes that do not move colour mass
  (a drawer's interior appearing, a light turning on). It is blind to texture and to
  real-world nuisances (camera shake, lighting changes): use a pretrained encoder there.
  Fast: integer box sums plus two small matmuls per level (≈ 3000 frames/s at 128×128 on
  2 CPU cores).

* :class:`TorchvisionEmbedder` runs a torchvision classifier (ResNet-18 by default) with its
  head removed, from a *local* weights file (this project never downloads weights).

:func:`benchmark_embedder` prints frames/s; tests call it without asserting timings.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ivlr_gym.errors import SetupError


@runtime_checkable
class Embedder(Protocol):
    """Maps uint8 RGB frames (T, H, W, 3) to float32 embeddings (T, D)."""

    def __call__(self, frames: np.ndarray) -> np.ndarray: ...


def check_frames(frames: np.ndarray) -> np.ndarray:
    """Return ``frames`` as uint8 (T, H, W, 3) or raise ValueError naming the shape."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"frames must be uint8 (T, H, W, 3), got shape {frames.shape} dtype {frames.dtype}; "
            "pass Demo.frames() or (img * 255).astype(np.uint8)"
        )
    return frames


@dataclass
class PooledColorEmbedder:
    """Weight-free embedding: Gaussian-pooled colour pyramid + a global colour histogram."""

    grids: tuple[int, ...] = (2, 4, 8, 16)
    """Pyramid levels: a g×g grid of Gaussian-weighted colour averages each."""
    sigma: float = 1.0
    """Gaussian width in units of a level's cell size (≥ 1 keeps neighbouring cells overlapping)."""
    base: int = 32
    """Frames are first box-averaged to base×base (cheap, exact integer sums)."""
    histogram_bins: int = 4
    """Bins per RGB channel of the joint colour histogram (0 disables it)."""
    histogram_weight: float = 1.0
    """Scale of the histogram block relative to one pyramid level."""
    chunk: int = 256
    """Frames processed at once (bounds memory: chunk·base²·3 float32)."""

    def __post_init__(self) -> None:
        if not self.grids or any(int(g) < 1 for g in self.grids):
            raise ValueError(f"grids must be positive ints, got {self.grids}")
        if max(self.grids) > self.base:
            raise ValueError(f"the finest grid {max(self.grids)} exceeds base={self.base}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if self.histogram_bins < 0 or (self.histogram_bins and 256 % self.histogram_bins):
            raise ValueError(f"histogram_bins must divide 256 (or be 0), got {self.histogram_bins}")
        self._weights = {g: _gaussian_pooling(self.base, g, self.sigma) for g in self.grids}

    @property
    def dim(self) -> int:
        return 3 * sum(g * g for g in self.grids) + self.histogram_bins**3

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        frames = check_frames(frames)
        out = np.empty((len(frames), self.dim), np.float32)
        for start in range(0, len(frames), self.chunk):
            out[start : start + self.chunk] = self._embed(frames[start : start + self.chunk])
        return out

    def _embed(self, frames: np.ndarray) -> np.ndarray:
        t, h, w, _ = frames.shape
        if h < self.base or w < self.base:
            raise ValueError(f"frames of {h}x{w} are smaller than base={self.base}; lower base")
        x = _pool(frames, self.base, self.base, scale=1.0 / 255.0)  # (t, b, b, 3)
        parts = []
        for g in self.grids:
            a = self._weights[g]  # (g, b)
            y = np.matmul(a, x.reshape(t, self.base, -1)).reshape(t, g, self.base, 3)
            y = np.matmul(y.transpose(0, 1, 3, 2), a.T)  # (t, g, 3, g)
            parts.append(y.reshape(t, -1) / g)  # 1/sqrt(g*g): every level weighs the same
        if self.histogram_bins:
            parts.append(self._histogram(frames) * self.histogram_weight)
        return np.concatenate(parts, axis=1)

    def _histogram(self, frames: np.ndarray) -> np.ndarray:
        b = self.histogram_bins
        shift = int(np.log2(256 // b))
        q = frames[:, ::2, ::2] >> shift  # every 4th pixel is plenty for colour fractions
        idx = (q[..., 0].astype(np.int32) * b + q[..., 1]) * b + q[..., 2]
        t = len(frames)
        idx = idx.reshape(t, -1) + (np.arange(t, dtype=np.int32) * b**3)[:, None]
        counts = np.bincount(idx.ravel(), minlength=t * b**3).reshape(t, b**3)
        return (counts / idx.shape[1]).astype(np.float32)


def _gaussian_pooling(n_in: int, n_out: int, sigma: float) -> np.ndarray:
    """(n_out, n_in) row-normalised Gaussian weights from output cell centres to input pixels."""
    cell = n_in / n_out
    centres_out = (np.arange(n_out) + 0.5) * cell
    centres_in = np.arange(n_in) + 0.5
    w = np.exp(-0.5 * ((centres_in[None, :] - centres_out[:, None]) / (sigma * cell)) ** 2)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def _pool(x: np.ndarray, gh: int, gw: int, scale: float = 1.0) -> np.ndarray:
    """Mean over a gh×gw grid of (nearly) equal cells: (T, H, W, C) uint8 → (T, gh, gw, C) float32."""
    t, h, w, c = x.shape
    rows = np.linspace(0, h, gh + 1).astype(int)
    cols = np.linspace(0, w, gw + 1).astype(int)
    if h % gh == 0 and w % gw == 0:
        # Two single-axis integer sums are ~6x faster than one float sum over (2, 4).
        narrow = np.uint16 if (h // gh) * 255 < 2**16 else np.uint32
        s = x.reshape(t, gh, h // gh, gw, w // gw, c).sum(axis=2, dtype=narrow)
        s = s.sum(axis=3, dtype=np.uint32)
    else:
        s = np.add.reduceat(np.add.reduceat(x, rows[:-1], axis=1, dtype=np.uint32), cols[:-1], axis=2)
    area = np.outer(np.diff(rows), np.diff(cols)).astype(np.float32)[None, :, :, None]
    return s.astype(np.float32) * (scale / area)


@dataclass
class TorchvisionEmbedder:
    """A torchvision classifier without its head, loaded from a local ``state_dict`` file.

    Frames are resized to ``image_size``, scaled to [0, 1] and normalised with ImageNet
    statistics; the output is the penultimate feature (512-d for ResNet-18).

    Raises (at construction):
        ImportError: torchvision is not installed.
        FileNotFoundError: ``weights_path`` does not exist.
        SetupError: the file does not hold a state_dict for ``model_name``.
    """

    weights_path: str | Path
    model_name: str = "resnet18"
    image_size: int = 224
    batch_size: int = 64
    device: str = "cpu"
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    _model: object = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            import torchvision
        except ImportError as exc:
            raise ImportError(
                "TorchvisionEmbedder needs torchvision: pip install torchvision (matching the "
                "installed torch); or use the weight-free PooledColorEmbedder"
            ) from exc
        import torch

        path = Path(self.weights_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"weights file {path} does not exist; this project never downloads weights: save "
                f"a {self.model_name} state_dict there with torch.save(model.state_dict(), path)"
            )
        try:
            model = torchvision.models.get_model(self.model_name, weights=None)
        except ValueError as exc:
            raise SetupError(f"torchvision has no model {self.model_name!r} ({exc})") from exc
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        try:
            model.load_state_dict(state)
        except (RuntimeError, TypeError, AttributeError) as exc:
            raise SetupError(f"{path} is not a {self.model_name} state_dict: {exc}") from exc
        _drop_head(model)
        self._model = model.eval().to(self.device)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        frames = check_frames(frames)
        mean = torch.tensor(self.mean, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=self.device).view(1, 3, 1, 1)
        outs = []
        with torch.inference_mode():
            for start in range(0, len(frames), self.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(frames[start : start + self.batch_size]))
                x = x.to(self.device).permute(0, 3, 1, 2).float() / 255.0
                size = (self.image_size, self.image_size)
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
                feats = self._model((x - mean) / std)
                outs.append(feats.flatten(1).float().cpu().numpy())
        return np.concatenate(outs).astype(np.float32) if outs else np.zeros((0, 0), np.float32)


def _drop_head(model: object) -> None:
    """Replace the classification head (``fc``/``classifier``/``heads``) by identity."""
    import torch.nn as nn

    for name in ("fc", "classifier", "heads", "head"):
        if isinstance(getattr(model, name, None), nn.Module):
            setattr(model, name, nn.Identity())
            return


def benchmark_embedder(
    embedder: Embedder | None = None,
    num_frames: int = 500,
    size: tuple[int, int] = (128, 128),
    repeats: int = 3,
    seed: int = 0,
) -> float:
    """Embed ``num_frames`` random frames ``repeats`` times; print and return the best frames/s."""
    embedder = embedder if embedder is not None else PooledColorEmbedder()
    frames = np.random.default_rng(seed).integers(0, 256, (num_frames, *size, 3), dtype=np.uint8)
    embedder(frames[:2])  # warm-up
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        embedder(frames)
        best = min(best, time.perf_counter() - t0)
    fps = num_frames / max(best, 1e-9)
    print(f"{type(embedder).__name__}: {fps:.0f} frames/s ({num_frames} frames {size[0]}x{size[1]})")
    return fps
