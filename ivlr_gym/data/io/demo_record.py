"""The in-memory demonstration record (:class:`Demo`) and its error type: the lowest layer of
the demo code, which every file format (:mod:`ivlr_gym.data.io.hdf5` for HDF5,
:mod:`ivlr_gym.data.io.lerobot` for LeRobotDataset folders) imports, so the formats do not import
each other to share it. ``ivlr_gym.data.io.demo`` re-exports every public name here."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ivlr_gym.errors import IVLRError

RESERVED_METADATA = ("hdf5_attrs", "source")
"""Metadata keys the readers fill in (not stored in ``ivlr_metadata``)."""

IMAGE_PREFERENCE = ("agentview_rgb", "agentview_image", "image", "sensor_data/base_camera/rgb")
"""Camera keys :meth:`Demo.frames` tries first, in order, before any other ``*rgb`` key."""


class DemoFormatError(IVLRError, ValueError):
    """A demonstration (in memory or in a file) does not have the expected layout."""


@dataclass
class Demo:
    """One demonstration: T actions, the observations around them and what it was for."""

    demo_id: str
    actions: np.ndarray
    """(T, A) float32; LIBERO's A = 7 (Δpos 3, Δrot 3, gripper 1)."""
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    """Per-step observations, each with T (LIBERO: before every action) or T+1 (ManiSkill:
    plus the final one) leading entries; ``*rgb`` keys are uint8 (L, H, W, 3)."""
    instruction: str = ""
    env_id: str = ""
    success: bool = True
    states: np.ndarray | None = None
    """(T or T+1, D) flat simulator state (LIBERO ``states``), if recorded."""
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    privileged: dict[str, np.ndarray] = field(default_factory=dict)
    """Per-step privileged state (T or T+1 leading entries), e.g. object poses."""
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    """Other per-step datasets of the file (LIBERO ``robot_states``, ManiSkill ``terminated``)."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """JSON-serialisable free metadata; readers add ``source`` and ``hdf5_attrs``."""

    def __post_init__(self) -> None:
        where = f"demo {self.demo_id!r}"
        if not isinstance(self.demo_id, str) or not self.demo_id:
            raise DemoFormatError(f"Demo.demo_id must be a non-empty str, got {self.demo_id!r}")
        actions = np.asarray(self.actions)
        if actions.ndim != 2 or not np.issubdtype(actions.dtype, np.number):
            raise DemoFormatError(
                f"{where}: actions must be a numeric (T, A) array, got shape {actions.shape} dtype {actions.dtype}"
            )
        self.actions = actions.astype(np.float32, copy=False)
        t = len(self.actions)
        self.obs = _check_steps(self.obs, t, f"{where}: obs")
        for key, value in self.obs.items():
            if key.rsplit("/", 1)[-1].endswith("rgb") and (
                value.dtype != np.uint8 or value.ndim != 4 or value.shape[-1] != 3
            ):
                raise DemoFormatError(
                    f"{where}: obs[{key!r}] must be uint8 (L, H, W, 3), got shape {value.shape} "
                    f"dtype {value.dtype}; convert with (img * 255).astype(np.uint8)"
                )
        lengths = {len(v) for v in self.obs.values()}
        if len(lengths) > 1:
            raise DemoFormatError(
                f"{where}: obs arrays have different lengths "
                f"{ {k: len(v) for k, v in self.obs.items()} }; all need T={t} or all T+1"
            )
        self.privileged = _check_steps(self.privileged, t, f"{where}: privileged")
        self.extras = _check_steps(self.extras, t, f"{where}: extras")
        for name in ("states", "rewards", "dones"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _check_steps({name: value}, t, where)[name])
        self.instruction = str(self.instruction)
        self.env_id = str(self.env_id)
        self.success = bool(self.success)
        self.metadata = dict(self.metadata)

    @property
    def num_steps(self) -> int:
        """T, the number of actions (robomimic's ``num_samples``)."""
        return len(self.actions)

    def frames(self, camera: str | None = None) -> np.ndarray:
        """uint8 (L, H, W, 3) frames of ``camera`` (default: the third-person camera)."""
        rgb = [k for k in self.obs if k.rsplit("/", 1)[-1].endswith("rgb") or k in IMAGE_PREFERENCE]
        if camera is not None:
            if camera not in self.obs:
                raise DemoFormatError(f"demo {self.demo_id!r} has no camera {camera!r}; image keys: {rgb}")
            return self.obs[camera]
        for key in IMAGE_PREFERENCE:
            if key in self.obs:
                return self.obs[key]
        if not rgb:
            raise DemoFormatError(
                f"demo {self.demo_id!r} has no image observations (obs keys {sorted(self.obs)}); "
                "record demos with a camera, e.g. ManiSkill obs_mode='rgb'"
            )
        return self.obs[sorted(rgb)[0]]


def _check_steps(arrays: dict[str, Any], t: int, where: str) -> dict[str, np.ndarray]:
    if not isinstance(arrays, dict):
        raise DemoFormatError(f"{where} must be a dict of arrays, got {type(arrays).__name__}")
    out = {}
    for key, value in arrays.items():
        arr = np.asarray(value)
        if arr.ndim == 0 or len(arr) not in (t, t + 1):
            raise DemoFormatError(
                f"{where}[{key!r}] has shape {arr.shape}; per-step arrays need T={t} or T+1 "
                f"leading entries to match actions"
            )
        out[str(key)] = arr
    return out


# ---- writing ------------------------------------------------------------------------------
def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")
