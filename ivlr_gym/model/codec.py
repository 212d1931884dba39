"""The image codec: camera frames ↔ continuous latents that the transformer patchifies.

The IVLR model never sees pixels: observations and keyframes are encoded to latents of shape
(C, H/f, W/f), the flow head generates keyframes in that space, and the codec decodes them for
people to look at. Two codecs share one small interface (:class:`ImageCodec`) so the model does
not care which is plugged in:

* :class:`ConvAutoencoder` — a small convolutional autoencoder the project trains itself on demo
  frames (``fit``); the CPU default.
* :class:`WanVAECodec` — the Wan2.1 video VAE (``diffusers.AutoencoderKLWan``) used at full scale,
  fed single frames (T = 1), loaded from a local diffusers-format directory.

Both apply their latent normalisation inside ``encode``/``decode``, so the model always sees
roughly unit-variance latents, which is what the flow-matching noise x0 ~ N(0, I) assumes.

Example:
    >>> import numpy as np
    >>> codec = ConvAutoencoder(ConvCodecConfig(base_channels=8, num_down=2))
    >>> x = images_to_tensor(np.zeros((2, 16, 16, 3), dtype=np.uint8))
    >>> tuple(codec.encode(x).shape)
    (2, 4, 4, 4)
    >>> tensor_to_images(codec.decode(codec.encode(x))).shape
    (2, 16, 16, 3)
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "ImageCodec",
    "ConvCodecConfig",
    "ConvAutoencoder",
    "WanVAECodec",
    "images_to_tensor",
    "tensor_to_images",
    "build_codec",
]


# --------------------------------------------------------------------------------------------
# pixels ↔ tensors


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 RGB ``(B, H, W, 3)`` or ``(H, W, 3)`` → float32 ``(B, 3, H, W)`` in [-1, 1].

    Raises:
        TypeError: if ``images`` is not uint8 (floats would be silently mis-scaled).
        ValueError: if the shape is not (B, H, W, 3) or (H, W, 3).
    """
    arr = np.asarray(images)
    if arr.dtype != np.uint8:
        raise TypeError(f"images_to_tensor expects uint8 RGB images, got dtype {arr.dtype}")
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"images_to_tensor expects (B, H, W, 3) or (H, W, 3), got shape {arr.shape}")
    x = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2)
    return x.float() / 127.5 - 1.0


def tensor_to_images(x: torch.Tensor) -> np.ndarray:
    """float ``(B, 3, H, W)`` (or ``(3, H, W)``) in [-1, 1] → uint8 ``(B, H, W, 3)``; clamps and rounds."""
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"tensor_to_images expects (B, 3, H, W), got shape {tuple(x.shape)}")
    x = ((x.detach().float().clamp(-1.0, 1.0) + 1.0) * 127.5).round()
    return x.to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


# --------------------------------------------------------------------------------------------
# the interface


