"""The low-poly stand-in of a mesh: far fewer triangles, the same extent, made once and cached."""

import numpy as np
import pytest
import trimesh

from ivlr_gym.envs import low_poly as lp


@pytest.fixture
def sphere(tmp_path, monkeypatch):
    monkeypatch.setenv("IVLR_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=5, radius=0.05).export(path)  # 20,480 triangles
    return path


def test_decimates_to_about_the_target_and_keeps_the_extent(sphere):
    mesh = lp.low_poly(sphere, faces=500)
    assert 100 <= len(mesh.triangles) <= 1000
    assert mesh.vertices.shape == (3 * len(mesh.triangles), 3) and mesh.normals.shape == mesh.vertices.shape
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), 0.1, atol=0.01)


def test_cached_after_the_first_call_and_remade_when_broken(sphere, monkeypatch):
    first = lp.low_poly(sphere, faces=500)
    (cached,) = (lp.cache_dir() / "meshes").glob("sphere-*-500.npz")
    with monkeypatch.context() as patch:
        patch.setattr(lp, "_decimate", lambda *a: pytest.fail("decimated again despite the cache"))
        np.testing.assert_array_equal(lp.low_poly(sphere, faces=500).vertices, first.vertices)
    cached.write_bytes(b"not an npz")
    np.testing.assert_array_equal(lp.low_poly(sphere, faces=500).vertices, first.vertices)
    with np.load(cached) as z:  # written again, whole
        np.testing.assert_array_equal(z["vertices"], first.vertices)


def test_missing_mesh_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.stl"):
        lp.low_poly(tmp_path / "nowhere.stl")


def test_an_unwritable_cache_still_gives_the_mesh_and_says_so(sphere, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would go")
    monkeypatch.setenv("IVLR_CACHE", str(blocker))
    with pytest.warns(UserWarning, match="IVLR_CACHE"):
        mesh = lp.low_poly(sphere, faces=500)
    assert len(mesh.triangles) <= 1000
