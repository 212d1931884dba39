"""Headless renderer checks that fail early with the command that fixes them."""

from __future__ import annotations

import ctypes
import os

SETUP_COMMAND = "bash scripts/setup.sh"
"""The README's set-up step: installs EGL/OSMesa and Mesa 25 lavapipe Vulkan on Debian 12."""


def ensure_mujoco_gl() -> str:
    """Pick MuJoCo's headless backend (EGL by default) and check its library loads.

    Must run before mujoco/robosuite are imported: they read ``MUJOCO_GL`` at import time.
    """
    from ivlr_gym.errors import SetupError

    backend = os.environ.setdefault("MUJOCO_GL", "egl")
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    libs = {"egl": ("libEGL.so.1", "libegl1"), "osmesa": ("libOSMesa.so.8", "libosmesa6")}
    if backend in libs:
        lib, pkg = libs[backend]
        try:
            ctypes.CDLL(lib)
        except OSError as exc:
            raise SetupError(
                f"MUJOCO_GL={backend} needs {lib}, which does not load ({exc}). Install it with "
                f"`{SETUP_COMMAND}` (or `apt-get install {pkg}`), or set MUJOCO_GL to another backend."
            ) from exc
    return backend


def vulkan_error(exc: BaseException) -> Exception:
    """Wrap a SAPIEN start-up failure in a SetupError that names the Vulkan fix."""
    from ivlr_gym.errors import SetupError

    return SetupError(
        "SAPIEN (ManiSkill3) found no usable Vulkan device: "
        f"{type(exc).__name__}: {exc}. On a CPU machine it needs Mesa >= 25 lavapipe "
        f"(Debian 12's Mesa 22.3 is rejected); `{SETUP_COMMAND}` installs mesa-vulkan-drivers "
        "from bookworm-backports, or point VK_ICD_FILENAMES at an lvp_icd json."
    )