class ImageCodec(nn.Module):
    """Frames ↔ latents. Subclasses set ``latent_channels`` and ``downsample`` and implement
    ``encode``, ``decode`` and ``config_dict``.

    ``encode``/``decode`` keep autograd on (``fit`` and end-to-end fine-tuning need it); wrap
    calls on a frozen codec in ``torch.no_grad()``.
    """

    latent_channels: int
    """C: channels of a latent."""
    downsample: int
    """Spatial factor f: an (H, W) image gives an (H/f, W/f) latent."""

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [-1, 1] → normalised latents ``(B, C, H/f, W/f)``."""
        raise NotImplementedError

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latents ``(B, C, h, w)`` → images ``(B, 3, h·f, w·f)`` clamped to [-1, 1]."""
        raise NotImplementedError

    def config_dict(self) -> dict[str, Any]:
        """JSON-serialisable description that :func:`build_codec` rebuilds the architecture from."""
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Reconstruction ``decode(encode(images))``."""
        return self.decode(self.encode(images))

    def latent_shape(self, height: int, width: int) -> tuple[int, int, int]:
        """(C, h, w) of the latent of an (height, width) image."""
        self._check_size(height, width)
        return self.latent_channels, height // self.downsample, width // self.downsample

    def _check_images(self, images: torch.Tensor) -> None:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(
                f"{type(self).__name__}.encode expects images (B, 3, H, W) in [-1, 1], got shape "
                f"{tuple(images.shape)}; use images_to_tensor() on uint8 (B, H, W, 3) frames"
            )
        self._check_size(images.shape[2], images.shape[3])

    def _check_size(self, height: int, width: int) -> None:
        f = self.downsample
        if height % f or width % f:
            raise ValueError(
                f"{type(self).__name__} downsamples by {f}: image size ({height}, {width}) must be "
                f"divisible by {f}; resize or crop to e.g. ({height // f * f or f}, {width // f * f or f})"
            )

    def _check_latents(self, latents: torch.Tensor) -> None:
        if latents.ndim != 4 or latents.shape[1] != self.latent_channels:
            raise ValueError(
                f"{type(self).__name__}.decode expects latents (B, {self.latent_channels}, h, w), got "
                f"shape {tuple(latents.shape)}"
            )


# --------------------------------------------------------------------------------------------
# the small convolutional autoencoder (CPU default)


@dataclass
class ConvCodecConfig:
    """Architecture and latent normalisation of :class:`ConvAutoencoder`."""

    latent_channels: int = 4
    """C of the latent."""
    base_channels: int = 32
    """Channels at full resolution; doubled after each downsampling, capped at ``max_channels``."""
    num_down: int = 3
    """Number of stride-2 stages; ``downsample = 2 ** num_down``."""
    max_channels: int = 128
    norm_groups: int = 8
    """GroupNorm groups; must divide ``base_channels`` and ``max_channels``."""
    latent_l2: float = 1e-4
    """Weight of the mean-squared-latent penalty in ``fit`` (keeps the raw latent scale bounded)."""
    scaling_factor: float = 1.0
    """encode() returns ``(z - shift_factor) * scaling_factor``; estimated from data by ``fit``."""
    shift_factor: float = 0.0

    def __post_init__(self) -> None:
        for name in ("latent_channels", "base_channels", "max_channels", "norm_groups"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ConvCodecConfig.{name} must be a positive int, got {value!r}")
        if not isinstance(self.num_down, int) or self.num_down < 0:
            raise ValueError(f"ConvCodecConfig.num_down must be an int >= 0, got {self.num_down!r}")
        if self.max_channels < self.base_channels:
            raise ValueError(
                f"ConvCodecConfig.max_channels={self.max_channels} must be >= base_channels={self.base_channels}"
            )
        for name in ("base_channels", "max_channels"):
            if getattr(self, name) % self.norm_groups:
                raise ValueError(
                    f"ConvCodecConfig.{name}={getattr(self, name)} must be divisible by norm_groups={self.norm_groups}"
                )
        if not self.latent_l2 >= 0:
            raise ValueError(f"ConvCodecConfig.latent_l2 must be >= 0, got {self.latent_l2!r}")
        if not (math.isfinite(self.scaling_factor) and self.scaling_factor > 0):
            raise ValueError(f"ConvCodecConfig.scaling_factor must be finite and > 0, got {self.scaling_factor!r}")
        if not math.isfinite(self.shift_factor):
            raise ValueError(f"ConvCodecConfig.shift_factor must be finite, got {self.shift_factor!r}")

    def channels(self, level: int) -> int:
        """Channels at resolution level ``level`` (0 = full resolution)."""
        return min(self.base_channels * 2**level, self.max_channels)


class _ResBlock(nn.Module):
    """Pre-activation residual block: x + conv(SiLU(GN(conv(SiLU(GN(x))))))."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.GroupNorm(groups, channels),
            nn.SiLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(groups, channels),
            nn.SiLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


def _sync_after_load(module: ConvAutoencoder, _incompatible_keys: Any) -> None:
    module._sync_config()  # a module-level function, so the codec still pickles


