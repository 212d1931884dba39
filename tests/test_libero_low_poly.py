"""Decimated visual meshes (``LiberoEnv(low_poly_meshes=True)``): the physics is bit-identical to
the official meshes', only the frames' shading changes, and a mesh a colliding geom uses is never
touched."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import trimesh

import ivlr_gym  # noqa: F401
from ivlr_gym.envs.mujoco_meshes import decimate_visual_meshes, visual_only_meshes
from ivlr_gym.evaluation import EvalConfig
from ivlr_gym.evaluation.runner import evaluation_identity
from policies import RandomPolicy


def _model() -> mujoco.MjModel:
    """A falling body drawn by one icosphere (visual only) and colliding through another."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)  # 1,280 faces

    def mesh(name: str) -> str:
        vertex = " ".join(f"{x:.6f}" for x in sphere.vertices.ravel())
        face = " ".join(str(i) for i in sphere.faces.ravel())
        return f'<mesh name="{name}" vertex="{vertex}" face="{face}"/>'

    return mujoco.MjModel.from_xml_string(
        f"""<mujoco><asset>{mesh("look")}{mesh("touch")}</asset><worldbody>
        <geom type="plane" size="1 1 0.1"/>
        <body pos="0 0 0.3"><freejoint/>
          <geom type="mesh" mesh="look" contype="0" conaffinity="0" group="1" density="0"/>
          <geom type="mesh" mesh="touch" group="0"/>
        </body></worldbody></mujoco>"""
    )


def _trajectory(model: mujoco.MjModel, steps: int = 400) -> np.ndarray:
    data = mujoco.MjData(model)
    data.qvel[:6] = [0.3, -0.2, 0.0, 2.0, 1.0, -3.0]
    out = []
    for _ in range(steps):
        mujoco.mj_step(model, data)
        out.append(np.concatenate([data.qpos, data.qvel]))
    return np.array(out)


def test_decimation_touches_visual_only_meshes_and_no_physics():
    model, reference = _model(), _model()
    look = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, "look")
    touch = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, "touch")
    assert visual_only_meshes(model) == [look]
    done = decimate_visual_meshes(model, keep=0.1)
    assert done.meshes == [look] and done.faces_before == 1280
    assert 64 <= model.mesh_facenum[look] <= 200 and done.faces_after == model.mesh_facenum[look]
    assert model.mesh_facenum[touch] == reference.mesh_facenum[touch]
    adr, n = model.mesh_faceadr[look], model.mesh_facenum[look]
    faces = model.mesh_face[adr : adr + n]
    assert faces.min() >= 0 and faces.max() < model.mesh_vertnum[look]  # the mesh's own vertices
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all()
    trajectory = _trajectory(model)
    assert trajectory[-1, 2] < 0.1  # it fell and rests on the colliding sphere
    assert np.array_equal(trajectory, _trajectory(reference))


def test_decimation_refuses_a_fraction_outside_the_unit_interval():
    with pytest.raises(ValueError, match="keep=0"):
        decimate_visual_meshes(_model(), keep=0.0)


@pytest.mark.libero
def test_libero_low_poly_meshes_keep_the_physics_and_most_pixels():
    """LIBERO-Long task 3 (cabinet, wine rack, drawer joints), random actions, an official and a
    decimated env alive side by side in one process, stepped in turn: every state and proprio
    reading equal, frames within a few grey levels on average, ≥ 4× fewer triangles; and each env
    draws its own meshes (robosuite draws in the last env's GL context unless told otherwise)."""
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 7)).astype(np.float32)
    envs = [gym.make("IVLR-LiberoLong-v0", task_id=3, image_size=64, low_poly_meshes=low) for low in (False, True)]
    try:
        runs = [([env.reset(options={"episode": 2})[0]], []) for env in envs]
        for a in actions:
            for env, (frames, states) in zip(envs, runs):
                frames.append(env.step(a)[0])
                states.append(env.unwrapped.backend.env.sim.get_state().flatten())
        (full, full_states), (low, low_states) = runs
        assert all(np.array_equal(a, b) for a, b in zip(full_states, low_states))
        assert all(np.array_equal(a["state"], b["state"]) for a, b in zip(full, low))
        for key in ("image", "wrist_image"):
            diff = np.mean([np.abs(a[key].astype(int) - b[key].astype(int)).mean() for a, b in zip(full, low)])
            assert 0.1 < diff < 10, (key, diff)  # drawn differently, but the same scene
        alone = gym.make("IVLR-LiberoLong-v0", task_id=3, image_size=64)
        try:  # the official env, stepped beside the decimated one, drew what an env alone draws
            obs = alone.reset(options={"episode": 2})[0]
            for a in actions:
                obs = alone.step(a)[0]
            assert np.array_equal(obs["image"], full[-1]["image"])
        finally:
            alone.close()
        faces = [
            sum(int(m.mesh_facenum[i]) for i in visual_only_meshes(m))
            for m in (env.unwrapped.backend.env.sim.model._model for env in envs)
        ]
        assert faces[1] * 4 < faces[0]
        identity = evaluation_identity(envs[1], "IVLR-LiberoLong-v0", RandomPolicy(), EvalConfig())
        assert identity["env_kwargs"]["low_poly_meshes"] is True  # never resumes into official frames
    finally:
        for env in envs:
            env.close()


def test_a_model_trained_on_decimated_frames_is_evaluated_on_them():
    """The checkpoint's env hint (what `ivlr-gym eval --checkpoint` makes by default) asks for
    the meshes the demos' frames were drawn with, only when every demo was drawn so."""
    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.data import Episode
    from ivlr_gym.training.loop import env_hint

    def episodes(*low):
        z = np.zeros((3, 7), np.float32)
        env = "IVLR-LiberoLong-v0"
        return [Episode(f"d{i}", "x", z, z, "upright", env, 64, low_poly_meshes=v) for i, v in enumerate(low)]

    cfg = TrainConfig()
    assert env_hint(cfg, episodes(True, True))["kwargs"] == {"image_size": 64, "image_convention": "upright",
                                                            "low_poly_meshes": True}  # fmt: skip
    assert "low_poly_meshes" not in env_hint(cfg, episodes(True, False))["kwargs"]
