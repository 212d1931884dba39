"""Decimated visual meshes for a compiled MuJoCo model: the same physics, a fifth of the draw.

A CPU renderer (Mesa llvmpipe) pays per triangle whatever the image size: the LIBERO-Long task-0
scene draws 400 k visual triangles (basket 66 k, room 60 k, each grocery item 14–29 k), ≈ 60 ms a
64 px camera, against ≈ 1.5 ms with the visual group hidden. At 64 px an object spans a few dozen
pixels, so a tenth of its triangles draws the same picture up to shading (mean absolute
difference ≈ 4 of 255 on task 0's two cameras) in ≈ a fifth of the time.

The decimation edits only the faces of meshes that no colliding geom uses, in place, after
compilation: inertia was computed at compile time and collision never reads those meshes, so
every physics quantity stays bit-identical (``tests/test_libero_low_poly.py``). Each kept face
reuses the vertices, texture coordinates and (flat) normals the mesh already has, so no array of
the model changes size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KEEP = 0.1
"""Fraction of a mesh's triangles (after welding shared corners) that the decimation keeps."""

MIN_FACES = 400
"""Meshes with fewer triangles are left as they are (a tenth of them would show)."""


@dataclass(frozen=True)
class Decimation:
    """What :func:`decimate_visual_meshes` did: triangles drawn before and after, meshes changed."""

    faces_before: int
    faces_after: int
    meshes: list[int]


def visual_only_meshes(model) -> list[int]:
    """Ids of the meshes that only non-colliding geoms draw (a mesh shared with a colliding geom
    is left out: its convex hull is the collision shape)."""
    import mujoco

    drawn, colliding = set(), set()
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = int(model.geom_dataid[g])
        (colliding if model.geom_contype[g] or model.geom_conaffinity[g] else drawn).add(mesh)
    return sorted(drawn - colliding)


def decimate_visual_meshes(model, keep: float = KEEP, min_faces: int = MIN_FACES) -> Decimation:
    """Decimate, in place, every visual-only mesh of ``model`` (a ``mujoco.MjModel``) with at
    least ``min_faces`` triangles to about ``keep`` of them. Upload the meshes to a render
    context made before this with :func:`upload_meshes`."""
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep={keep}: the fraction of triangles kept must be in (0, 1]")
    before = after = 0
    changed = []
    for mesh in visual_only_meshes(model):
        n = int(model.mesh_facenum[mesh])
        before += n
        if n < min_faces or keep == 1.0:
            after += n
            continue
        after += _decimate_mesh(model, mesh, keep)
        changed.append(mesh)
    return Decimation(before, after, changed)


def _decimate_mesh(model, mesh: int, keep: float) -> int:
    import fast_simplification

    adr, n = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
    vadr, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    faces = model.mesh_face[adr : adr + n].astype(np.int64)
    # OBJ meshes arrive as triangle soups (three vertices per face): weld corners by position
    welded, of_vertex = np.unique(
        model.mesh_vert[vadr : vadr + nv].astype(np.float64).round(7), axis=0, return_inverse=True
    )
    of_vertex = of_vertex.ravel()
    wfaces = _proper(of_vertex[faces])
    _, _, collapses = fast_simplification.simplify(welded, wfaces, target_reduction=1.0 - keep, return_collapses=True)
    points, small, merged_into = fast_simplification.replay_simplification(welded, wfaces, collapses)
    # each decimated vertex stands at the welded vertex nearest to it among those merged into it
    src = np.nonzero(merged_into >= 0)[0]
    order = np.argsort(-np.linalg.norm(welded[src] - points[merged_into[src]], axis=1))
    stand_in = np.full(len(points), -1, np.int64)
    stand_in[merged_into[src[order]]] = src[order]  # the last write (the nearest) wins
    kept = _proper(stand_in[small])
    # a welded vertex's corner attributes: those of its first corner in the original faces
    corners = of_vertex[faces.ravel()]
    first = np.empty(len(welded), np.int64)
    first[corners[::-1]] = np.arange(len(corners))[::-1]
    c = first[kept]
    k = len(kept)
    model.mesh_face[adr : adr + k] = faces.ravel()[c]
    model.mesh_facetexcoord[adr : adr + k] = model.mesh_facetexcoord[adr : adr + n].ravel()[c]
    nadr, nn = int(model.mesh_normaladr[mesh]), int(model.mesh_normalnum[mesh])
    if k <= nn:  # flat normals of the new faces (their corners' old normals shade the old faces)
        p = welded[kept]
        normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        model.mesh_normal[nadr : nadr + k] = normal
        model.mesh_facenormal[adr : adr + k] = np.arange(k)[:, None]
    else:
        model.mesh_facenormal[adr : adr + k] = model.mesh_facenormal[adr : adr + n].ravel()[c]
    model.mesh_facenum[mesh] = k
    return k


def _proper(faces: np.ndarray) -> np.ndarray:
    """The faces whose three corners are distinct."""
    return faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]


def upload_meshes(model, context, meshes: list[int]) -> None:
    """Send ``meshes`` of ``model`` again to a robosuite render context (its GL context current)."""
    import mujoco

    context.gl_ctx.make_current()
    for mesh in meshes:
        mujoco.mjr_uploadMesh(model, context.con, mesh)
