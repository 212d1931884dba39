"""ManiSkill3 adapter on the real simulator (CPU PhysX, lavapipe Vulkan)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ivlr_gym
from ivlr_gym.envs.maniskill import harness_to_backend_action, to_numpy

pytestmark = pytest.mark.maniskill


def test_obs_contract_and_check_env(stackcube_env):
    obs, info = stackcube_env.reset(seed=0)
    assert stackcube_env.observation_space.contains(obs)
    assert set(obs) == {"image", "state", "instruction"}  # wrist=False: one camera
    assert obs["image"].std() > 5 and info["images_rendered"]
    assert ivlr_gym.decode_text(obs["instruction"]).startswith("pick up the red cube")
    assert info["grasp"] is False and stackcube_env.unwrapped.max_episode_steps == 200
    check_env(stackcube_env.unwrapped, skip_render_check=True)


def test_state_matches_backend_tcp(stackcube_env):
    obs, _ = stackcube_env.reset(seed=1)
    tcp = to_numpy(stackcube_env.unwrapped.backend.agent.tcp.pose.p)
    np.testing.assert_allclose(obs["state"][:3], tcp, atol=1e-5)


def test_gripper_sign_convention(stackcube_env):
    """Harness +1 closes the gripper (ManiSkill's normalised gripper action is the opposite)."""
    stackcube_env.reset(seed=0)
    assert harness_to_backend_action(np.r_[np.zeros(6), 1.0])[6] == -1.0
    for _ in range(10):
        obs, *_ = stackcube_env.step(np.r_[np.zeros(6), 1.0].astype(np.float32))
    closed = obs["state"][6:]
    for _ in range(10):
        obs, *_ = stackcube_env.step(np.r_[np.zeros(6), -1.0].astype(np.float32))
    assert closed.sum() < 0.02 < obs["state"][6:].sum()


def test_position_action_moves_tcp_along_axis(stackcube_env):
    obs, _ = stackcube_env.reset(seed=0)
    start = obs["state"][:3].copy()
    for _ in range(5):
        obs, *_ = stackcube_env.step(np.array([0, 0, 0.5, 0, 0, 0, -1], np.float32))
    delta = obs["state"][:3] - start
    assert delta[2] > 0.05 and np.abs(delta[:2]).max() < 0.02


def test_render_on_demand(stackcube_env):
    base = stackcube_env.unwrapped
    stackcube_env.reset(seed=0)
    base.request_images(False)
    obs, _, _, _, info = stackcube_env.step(np.zeros(7, np.float32))
    assert obs["image"].max() == 0 and not info["images_rendered"]
    base.request_images(True)
    obs, _, _, _, info = stackcube_env.step(np.zeros(7, np.float32))
    assert obs["image"].std() > 5 and info["images_rendered"]


def test_privileged_state_and_perturbation(stackcube_env):
    base = stackcube_env.unwrapped
    stackcube_env.reset(seed=0)
    state = base.privileged_state()
    assert {"cubeA", "cubeB"} <= set(state["objects"])
    assert set(state["evaluate"]) >= {"is_cubeA_grasped", "success"} and not state["success"]
    moved = base.perturb_eef([0.0, 0.02, 0.0])
    assert moved[1] == pytest.approx(0.02, abs=0.005)
    with pytest.raises(ValueError, match="3 finite numbers"):
        base.perturb_eef([0.0, np.nan, 0.0])


def test_same_seed_same_scene(stackcube_env):
    base = stackcube_env.unwrapped
    stackcube_env.reset(seed=7)
    a = base.privileged_state()["objects"]["cubeA"]["pos"]
    stackcube_env.reset(seed=8)
    stackcube_env.reset(seed=7)
    np.testing.assert_array_equal(a, base.privileged_state()["objects"]["cubeA"]["pos"])


def test_rotation_action_turns_hand_about_commanded_axis(stackcube_env):
    """+z axis-angle in the harness turns the TCP positively about the base z axis
    (ManiSkill's controller itself reads Euler angles with a flipped sign)."""
    from scipy.spatial.transform import Rotation

    base = stackcube_env.unwrapped
    stackcube_env.reset(seed=0)

    def tcp_rot():
        q = to_numpy(base.backend.agent.tcp.pose.q)
        return Rotation.from_quat(q[[1, 2, 3, 0]])

    before = tcp_rot()
    for _ in range(4):
        stackcube_env.step(np.array([0, 0, 0, 0, 0, 0.5, -1], np.float32))
    turn = (tcp_rot() * before.inv()).as_rotvec()
    assert turn[2] > 0.04 and np.abs(turn[:2]).max() < 0.3 * turn[2]  # PD lag: ~40 % of 0.2 rad


def test_episode_depends_on_its_seed_alone(stackcube_env):
    """Same seed + actions → same trajectory, whatever ran before (PhysX caches are rebuilt),
    over rebuilds with and without ManiSkill's forced garbage collection."""
    base = stackcube_env.unwrapped
    base.FULL_GC_EVERY = 2  # an instance attribute: this env only
    rebuilds = base._rebuilds
    actions = np.random.default_rng(3).uniform(-0.5, 0.5, (25, 7)).astype(np.float32)

    def rollout(seed):
        stackcube_env.reset(seed=seed)
        base.request_images(False)
        for a in actions:
            stackcube_env.step(a)
        return base.privileged_state()["objects"]["cubeA"]["pos"], base.privileged_state()["tcp_pos"]

    first = rollout(11)
    rollout(12)
    rollout(13)
    again = rollout(11)
    del base.FULL_GC_EVERY
    assert base._rebuilds - rebuilds == 4
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])


def test_a_task_without_a_known_instruction_needs_one():
    from ivlr_gym.envs.maniskill import ManiSkillEnv

    with pytest.raises(ValueError, match="no instruction known for ManiSkill task 'PushT-v1'; pass instruction="):
        ManiSkillEnv("PushT-v1")


def _make_and_reset(queue):
    try:
        env = gym.make("IVLR-ManiSkill-PushCube-v0", image_size=32, wrist=False)
        env.reset(seed=0)
        queue.put("ok")
    except Exception as exc:  # noqa: BLE001  (reported to the parent)
        queue.put(f"{type(exc).__name__}: {exc}")


ASYNC_SCRIPT = """
import gymnasium as gym, numpy as np, ivlr_gym
envs = gym.make_vec("IVLR-ManiSkill-PushCube-v0", num_envs=2, vectorization_mode="async", image_size=32, wrist=False)
obs, info = envs.reset(seed=[0, 1])
assert obs["image"].shape == (2, 32, 32, 3) and obs["state"].shape == (2, 8)
obs, *_ = envs.step(np.zeros((2, 7), np.float32))
envs.close()
print("ok", obs["image"].std() > 1)
"""


def test_async_vector_env_works_with_the_default_fork_context():
    """The parent only reads spaces (the simulator starts on first use), so workers forked from
    it can create their own. A fresh interpreter: this test process has run SAPIEN already."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", ASYNC_SCRIPT], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0 and out.stdout.split()[-2:] == ["ok", "True"], out.stderr[-2000:]


def test_a_fork_of_a_process_that_ran_sapien_fails_fast_naming_spawn(stackcube_env):
    import multiprocessing as mp
    import time

    stackcube_env.reset(seed=0)  # this process has a SAPIEN scene now
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_make_and_reset, args=(queue,))
    start = time.perf_counter()
    child.start()
    try:
        message = queue.get(timeout=60)
    finally:
        child.kill()
    assert "forked from one that had already created a ManiSkill" in message and "'spawn'" in message
    assert time.perf_counter() - start < 30
