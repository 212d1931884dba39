"""Low-poly stand-ins for meshes that a camera sees only a few pixels of.

On a CPU renderer (lavapipe) a draw costs about its triangle count, whatever the image size.
ManiSkill's ``panda_wristcam`` carries the RealSense D415 mesh as the wrist camera's housing:
425 k of the PushCube scene's 582 k triangles, seen by the third-person camera as a few pixels.
A quadric-decimated copy (fast-simplification, through trimesh) draws in a fraction of the time
and changes those few pixels only; it is made once per source mesh and cached on disk.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LOW_POLY_FACES = 2000
"""Target triangle count of a stand-in (the D415 decimates to ≈ 14 k: its many separate parts
stop the decimation there)."""


@dataclass(frozen=True)
class FlatMesh:
    """Triangles with their own three vertices each and face normals: the flat shading an STL
    gets in SAPIEN, so the stand-in shades like the original."""

    vertices: np.ndarray  # (3n, 3) float32
    triangles: np.ndarray  # (n, 3) uint32
    normals: np.ndarray  # (3n, 3) float32

    @property
    def uvs(self) -> np.ndarray:
        return np.zeros((len(self.vertices), 2), np.float32)


def cache_dir() -> Path:
    """``$IVLR_CACHE`` or ``$XDG_CACHE_HOME/ivlr_gym`` (default ``~/.cache/ivlr_gym``)."""
    if os.environ.get("IVLR_CACHE"):
        return Path(os.environ["IVLR_CACHE"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")).expanduser() / "ivlr_gym"


def low_poly(source: str | os.PathLike, faces: int = LOW_POLY_FACES) -> FlatMesh:
    """The decimated copy of the mesh file ``source``, from the cache when it holds one (keyed
    by the file's bytes and ``faces``)."""
    source = Path(source)
    if not source.is_file():
        raise FileNotFoundError(f"mesh {source} not found: the low-poly stand-in is made from it")
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:16]
    path = cache_dir() / "meshes" / f"{source.stem}-{digest}-{faces}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return FlatMesh(z["vertices"], z["triangles"], z["normals"])
        except (OSError, ValueError, KeyError):
            pass  # a broken cache file is made again below
    mesh = _decimate(source, faces)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, vertices=mesh.vertices, triangles=mesh.triangles, normals=mesh.normals)
        os.replace(tmp, path)  # atomic: parallel evaluation workers never read a half-written file
    except OSError as exc:  # a read-only home: the mesh is still right, only made again next time
        warnings.warn(
            f"could not cache the low-poly mesh in {path.parent} ({exc}); set IVLR_CACHE to a writable folder"
        )
    return mesh


def _decimate(source: Path, faces: int) -> FlatMesh:
    import trimesh

    try:
        import fast_simplification  # noqa: F401  (trimesh's quadric decimation backend)
    except ImportError as exc:
        raise ImportError(
            "the low-poly wrist-camera housing needs fast-simplification: "
            "pip install 'ivlr-gym[maniskill]' (or pip install fast-simplification), "
            "or make the env with low_poly_housing=False"
        ) from exc
    mesh = trimesh.load(source, force="mesh")
    small = mesh.simplify_quadric_decimation(face_count=faces)
    vertices = small.vertices[small.faces].reshape(-1, 3).astype(np.float32)
    normals = np.repeat(small.face_normals, 3, axis=0).astype(np.float32)
    triangles = np.arange(len(vertices), dtype=np.uint32).reshape(-1, 3)
    return FlatMesh(vertices, triangles, normals)
