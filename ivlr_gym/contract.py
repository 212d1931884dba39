"""The observation/action contract shared by every suite adapter (see DESIGN.md).

Text travels in observations as fixed-size, zero-padded UTF-8 byte arrays: gymnasium's
``spaces.Text`` has no shape, so vector envs and stable-baselines3 cannot batch it.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

INSTRUCTION_BYTES = 256
"""Length of the ``instruction`` obs entry (UTF-8, zero padded)."""
CAPTION_BYTES = 128
"""Length of one row of ``trace_text`` (UTF-8, zero padded)."""
ACTION_DIM = 7
"""Δ position (3), Δ rotation axis-angle (3), gripper (1): every suite uses this action."""
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
"""The one gripper sign convention of the harness (LIBERO's): −1 opens, +1 closes."""
STATE_DIM = 8
"""Proprioception: end-effector position (3), orientation axis-angle (3), finger joints (2)."""


def action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)


def encode_text(text: str, size: int) -> np.ndarray:
    """UTF-8 encode ``text`` into a zero-padded uint8 vector; cut at a character boundary."""
    data = text.encode("utf-8")
    if len(data) > size:
        data = data[:size].decode("utf-8", errors="ignore").encode("utf-8")
    out = np.zeros(size, dtype=np.uint8)
    out[: len(data)] = np.frombuffer(data, dtype=np.uint8)
    return out


def decode_text(array: np.ndarray) -> str:
    """Inverse of :func:`encode_text` (stops at the first zero byte)."""
    data = np.asarray(array, dtype=np.uint8).tobytes()
    return data.split(b"\x00", 1)[0].decode("utf-8", errors="replace")


def validate_action(action, dim: int = ACTION_DIM) -> np.ndarray:
    """Return ``action`` as float32 (dim,), or raise a ValueError naming what is wrong.

    Values outside [-1, 1] are clipped (the controllers saturate there anyway); NaN/inf is
    rejected because it would silently corrupt the simulator state. This runs every step, so
    the common case (a finite float array of the right shape) takes the shortest path.
    """
    arr = np.asarray(action, dtype=np.float32)
    if arr.shape != (dim,):
        if arr.size != dim:
            raise ValueError(
                f"action has shape {arr.shape}, expected ({dim},): Δxyz (3), Δ axis-angle (3), "
                f"gripper (1). A batched or chunked action must be split before env.step()."
            )
        arr = arr.reshape(dim)
    values = arr.tolist()
    if not math.isfinite(math.fsum(values)):  # one pass; NaN/inf anywhere makes the sum non-finite
        bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
        raise ValueError(f"action contains non-finite values at indices {bad}: {values}")
    return np.array([min(1.0, max(-1.0, v)) for v in values], dtype=np.float32)


def image_space(height: int, width: int) -> spaces.Box:
    return spaces.Box(0, 255, (height, width, 3), np.uint8)


def base_obs_spaces(image_size: tuple[int, int], wrist: bool) -> dict[str, spaces.Space]:
    """Spaces of the keys every adapter provides (before the trace wrapper adds its own)."""
    h, w = image_size
    out: dict[str, spaces.Space] = {"image": image_space(h, w)}
    if wrist:
        out["wrist_image"] = image_space(h, w)
    out["state"] = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
    out["instruction"] = spaces.Box(0, 255, (INSTRUCTION_BYTES,), np.uint8)
    return out


def quat_to_axis_angle(quat_xyzw) -> np.ndarray:
    """Quaternion (x, y, z, w) → axis-angle with the angle in [0, π].

    The sign of w is normalised first, so q and −q (the same rotation) give the same vector —
    the antipodal trap that makes naive conversions jump by 2π. Scalar math: it runs per step.
    """
    x, y, z, w = (float(v) for v in quat_xyzw)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    sin_half = math.sqrt(x * x + y * y + z * z)
    if sin_half < 1e-9:
        return np.zeros(3)
    scale = 2.0 * math.atan2(sin_half, w) / sin_half
    return np.array([x * scale, y * scale, z * scale])


def axis_angle_to_euler_xyz(rotvec) -> np.ndarray:
    """Axis-angle → intrinsic XYZ Euler angles (R = Rx(a) Ry(b) Rz(c)).

    ManiSkill's end-effector controllers read their rotation input as XYZ Euler angles; the
    harness action carries axis-angle, so adapters convert with this (scalar math, per step).
    """
    x, y, z = (float(v) for v in rotvec)
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.zeros(3)
    kx, ky, kz = x / theta, y / theta, z / theta
    s, c = math.sin(theta), math.cos(theta)
    v = 1.0 - c
    r00 = c + kx * kx * v
    r01 = kx * ky * v - kz * s
    r02 = kx * kz * v + ky * s
    r12 = ky * kz * v - kx * s
    r22 = c + kz * kz * v
    return np.array([math.atan2(-r12, r22), math.asin(max(-1.0, min(1.0, r02))), math.atan2(-r01, r00)])
