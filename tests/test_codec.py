"""Image codecs: pixel conversion, the trainable ConvAutoencoder and the Wan2.1 VAE wrapper
(tiny random config; the real weights are never downloaded)."""

import json

import numpy as np
import pytest
import torch

from ivlr_gym.model.codec import (
    ConvAutoencoder,
    ConvCodecConfig,
    ImageCodec,
    WanVAECodec,
    build_codec,
    images_to_tensor,
    tensor_to_images,
)


def rectangles(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    """n uint8 images: one coloured rectangle on a plain coloured background."""
    rng = np.random.default_rng(seed)
    imgs = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        imgs[i] = rng.integers(0, 256, 3)
        y0, x0 = rng.integers(0, size // 2, 2)
        h, w = rng.integers(size // 4, size // 2, 2)
        imgs[i, y0 : y0 + h, x0 : x0 + w] = rng.integers(0, 256, 3)
    return imgs


def small_conv(**overrides) -> ConvAutoencoder:
    torch.manual_seed(0)
    return ConvAutoencoder(ConvCodecConfig(**{"base_channels": 16, "num_down": 2, "max_channels": 64, **overrides}))


@pytest.fixture(scope="module")
def wan() -> WanVAECodec:
    torch.manual_seed(0)
    return WanVAECodec.from_config(WanVAECodec.tiny_config())


def recon_mse(codec: ImageCodec, x: torch.Tensor) -> float:
    with torch.no_grad():
        return float((codec.decode(codec.encode(x)) - x).pow(2).mean())


# ---------------------------------------------------------------- pixels ↔ tensors


def test_image_tensor_round_trip_is_exact():
    imgs = np.random.default_rng(0).integers(0, 256, (3, 8, 10, 3), dtype=np.uint8)
    imgs[0, 0, 0] = [0, 255, 128]
    x = images_to_tensor(imgs)
    assert x.shape == (3, 3, 8, 10) and x.dtype == torch.float32
    assert float(x.min()) >= -1.0 and float(x.max()) <= 1.0
    assert x[0, :, 0, 0].tolist() == [-1.0, 1.0, pytest.approx(128 / 127.5 - 1, abs=1e-6)]
    back = tensor_to_images(x)
    assert back.dtype == np.uint8 and back.shape == imgs.shape
    np.testing.assert_array_equal(back, imgs)
    assert images_to_tensor(imgs[1]).shape == (1, 3, 8, 10)  # a single (H, W, 3) frame


def test_tensor_to_images_clamps():
    out = tensor_to_images(torch.tensor([-3.0, 3.0, 0.0]).view(1, 3, 1, 1))
    assert out.tolist() == [[[[0, 255, 128]]]]


def test_images_to_tensor_rejects_float_and_bad_shape():
    with pytest.raises(TypeError, match="uint8"):
        images_to_tensor(np.zeros((2, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        images_to_tensor(np.zeros((2, 3, 8, 8), np.uint8))


# ---------------------------------------------------------------- ConvAutoencoder


def test_conv_shapes_and_dtypes():
    codec = small_conv(latent_channels=6)
    assert codec.downsample == 4 and codec.latent_channels == 6
    x = images_to_tensor(rectangles(2, 32))
    z = codec.encode(x)
    assert z.shape == (2, 6, 8, 8) and z.dtype == torch.float32
    y = codec.decode(z).detach()
    assert y.shape == x.shape and y.dtype == torch.float32
    assert float(y.min()) >= -1.0 and float(y.max()) <= 1.0
    assert codec.latent_shape(32, 48) == (6, 8, 12)
    assert ConvAutoencoder().downsample == 8  # default: num_down=3


def test_conv_rejects_indivisible_size_and_wrong_latents():
    codec = small_conv()
    with pytest.raises(ValueError, match="divisible by 4"):
        codec.encode(torch.zeros(1, 3, 30, 32))
    with pytest.raises(ValueError, match="images_to_tensor"):
        codec.encode(torch.zeros(1, 32, 32, 3))
    with pytest.raises(ValueError, match=r"\(B, 4, h, w\)"):
        codec.decode(torch.zeros(1, 3, 8, 8))


@pytest.mark.parametrize(
    "field, value",
    [
        ("latent_channels", 0),
        ("num_down", -1),
        ("base_channels", 12),
        ("max_channels", 8),
        ("latent_l2", -1.0),
        ("scaling_factor", 0.0),
    ],
)
def test_conv_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ConvCodecConfig(**{field: value})


def test_conv_fit_lowers_reconstruction_error_and_normalises_latents():
    imgs = rectangles(64, 32)
    x = images_to_tensor(imgs)
    codec = small_conv()
    before = recon_mse(codec, x)
    losses = codec.fit(imgs, steps=150, batch_size=16, lr=2e-3, seed=0)
    after = recon_mse(codec, x)
    assert len(losses) == 150 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:10])
    assert after < 0.3 * before, (before, after)
    with torch.no_grad():
        z = codec.encode(x)
    assert abs(float(z.mean())) < 1e-3 and float(z.std()) == pytest.approx(1.0, abs=1e-3)
    cfg = codec.config_dict()
    assert cfg["scaling_factor"] != 1.0 and cfg["scaling_factor"] == pytest.approx(float(codec.scaling_factor))


def test_conv_encode_is_deterministic():
    codec = small_conv().eval()
    x = images_to_tensor(rectangles(4, 16))
    with torch.no_grad():
        torch.testing.assert_close(codec.encode(x), codec.encode(x), rtol=0, atol=0)


def test_conv_build_codec_round_trip():
    codec = small_conv(latent_channels=3)
    codec.calibrate(rectangles(8, 16))  # non-default shift/scale must travel too
    cfg = json.loads(json.dumps(codec.config_dict()))
    assert cfg["type"] == "ConvAutoencoder"
    rebuilt = build_codec(cfg)
    assert isinstance(rebuilt, ConvAutoencoder) and rebuilt.config == codec.config
    assert [(k, v.shape) for k, v in rebuilt.state_dict().items()] == [
        (k, v.shape) for k, v in codec.state_dict().items()
    ]
    fresh = small_conv(latent_channels=3)
    fresh.load_state_dict(codec.state_dict())  # the state_dict carries the scale factors too
    assert fresh.config_dict() == codec.config_dict() and fresh.config == codec.config
    rebuilt.load_state_dict(codec.state_dict())
    x = images_to_tensor(rectangles(3, 16, seed=1))
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.encode(x), codec.encode(x), rtol=0, atol=0)
        z = codec.encode(x)
        torch.testing.assert_close(rebuilt.decode(z), codec.decode(z), rtol=0, atol=0)


def test_build_codec_rejects_unknown_type_and_fields():
    with pytest.raises(ValueError, match="unknown codec type 'Nope'"):
        build_codec({"type": "Nope"})
    with pytest.raises(ValueError, match="unknown ConvCodecConfig fields"):
        build_codec({"type": "ConvAutoencoder", "latent_chanels": 4})


# ---------------------------------------------------------------- WanVAECodec (tiny random config)


def test_wan_shapes_and_downsample(wan):
    assert wan.latent_channels == 4 and wan.downsample == 8
    x = images_to_tensor(rectangles(2, 32))[:, :, :, :24]  # (2, 3, 32, 24): non-square
    with torch.no_grad():
        z = wan.encode(x)
        y = wan.decode(z)
    assert z.shape == (2, 4, 4, 3) and z.dtype == torch.float32  # T=1 squeezed away
    assert y.shape == x.shape and y.dtype == torch.float32
    assert float(y.min()) >= -1.0 and float(y.max()) <= 1.0
    with pytest.raises(ValueError, match="divisible by 8"):
        wan.encode(torch.zeros(1, 3, 20, 24))


def test_wan_latents_are_normalised_with_mean_std(wan):
    cfg = wan.vae.config
    mean = torch.tensor(cfg.latents_mean).view(1, -1, 1, 1)
    std = torch.tensor(cfg.latents_std).view(1, -1, 1, 1)
    assert not torch.all(std == 1) and not torch.all(mean == 0)  # the test would be vacuous
    x = images_to_tensor(rectangles(2, 16))
    with torch.no_grad():
        raw = wan.vae.encode(x.unsqueeze(2)).latent_dist.mode()  # (B, C, 1, h, w), posterior mode
        raw_decoded = wan.vae.decode(raw).sample[:, :, 0]
        z = wan.encode(x)
        torch.testing.assert_close(z, (raw[:, :, 0] - mean) / std)
        torch.testing.assert_close(wan.decode(z), raw_decoded.clamp(-1, 1), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(wan.encode(x), z, rtol=0, atol=0)  # deterministic


def test_wan_save_pretrained_round_trip(wan, tmp_path):
    wan.vae.save_pretrained(tmp_path / "vae")
    x = images_to_tensor(rectangles(1, 16))
    for path in (tmp_path / "vae", tmp_path):  # the VAE folder, or a pipeline folder holding vae/
        loaded = WanVAECodec.from_pretrained(path)
        with torch.no_grad():
            torch.testing.assert_close(loaded.encode(x), wan.encode(x))
            torch.testing.assert_close(loaded.decode(wan.encode(x)), wan.decode(wan.encode(x)))


def test_wan_build_codec_round_trip(wan):
    cfg = json.loads(json.dumps(wan.config_dict()))
    assert cfg["type"] == "WanVAECodec" and cfg["vae"]["z_dim"] == 4
    rebuilt = build_codec(cfg)
    assert isinstance(rebuilt, WanVAECodec) and rebuilt.downsample == wan.downsample
    rebuilt.load_state_dict(wan.state_dict())
    x = images_to_tensor(rectangles(1, 16))
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.encode(x), wan.encode(x), rtol=0, atol=0)


def test_wan_from_pretrained_missing_files(tmp_path):
    missing = tmp_path / "no_such_vae"
    with pytest.raises(FileNotFoundError, match="no_such_vae.*does not exist"):
        WanVAECodec.from_pretrained(missing)
    with pytest.raises(FileNotFoundError, match="config.json"):
        WanVAECodec.from_pretrained(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(WanVAECodec.tiny_config()))
    with pytest.raises(FileNotFoundError, match="diffusion_pytorch_model.safetensors"):
        WanVAECodec.from_pretrained(tmp_path)


def test_wan_spatial_factor_from_architecture():
    assert WanVAECodec.spatial_factor({"dim_mult": [1, 2, 4, 4]}) == 8  # Wan2.1
    assert WanVAECodec.spatial_factor({"dim_mult": [1, 2, 4, 4], "patch_size": 2}) == 16  # Wan2.2
