"""UVD decomposition on synthetic curves/embeddings/frames, and the embedders."""

from __future__ import annotations

import numpy as np
import pytest

from ivlr_gym.data.annotate.embedders import Embedder, PooledColorEmbedder, TorchvisionEmbedder, benchmark_embedder
from ivlr_gym.data.annotate.uvd import (
    UVDConfig,
    decompose,
    decompose_embeddings,
    embedding_distances,
    keyframes,
    segment_frames,
    segments,
    smooth_curve,
)


def zigzag(lens: tuple[int, ...], waypoints: tuple[float, ...]) -> np.ndarray:
    """A 1-D embedding moving at constant speed through waypoints; boundaries = cumsum(lens)."""
    parts = [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(waypoints[:-1], waypoints[1:], lens)]
    return np.concatenate(parts + [[waypoints[-1]]])[:, None]


def square_frames(t1: int, t2: int, size: int = 64, start=(32, 8), a=(8, 52), b=(52, 12)) -> np.ndarray:
    """A red square sliding start → A (t1 frames) then A → B (t2 + 1 frames) on grey."""
    pos = np.concatenate([np.linspace(start, a, t1, endpoint=False), np.linspace(a, b, t2 + 1)])
    frames = np.full((len(pos), size, size, 3), 120, np.uint8)
    for i, (r, c) in enumerate(np.rint(pos).astype(int)):
        frames[i, r - 5 : r + 5, c - 5 : c + 5] = (220, 30, 30)
    return frames


# ---- decomposition -------------------------------------------------------------------------
def test_known_subgoals_exact_all_distance_forms():
    emb = zigzag((40, 60, 50), (0, 10, -5, 7.5))
    truth = [40, 100, 150]
    matrix = np.linalg.norm(emb[:, None] - emb[None], axis=2)
    assert decompose_embeddings(emb) == truth
    assert decompose(matrix) == truth
    assert decompose(embedding_distances(emb)) == truth
    for smoothing in ("kernel", None):  # symmetric peaks: kernel smoothing keeps them in place
        assert decompose(matrix, smoothing=smoothing) == truth, smoothing
    found = decompose(matrix, smoothing="savgol")  # one-sided windows near the curve's end
    assert np.abs(np.array(found) - truth).max() <= 1


def test_single_triangle_curve():
    t = np.arange(100.0)
    assert decompose(np.where(t < 50, t, 100 - t), min_interval=10) == [50, 99]
    assert decompose(100 - t) == [99]  # monotone approach: one stage


def test_recomputing_distance_to_new_goal_finds_earlier_boundary():
    # 0 -> 10 -> 0 -> 10: relative to the final goal, the first phase moves *towards* it, so a
    # single curve has one maximum (at 100); only the curve relative to goal 100 shows 50.
    emb = zigzag((50, 50, 50), (0, 10, 0, 10))
    assert decompose_embeddings(emb) == [50, 100, 150]
    assert decompose(np.abs(emb[:, 0] - emb[-1, 0])) == [100, 150]


def test_min_interval_ignores_close_bumps():
    t = np.arange(150.0)
    curve = np.interp(t, [0, 60, 130, 140, 149], [0.3, 1.0, 0.0, 0.2, 0.0])
    assert decompose(curve, min_interval=18) == [60, 149]  # bump 9 frames before the goal
    assert decompose(curve, min_interval=5) == [60, 140, 149]
    early = np.interp(t, [0, 10, 20, 149], [0.5, 0.8, 0.5, 0.0])  # maximum at 10 <= min_interval
    assert decompose(early, min_interval=18) == [149]
    assert decompose(early, min_interval=5) == [10, 149]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_needs_smoothing(seed):
    emb = zigzag((40, 60, 50), (0, 10, -5, 7.5))
    noisy = emb + np.random.default_rng(seed).normal(0, 0.3, emb.shape)
    raw = decompose_embeddings(noisy, UVDConfig(smoothing=None))
    assert len(raw) > 3  # noise maxima become boundaries
    for cfg in (UVDConfig(), UVDConfig(smoothing="savgol", savgol_window=31)):
        found = decompose_embeddings(noisy, cfg)
        assert len(found) == 3, (cfg.smoothing, found)
        assert np.abs(np.array(found) - [40, 100, 150]).max() <= 2


