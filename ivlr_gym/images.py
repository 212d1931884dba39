"""Image conventions: how a frame's rows and columns are oriented, in one place.

MuJoCo (LIBERO) renders rows bottom-up. The harness names three orientations and converts
between them with row/column flips:

* ``upright`` — rows top-down, as a photo (the env default, what ManiSkill renders);
* ``openvla`` — rotated 180° from upright: rows *and* columns flipped relative to MuJoCo's raw
  buffer, the convention OpenVLA/openpi LIBERO policies and datasets use;
* ``raw`` — MuJoCo's buffer as rendered (rows bottom-up).

Used by the LIBERO adapter (orienting rendered frames), training (converting each demo file's
frames to the env's convention) and the pseudo-trace pipeline (its view transforms).
"""

from __future__ import annotations

from typing import Any

import numpy as np

IMAGE_CONVENTIONS = ("upright", "openvla", "raw")
"""Every orientation the harness knows (``image_convention=`` of the LIBERO envs, training's
``data.image_convention``, a LeRobot mapping's ``image_convention``)."""

FLIPS_FROM_RAW = {"raw": (False, False), "upright": (True, False), "openvla": (True, True)}
"""(rows flipped, columns flipped) of each convention relative to MuJoCo's raw buffer."""

ROBOSUITE_CONVENTIONS = {"opengl": "raw", "opencv": "upright"}
"""robosuite's ``macros.IMAGE_CONVENTION``, which LIBERO's dataset script stores as the file
attribute ``macros_image_convention``: OpenGL rows are bottom-up, OpenCV rows top-down."""

VIEW_TRANSFORMS = {"none": (False, False), "hflip": (False, True), "vflip": (True, False), "rot180": (True, True)}
"""The pseudo-trace pipeline's camera-view normalisations as (rows flipped, columns flipped)."""


def check_convention(value: Any, what: str = "image_convention") -> str:
    """``value`` if it is one of :data:`IMAGE_CONVENTIONS`, else a ValueError naming ``what``."""
    if value not in IMAGE_CONVENTIONS:
        raise ValueError(f"{what}={value!r}; choose one of {IMAGE_CONVENTIONS}")
    return value


def flip(images: np.ndarray, rows: bool, cols: bool) -> np.ndarray:
    """Flip the row and/or column axes of (..., H, W, C) images; always a contiguous array."""
    out = images[..., ::-1, :, :] if rows else images
    out = out[..., :, ::-1, :] if cols else out
    return np.ascontiguousarray(out)


def convert(images: np.ndarray, source: str, target: str) -> np.ndarray:
    """Re-orient (..., H, W, C) images from one :data:`IMAGE_CONVENTIONS` entry to another."""
    if source not in FLIPS_FROM_RAW or target not in FLIPS_FROM_RAW:
        raise ValueError(f"image conventions are {IMAGE_CONVENTIONS}, got {source!r} → {target!r}")
    (r0, c0), (r1, c1) = FLIPS_FROM_RAW[source], FLIPS_FROM_RAW[target]
    return flip(images, r0 != r1, c0 != c1)


def view_transform(images: np.ndarray, transform: str) -> np.ndarray:
    """Apply a :data:`VIEW_TRANSFORMS` entry to (..., H, W, C) images (``none`` returns them as they are)."""
    if transform not in VIEW_TRANSFORMS:
        raise ValueError(f"unknown view transform {transform!r}; use one of {tuple(VIEW_TRANSFORMS)}")
    if transform == "none":
        return images
    return flip(images, *VIEW_TRANSFORMS[transform])


def image_convention_of(demo: Any) -> str:
    """How a demo's frames are oriented: recorded by the collector (ivlr-gym) or by LIBERO's
    dataset script (``macros_image_convention``), else inferred — ivlr-gym collections are
    upright (ManiSkill renders upright; so does the LIBERO adapter by default), a LIBERO file
    without the attribute holds MuJoCo's raw bottom-up rows (robosuite's default).

    Raises:
        DemoFormatError: the demo records a convention the harness does not know.
    """
    from ivlr_gym.data.io.demo_record import DemoFormatError

    recorded = demo.metadata.get("image_convention")
    if recorded is not None:
        if recorded not in IMAGE_CONVENTIONS:
            raise DemoFormatError(
                f"demo {demo.demo_id!r} records image_convention={recorded!r}; known: {IMAGE_CONVENTIONS}"
            )
        return recorded
    macro = demo.metadata.get("hdf5_attrs", {}).get("data", {}).get("macros_image_convention")
    if macro is not None:
        if macro not in ROBOSUITE_CONVENTIONS:
            raise DemoFormatError(
                f"demo {demo.demo_id!r}: unknown macros_image_convention {macro!r}; "
                f"known: {sorted(ROBOSUITE_CONVENTIONS)}"
            )
        return ROBOSUITE_CONVENTIONS[macro]
    if demo.metadata.get("collector") or demo.metadata.get("source", {}).get("format") == "maniskill":
        return "upright"
    return "raw"