class ConvAutoencoder(ImageCodec):
    """A small deterministic convolutional autoencoder (GroupNorm/SiLU residual blocks, stride-2
    convolutions down, nearest upsampling + convolution up).

    Deterministic on purpose: the flow head needs one fixed target latent per frame, a VAE's
    posterior mode is what would be used anyway, and sampling noise only slows the short CPU
    training. Without a KL term nothing pins the latent scale, so ``fit`` adds a small L2
    penalty on the latents (bounds their magnitude) and then measures their mean and std on the
    data; ``encode`` applies that shift/scale so its output is ~zero-mean, unit-variance.
    The scale factors live in buffers (so ``state_dict`` carries them) and in ``config_dict``.
    """

    def __init__(self, config: ConvCodecConfig | None = None) -> None:
        super().__init__()
        self.config = config = replace(config) if config is not None else ConvCodecConfig()  # own copy
        self.latent_channels = config.latent_channels
        self.downsample = 2**config.num_down
        g = config.norm_groups
        top = config.channels(config.num_down)

        enc: list[nn.Module] = [nn.Conv2d(3, config.base_channels, 3, padding=1)]
        for level in range(config.num_down):
            c_in, c_out = config.channels(level), config.channels(level + 1)
            enc += [_ResBlock(c_in, g), nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)]
        enc += [_ResBlock(top, g), nn.GroupNorm(g, top), nn.SiLU(), nn.Conv2d(top, config.latent_channels, 1)]
        self.encoder = nn.Sequential(*enc)

        dec: list[nn.Module] = [nn.Conv2d(config.latent_channels, top, 3, padding=1), _ResBlock(top, g)]
        for level in reversed(range(config.num_down)):
            c_in, c_out = config.channels(level + 1), config.channels(level)
            dec += [
                nn.Upsample(scale_factor=2, mode="nearest"),
                nn.Conv2d(c_in, c_out, 3, padding=1),
                _ResBlock(c_out, g),
            ]
        dec += [nn.GroupNorm(g, config.base_channels), nn.SiLU(), nn.Conv2d(config.base_channels, 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)

        self.register_buffer("scaling_factor", torch.tensor(float(config.scaling_factor)))
        self.register_buffer("shift_factor", torch.tensor(float(config.shift_factor)))
        self._sync_config()
        self.register_load_state_dict_post_hook(_sync_after_load)

    def _sync_config(self) -> None:
        """The buffers are the truth (float32); keep ``config`` equal to them."""
        self.config.scaling_factor = float(self.scaling_factor)
        self.config.shift_factor = float(self.shift_factor)

    def encode_raw(self, images: torch.Tensor) -> torch.Tensor:
        """Un-normalised encoder output (what ``fit`` trains)."""
        self._check_images(images)
        return self.encoder(images)

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        """Decoder output for un-normalised latents, not clamped (what ``fit`` trains)."""
        self._check_latents(z)
        return self.decoder(z)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        return (self.encode_raw(images) - self.shift_factor) * self.scaling_factor

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.decode_raw(latents / self.scaling_factor + self.shift_factor).clamp(-1.0, 1.0)

    def config_dict(self) -> dict[str, Any]:
        self._sync_config()
        return {"type": type(self).__name__, **asdict(self.config)}

    def fit(
        self,
        images: np.ndarray,
        steps: int = 1000,
        batch_size: int = 32,
        lr: float = 1e-3,
        seed: int = 0,
        weight_decay: float = 0.0,
    ) -> list[float]:
        """Train on uint8 frames ``(N, H, W, 3)`` with AdamW on MSE + ``latent_l2``·mean(z²), then
        estimate the latent shift/scale from the same frames.

        Batches are drawn with a generator seeded by ``seed`` (weights are initialised at
        construction; seed torch before building the codec for a fully reproducible run).

        Returns:
            The training loss of every step.
        """
        if steps < 1 or batch_size < 1 or not lr > 0:
            raise ValueError(f"fit needs steps >= 1, batch_size >= 1 and lr > 0, got {steps}, {batch_size}, {lr}")
        data = images_to_tensor(images)
        if data.shape[0] < 1:
            raise ValueError("fit got an empty image array")
        self._check_images(data)
        device = self.scaling_factor.device
        gen = torch.Generator().manual_seed(seed)
        opt = torch.optim.AdamW(self.parameters(), lr=lr, weight_decay=weight_decay)
        self.train()
        losses: list[float] = []
        for _ in range(steps):
            idx = torch.randint(0, data.shape[0], (min(batch_size, data.shape[0]),), generator=gen)
            x = data[idx].to(device)
            z = self.encode_raw(x)
            loss = F.mse_loss(self.decode_raw(z), x) + self.config.latent_l2 * z.pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        opt.zero_grad(set_to_none=True)  # leave no stale gradient behind (a frozen codec inside a model)
        self.eval()
        self.calibrate(images)
        return losses

    @torch.no_grad()
    def calibrate(self, images: np.ndarray, batch_size: int = 64) -> tuple[float, float]:
        """Set shift/scale so that ``encode`` of these uint8 frames is zero-mean, unit-variance.

        Returns:
            (shift_factor, scaling_factor).
        """
        data = images_to_tensor(images)
        device = self.scaling_factor.device
        z = torch.cat([self.encode_raw(b.to(device)) for b in data.split(batch_size)])
        shift, std = float(z.mean()), float(z.std())
        scale = 1.0 / max(std, 1e-6)
        self.shift_factor.fill_(shift)
        self.scaling_factor.fill_(scale)
        self._sync_config()
        return self.config.shift_factor, self.config.scaling_factor


# --------------------------------------------------------------------------------------------
# the Wan2.1 VAE (full scale)

_WAN_WEIGHTS = ("diffusion_pytorch_model*.safetensors", "diffusion_pytorch_model*.bin")


class WanVAECodec(ImageCodec):
    """Single frames through the Wan2.1 video VAE (``diffusers.AutoencoderKLWan``), T = 1.

    Images become ``(B, 3, 1, H, W)`` clips; the first frame of a Wan clip is encoded on its own
    (causal convolutions), so T = 1 gives one latent frame. ``encode`` takes the posterior mode
    and normalises as the Wan pipelines do, ``(z - latents_mean) / latents_std`` per channel;
    ``decode`` inverts it before the VAE decoder.
    """

    def __init__(self, vae: Any) -> None:
        super().__init__()
        cfg = vae.config
        z_dim = int(cfg.z_dim)
        mean, std = list(cfg.latents_mean), list(cfg.latents_std)
        if len(mean) != z_dim or len(std) != z_dim:
            raise ValueError(
                f"AutoencoderKLWan config: latents_mean ({len(mean)}) and latents_std ({len(std)}) "
                f"must have z_dim={z_dim} entries"
            )
        if min(std) <= 0:
            raise ValueError(f"AutoencoderKLWan config: latents_std must be > 0, got {std}")
        self.vae = vae
        self.latent_channels = z_dim
        self.downsample = self.spatial_factor(dict(cfg))
        self.register_buffer("latents_mean", torch.tensor(mean).view(1, z_dim, 1, 1), persistent=False)
        self.register_buffer("latents_std", torch.tensor(std).view(1, z_dim, 1, 1), persistent=False)

    @staticmethod
    def spatial_factor(vae_config: dict[str, Any]) -> int:
        """Spatial downsampling computed from the architecture: one stride-2 stage per ``dim_mult``
        entry but the last, times the patchify factor (Wan2.1: 2³ = 8; Wan2.2: 2³·2 = 16)."""
        dim_mult = vae_config.get("dim_mult", [1, 2, 4, 4])
        return 2 ** (len(dim_mult) - 1) * int(vae_config.get("patch_size") or 1)

    @classmethod
    def from_config(cls, vae_config: dict[str, Any]) -> WanVAECodec:
        """Randomly initialised VAE from an ``AutoencoderKLWan`` config dict."""
        from diffusers import AutoencoderKLWan

        vae = AutoencoderKLWan.from_config(dict(vae_config))
        return cls(vae.eval())

    @classmethod
    def from_pretrained(cls, local_dir: str | Path, torch_dtype: torch.dtype | None = None) -> WanVAECodec:
        """Load a local diffusers-format VAE directory (``config.json`` + ``diffusion_pytorch_model
        .safetensors``), or a Wan pipeline directory that holds one under ``vae/``. Never downloads.

        Raises:
            FileNotFoundError: naming the directory and the missing file.
        """
        from diffusers import AutoencoderKLWan

        root = Path(local_dir).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(
                f"WanVAECodec.from_pretrained: directory {str(root)!r} does not exist; pass a local "
                f"diffusers-format AutoencoderKLWan directory (config.json + diffusion_pytorch_model.safetensors), "
                f"e.g. the vae/ folder of a Wan2.1 Diffusers checkpoint"
            )
        path = (
            root if (root / "config.json").is_file() or not (root / "vae" / "config.json").is_file() else root / "vae"
        )
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"WanVAECodec.from_pretrained: {str(path / 'config.json')!r} is missing (directory "
                f"{str(root)!r} holds no AutoencoderKLWan config, nor a vae/ subfolder with one)"
            )
        if not any(any(path.glob(pattern)) for pattern in _WAN_WEIGHTS):
            raise FileNotFoundError(
                f"WanVAECodec.from_pretrained: no weights in {str(path)!r}: expected "
                f"'diffusion_pytorch_model.safetensors' (or .bin / a sharded index) beside config.json"
            )
        kwargs = {"torch_dtype": torch_dtype} if torch_dtype is not None else {}
        vae = AutoencoderKLWan.from_pretrained(str(path), local_files_only=True, **kwargs)
        return cls(vae.eval())

    @staticmethod
    def tiny_config(z_dim: int = 4) -> dict[str, Any]:
        """A tiny random ``AutoencoderKLWan`` config with Wan2.1's layout (8× spatial, 4× temporal)
        that runs in milliseconds on a CPU, for tests. Its latent mean/std are non-trivial on
        purpose, so a missing normalisation shows."""
        return {
            "base_dim": 8,
            "z_dim": z_dim,
            "dim_mult": [1, 1, 2, 2],
            "num_res_blocks": 1,
            "attn_scales": [],
            "temperal_downsample": [False, True, True],
            "dropout": 0.0,
            "latents_mean": [0.25 * (i % 3) - 0.25 for i in range(z_dim)],
            "latents_std": [0.5 + 0.5 * (i % 4) for i in range(z_dim)],
            "scale_factor_spatial": 8,
            "scale_factor_temporal": 4,
        }

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        self._check_images(images)
        x = images.to(self.vae.dtype).unsqueeze(2)  # (B, 3, T=1, H, W)
        z = self.vae.encode(x).latent_dist.mode()[:, :, 0]
        return (z.float() - self.latents_mean) / self.latents_std

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        self._check_latents(latents)
        z = latents.float() * self.latents_std + self.latents_mean
        out = self.vae.decode(z.to(self.vae.dtype).unsqueeze(2)).sample[:, :, 0]
        return out.float().clamp(-1.0, 1.0)

    def config_dict(self) -> dict[str, Any]:
        vae_cfg = {k: v for k, v in dict(self.vae.config).items() if not k.startswith("_")}
        return {"type": type(self).__name__, "vae": json.loads(json.dumps(vae_cfg))}


# --------------------------------------------------------------------------------------------
# rebuild from config


def build_codec(config: dict[str, Any]) -> ImageCodec:
    """Rebuild a codec (random weights) from its ``config_dict()``; load the ``state_dict`` after.

    Raises:
        ValueError: on an unknown or missing ``"type"``, or unknown ConvAutoencoder fields.
    """
    cfg = dict(config)
    kind = cfg.pop("type", None)
    if kind == ConvAutoencoder.__name__:
        known = {f.name for f in fields(ConvCodecConfig)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"build_codec: unknown ConvCodecConfig fields {unknown}; known: {sorted(known)}")
        return ConvAutoencoder(ConvCodecConfig(**cfg))
    if kind == WanVAECodec.__name__:
        if "vae" not in cfg:
            raise ValueError("build_codec: a WanVAECodec config needs the AutoencoderKLWan config under 'vae'")
        return WanVAECodec.from_config(cfg["vae"])
    raise ValueError(
        f"build_codec: unknown codec type {kind!r}; expected one of "
        f"{[ConvAutoencoder.__name__, WanVAECodec.__name__]} (the 'type' key of config_dict())"
    )
