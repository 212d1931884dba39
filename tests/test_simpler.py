"""SimplerEnv-WidowX: the missing-asset error path and the adapter's conversion logic
(the Bridge assets cannot be downloaded on this machine)."""

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym
from ivlr_gym import MissingAssetsError
from ivlr_gym.envs import simpler

pytestmark = pytest.mark.maniskill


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
    simpler.check_assets(paths)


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

    info = {"success": torch.tensor([False]), "is_src_obj_grasped": torch.tensor([True]), "consecutive_grasp": torch.tensor([False])}
    assert simpler.bridge_metrics(info) == (False, True)
    info = {"success": torch.tensor([True]), "is_src_obj_grasped": torch.tensor([False])}
    assert simpler.bridge_metrics(info) == (True, False)


def test_protocol_table():
    assert {k: v[2] for k, v in simpler.SIMPLER_TASKS.items()} == {"Spoon": 60, "Carrot": 60, "Stack": 60, "Eggplant": 120}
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