def test_kernel_smoothing_is_nadaraya_watson_on_frame_indices():
    y = np.random.default_rng(0).normal(size=60)
    x = np.arange(60.0)
    w = np.exp(-0.08 * (x[:, None] - x[None]) ** 2)
    np.testing.assert_allclose(smooth_curve(y), w @ y / w.sum(1), rtol=1e-10, atol=1e-12)


def test_max_boundaries_and_config_errors():
    emb = zigzag((40, 60, 50), (0, 10, -5, 7.5))
    assert decompose_embeddings(emb, UVDConfig(max_boundaries=1)) == [100, 150]
    with pytest.raises(ValueError, match="smoothing"):
        UVDConfig(smoothing="gaussian")
    with pytest.raises(ValueError, match="distances must be"):
        decompose(np.zeros((3, 4)))


def test_keyframes_and_segments():
    assert keyframes([40, 100, 150]) == [40, 100, 150]
    assert segments([40, 100, 150]) == [(0, 40), (41, 100), (101, 150)]
    with pytest.raises(ValueError, match="strictly increasing"):
        keyframes([40, 40])


# ---- frames and embedders ------------------------------------------------------------------
def test_moving_square_switch_is_found():
    frames = square_frames(40, 40)
    assert segment_frames(frames) == [40, 80]
    noisy = np.clip(frames + np.random.default_rng(0).normal(0, 8, frames.shape), 0, 255).astype(np.uint8)
    found = segment_frames(noisy)
    assert len(found) == 2 and abs(found[0] - 40) <= 2


def test_pooled_embedder_shapes_and_protocol():
    emb = PooledColorEmbedder()
    assert isinstance(emb, Embedder)
    out = emb(np.zeros((3, 50, 70, 3), np.uint8))
    assert out.shape == (3, emb.dim) and out.dtype == np.float32
    with pytest.raises(ValueError, match="uint8"):
        emb(np.zeros((3, 64, 64, 3), np.float32))


def test_benchmark_embedder_reports_frames_per_second(capsys):
    fps = benchmark_embedder(num_frames=100, repeats=1)  # timing is printed, never asserted
    assert fps > 0 and "frames/s" in capsys.readouterr().out


def test_torchvision_embedder(tmp_path):
    try:
        import torchvision  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install torchvision"):
            TorchvisionEmbedder(tmp_path / "resnet18.pt")
        pytest.skip("torchvision is not installed")
    import torch

    with pytest.raises(FileNotFoundError, match="never downloads"):
        TorchvisionEmbedder(tmp_path / "missing.pt")
    path = tmp_path / "resnet18.pt"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    emb = TorchvisionEmbedder(path, image_size=64, batch_size=2)
    out = emb(np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8))
    assert out.shape == (3, 512) and out.dtype == np.float32


def test_torchvision_embedder_loading_logic_with_stub(tmp_path, monkeypatch):
    """Without torchvision, check loading/head removal on a stand-in ``models.get_model``."""
    import sys
    import types

    import torch
    from torch import nn

    class TinyNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(nn.Conv2d(3, 4, 3), nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.fc = nn.Linear(4, 10)

        def forward(self, x):
            return self.fc(self.body(x))

    def get_model(name, weights=None):
        if name != "tiny":
            raise ValueError(f"Unknown model {name}")
        return TinyNet()

    stub = types.ModuleType("torchvision")
    stub.models = types.SimpleNamespace(get_model=get_model)
    monkeypatch.setitem(sys.modules, "torchvision", stub)
    path = tmp_path / "tiny.pt"
    torch.save(TinyNet().state_dict(), path)
    emb = TorchvisionEmbedder(path, model_name="tiny", image_size=16)
    out = emb(np.zeros((5, 20, 20, 3), np.uint8))
    assert out.shape == (5, 4) and out.dtype == np.float32  # head removed: body features
    torch.save({"not": torch.zeros(1)}, tmp_path / "bad.pt")
    with pytest.raises(Exception, match="not a tiny state_dict"):
        TorchvisionEmbedder(tmp_path / "bad.pt", model_name="tiny")
