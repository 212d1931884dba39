"""SimplerEnv-WidowX: the asset and stage errors, the adapter's conversion logic, and the three
flat-table twins end to end on the assets in ``../shared/assets/maniskill`` (beside the
repository; or ``$MS_ASSET_DIR``) with the stand-in stage, driven by the scripted expert."""

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ivlr_gym
from ivlr_gym import MissingAssetsError
from ivlr_gym.envs import simpler

pytestmark = pytest.mark.maniskill

FLAT_TABLE_TASKS = ("Carrot", "Spoon", "Stack")
IMAGE = 32


def _shared_assets() -> tuple[Path | None, str]:
    """The asset folder the end-to-end tests use, or None and why there is none."""
    candidates = []
    if os.environ.get("MS_ASSET_DIR"):
        candidates.append(Path(os.environ["MS_ASSET_DIR"]))
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "maniskill")
    for folder in candidates:
        if all(p.is_dir() for p in simpler.asset_paths(folder).values()):
            return folder, ""
    return None, f"no SimplerEnv-WidowX assets in {' or '.join(map(str, candidates))} (robot + Bridge objects)"


ASSETS, NO_ASSETS = _shared_assets()
needs_assets = pytest.mark.skipif(ASSETS is None, reason=NO_ASSETS)


def _listing(folder: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(folder)), p.stat().st_size if p.is_file() else -1) for p in folder.rglob("*"))


def _fake_assets(root: Path) -> Path:
    """An asset folder with the robot and the Bridge objects but no stage meshes."""
    for uid, path in simpler.asset_paths(root).items():
        path.mkdir(parents=True)
        (path / "model.obj").write_bytes(b"x")
    return root


# ---- no simulator needed ---------------------------------------------------------------------
def test_missing_assets_error_names_fetch_command_and_removes_empty_folder(tmp_path):
    scenes = tmp_path / "tasks" / "bridge_v2_real2sim_dataset"
    scenes.mkdir(parents=True)  # what a failed download leaves behind
    robot = tmp_path / "robots" / "widowx"
    with pytest.raises(MissingAssetsError) as err:
        simpler.check_assets({"bridge_v2_real2sim": scenes, "widowx250s": robot})
    message = str(err.value)
    assert "python -m mani_skill.utils.download_asset bridge_v2_real2sim -y" in message
    assert "widowx250s" in message and str(robot) in message
    assert not scenes.exists()


def test_present_assets_pass(tmp_path):
    paths = {}
    for uid in simpler.ASSET_IDS:
        paths[uid] = tmp_path / uid
        paths[uid].mkdir()
        (paths[uid] / "model.glb").write_bytes(b"x")
    simpler.check_assets(paths)  # raises nothing
    for path in paths.values():  # and removes nothing
        assert path.is_dir() and (path / "model.glb").read_bytes() == b"x"


def test_missing_stage_without_opt_in_names_both_ways(tmp_path):
    root = _fake_assets(tmp_path)
    with pytest.raises(MissingAssetsError) as err:
        gym.make("IVLR-SimplerWidowX-Carrot-v0", asset_dir=root)
    message = str(err.value)
    assert "stages/bridge_table_1_v1.glb" in message
    assert "download_asset bridge_v2_real2sim" in message  # the official assets
    assert "stage='stand-in'" in message  # the opt-in
    assert all(p.is_dir() for p in simpler.asset_paths(root).values())


def test_sink_task_has_no_stand_in(tmp_path):
    with pytest.raises(MissingAssetsError, match="bridge_table_1_v2.glb.*no stand-in"):
        gym.make("IVLR-SimplerWidowX-Eggplant-v0", stage="stand-in", asset_dir=_fake_assets(tmp_path))
    with pytest.raises(ValueError, match="stand-in"):
        gym.make("IVLR-SimplerWidowX-Carrot-v0", stage="flat", asset_dir=tmp_path)


def test_panda_only_option_is_named():
    with pytest.raises(ValueError, match="low_poly_housing is a ManiSkill Panda option"):
        gym.make("IVLR-SimplerWidowX-Carrot-v0", low_poly_housing=True)


def test_asset_folder_comes_from_the_kwarg_then_ms_asset_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "env"))
    assert simpler.asset_root() == tmp_path / "env"
    assert simpler.asset_root(tmp_path / "kw") == tmp_path / "kw"
    assert simpler.asset_paths(tmp_path)["widowx250s"] == tmp_path / "data" / "robots" / "widowx"


@pytest.mark.skipif(all(p.exists() for p in simpler.asset_paths().values()), reason="assets present")
def test_gym_make_without_assets_raises_before_prompting():
    with pytest.raises(MissingAssetsError, match="download_asset"):
        gym.make("IVLR-SimplerWidowX-Carrot-v0")
    for path in simpler.asset_paths().values():
        assert not (path.is_dir() and not any(path.iterdir()))


def test_action_conversion_to_bridge_units():
    out = simpler.harness_to_bridge_action(np.array([1, -1, 0.5, 0, 0, -1, 1], np.float32))
    np.testing.assert_allclose(out[:3], [0.05, -0.05, 0.025])
    np.testing.assert_allclose(out[3:6], [0.0, 0.0, -0.25], atol=1e-7)  # one axis: Euler == axis-angle
    assert out[6] == -1.0  # harness close (+1) → Bridge close (−1)
    assert simpler.harness_to_bridge_action(np.r_[np.zeros(6), -1.0])[6] == 1.0


def test_bridge_metrics_read_success_and_grasp():
    import torch

    info = {
        "success": torch.tensor([False]),
        "is_src_obj_grasped": torch.tensor([True]),
        "consecutive_grasp": torch.tensor([False]),
    }
    assert simpler.bridge_metrics(info) == (False, True)
    info = {"success": torch.tensor([True]), "is_src_obj_grasped": torch.tensor([False])}
    assert simpler.bridge_metrics(info) == (True, False)


def test_protocol_table():
    assert {k: v[2] for k, v in simpler.SIMPLER_TASKS.items()} == {
        "Spoon": 60,
        "Carrot": 60,
        "Stack": 60,
        "Eggplant": 120,
    }
    assert all(f"IVLR-SimplerWidowX-{t}-v0" in ivlr_gym.ENV_IDS for t in simpler.SIMPLER_TASKS)


def test_state_is_the_end_effector_in_the_robot_base_frame():
    """What SimplerEnv's policies read: a robot base 1 m along x and turned 90° about z sees a
    TCP at world (1, 1, 0.5), unrotated, at (1, 0, 0.5) turned −90° about z."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    from ivlr_gym.envs.maniskill import pose_in_frame

    half = np.sqrt(0.5)
    base = Pose.create_from_pq(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[half, 0.0, 0.0, half]]))
    tcp = Pose.create_from_pq(torch.tensor([[1.0, 1.0, 0.5]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    p, q = pose_in_frame(tcp, base)
    np.testing.assert_allclose(p, [1.0, 0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(np.abs(q), [half, 0.0, 0.0, half], atol=1e-6)
    assert q[0] * q[3] < 0  # −90°, not +90°


# ---- the twins, end to end on the shared assets ----------------------------------------------
@pytest.fixture(scope="module", params=FLAT_TABLE_TASKS)
def twin(request):
    before = _listing(ASSETS)
    env = gym.make(f"IVLR-SimplerWidowX-{request.param}-v0", stage="stand-in", asset_dir=ASSETS, image_size=IMAGE)
    yield request.param, env
    env.close()
    assert _listing(ASSETS) == before  # the asset folder is only read


def _expert_episode(env, episode: int, after_success=None):
    """Roll the expert out; per step: success_now and the source's xy distance to the target.
    ``after_success(adapter, privileged_state)`` runs once, on the first successful step after
    the expert let go and retreated."""
    from policies.simpler_expert import SimplerExpert

    u = env.unwrapped
    obs, info = env.reset(options={"episode": episode})
    expert = SimplerExpert()
    expert.bind(env)
    expert.reset()
    u.request_images(False)
    trail, done = [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        done = terminated or truncated
        s = u.privileged_state()
        gap = np.linalg.norm(s["objects"][s["source"]]["pos"][:2] - s["objects"][s["target"]]["pos"][:2])
        trail.append((info["success_now"], float(gap)))
        if after_success is not None and info["success_now"] and expert.log.last_phase == "retreat":
            after_success(u, s)
            after_success = None
    return info, trail


@needs_assets
def test_twin_builds_resets_steps_and_follows_the_contract(twin):
    task, env = twin
    u = env.unwrapped
    assert u.stage == "stand-in" and u.suite == f"SimplerWidowX-{task} [{simpler.STAND_IN_NOTE}]"
    obs, info = env.reset(options={"episode": 3})
    assert set(obs) == {"image", "state", "instruction"} and obs["image"].shape == (IMAGE, IMAGE, 3)
    assert ivlr_gym.decode_text(obs["instruction"]) == simpler.SIMPLER_TASKS[task][1]
    assert info["episode"] == 3 and info["grasp"] is False and u.max_episode_steps == 60
    z0 = obs["state"][2]
    obs, _, terminated, truncated, info = env.step(np.array([0, 0, 1, 0, 0, 0, -1], np.float32))
    assert obs["state"][2] > z0 + 0.01  # +z raises the hand (robot-base frame)
    assert not terminated and not truncated and info["success"] is False
    check_env(u, skip_render_check=True)


@needs_assets
def test_expert_succeeds_and_success_waits_for_the_object(twin):
    task, env = twin
    info, trail = _expert_episode(env, episode=5)
    assert info["success"] and info["success_now"] and info["grasp"], (task, info)
    first = next(i for i, (now, _) in enumerate(trail) if now)
    assert first > 5  # not at the start: the object had to be carried there
    assert not any(now for now, _ in trail[:first])
    assert trail[0][1] > 0.05 and trail[first][1] < 0.08  # far from the target until it got there


@needs_assets
def test_knocked_off_after_success_fails_under_the_final_step_rule(twin):
    task, env = twin

    def knock_off(u, s):  # the object leaves its target after the episode succeeded
        src = s["objects"][s["source"]]["pos"]
        u.set_object_pose(s["source"], src + np.array([0.0, -0.15, 0.0]))

    info, trail = _expert_episode(env, episode=0, after_success=knock_off)
    assert info["success_once"] and not info["success"] and not trail[-1][0], (task, info)
    assert info["elapsed_steps"] == 60  # the "end" rule runs the whole budget


@needs_assets
def test_evaluate_marks_the_stand_in_stage(twin):
    from policies.simpler_expert import SimplerExpert

    task, env = twin
    result = ivlr_gym.evaluate(SimplerExpert(), env, episodes=1, progress=False)
    (record,) = result.records
    assert record.success and record.success_rule == "end" and record.grasp
    assert simpler.STAND_IN_NOTE in record.suite and simpler.STAND_IN_NOTE in result.table()


@needs_assets
def test_image_is_upright_and_shows_the_real_overlay(twin):
    from PIL import Image

    from ivlr_gym.trace import resize_image

    task, env = twin
    obs, _ = env.reset(options={"episode": 0})
    overlay_path = simpler.asset_paths(ASSETS)["bridge_v2_real2sim"] / "real_inpainting" / "bridge_real_eval_1.png"
    overlay = resize_image(np.asarray(Image.open(overlay_path).convert("RGB")), (IMAGE, IMAGE)).astype(float)
    corner = np.s_[: IMAGE // 6, : IMAGE // 6]  # the wall top left: nothing of the scene is drawn there
    image = obs["image"].astype(float)
    assert np.abs(image[corner] - overlay[corner]).mean() < 8
    assert np.abs(image[::-1, ::-1][corner] - overlay[corner]).mean() > 30  # a flipped frame shows the table there
