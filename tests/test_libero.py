"""LIBERO-Long on the real simulator: protocol, rendering, success detection, check_env."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ivlr_gym
from ivlr_gym.envs.libero import IMAGE_CONVENTIONS, SETTLE_STEPS

pytestmark = pytest.mark.libero

CONTROL_DT = 0.05  # LIBERO runs OSC at 20 Hz


def test_reset_applies_official_init_state_then_settles(libero_long_env):
    base = libero_long_env.unwrapped
    obs, info = libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 3})
    assert info["episode"] == 3 and info["elapsed_steps"] == 0 and not info["success"]
    init = base._init_states[3]
    state = base.backend.get_sim_state()
    # flattened MuJoCo state = [time, qpos, qvel]; settle steps advance time only by 10 control steps
    assert state[0] == pytest.approx(init[0] + SETTLE_STEPS * CONTROL_DT)
    nq = base.backend.env.sim.model.nq
    assert not np.allclose(init[1 : 1 + nq], base._init_states[4][1 : 1 + nq])  # episodes differ
    base.settle_steps = 0
    try:  # without settling, the simulator state is exactly the official init state
        libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 3})
        np.testing.assert_allclose(base.backend.get_sim_state(), init, atol=1e-4)
    finally:
        base.settle_steps = SETTLE_STEPS
    assert ivlr_gym.decode_text(obs["instruction"]) == base.instruction
    assert base.instruction == "put both the alphabet soup and the tomato sauce in the basket"


def test_same_episode_resets_identically(libero_long_env):
    base = libero_long_env.unwrapped
    o1, _ = libero_long_env.reset(seed=5, options={"task_id": 0, "episode": 1})
    s1 = base.backend.get_sim_state()
    libero_long_env.step(np.ones(7, np.float32) * 0.3)
    o2, _ = libero_long_env.reset(seed=5, options={"task_id": 0, "episode": 1})
    np.testing.assert_array_equal(s1, base.backend.get_sim_state())
    np.testing.assert_array_equal(o1["image"], o2["image"])


def test_sampled_starts_follow_the_seed_and_differ_from_the_official_ones(libero_long_env):
    base = libero_long_env.unwrapped
    libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    official = np.concatenate(list(base.movable_objects().values()))
    saved = base.init_states, base.fixtures
    base.init_states, base.fixtures = "sampled", "seeded"
    try:

        def objects(seed: int) -> np.ndarray:
            libero_long_env.reset(seed=seed, options={"task_id": 0, "episode": 0})
            return np.concatenate(list(base.movable_objects().values()))

        a, b, again = objects(11), objects(12), objects(11)
    finally:
        base.init_states, base.fixtures = saved
    np.testing.assert_array_equal(a, again)
    assert np.abs(a - b).max() > 0.01 and np.abs(a - official).max() > 0.01
    assert np.abs(a.reshape(-1, 3)[:, 2] - official.reshape(-1, 3)[:, 2]).max() < 0.02  # on the table


def test_init_state_modes_are_checked():
    from ivlr_gym.envs.libero import LiberoEnv

    with pytest.raises(ValueError, match="init_states='nope'"):
        LiberoEnv(init_states="nope")
    with pytest.raises(ValueError, match="fixtures='seeded'"):
        LiberoEnv(init_states="sampled", fixtures="official")


def test_sampled_demo_ids_and_reset_options():
    from ivlr_gym.data.collect.collect_libero import _reset_options, libero_demo_id
    from ivlr_gym.data.io.demo import Demo

    assert libero_demo_id(0, 3) == "task0_init3" and libero_demo_id(0, 3, sampled_seed=1) == "task0_seed1_3"
    demo = Demo(demo_id="d", actions=np.zeros((1, 7), np.float32), obs={})
    demo.metadata = {"task_id": 2, "init_state": 3}
    assert _reset_options(demo) == {"options": {"task_id": 2, "episode": 3}}
    demo.metadata.update(init_states="sampled", episode_seed=77)
    assert _reset_options(demo) == {"options": {"task_id": 2, "episode": 3}, "seed": 77}


def test_obs_contract_and_render_on_demand(libero_long_env):
    base = libero_long_env.unwrapped
    obs, info = libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    assert libero_long_env.observation_space.contains(obs)
    assert obs["image"].shape == (128, 128, 3) and obs["wrist_image"].shape == (128, 128, 3)
    assert obs["image"].std() > 10 and info["images_rendered"]
    base.request_images(False)
    obs, _, _, _, info = libero_long_env.step(np.zeros(7, np.float32))
    assert not info["images_rendered"] and obs["image"].max() == 0
    base.request_images(True)
    obs, _, _, _, info = libero_long_env.step(np.zeros(7, np.float32))
    assert info["images_rendered"] and obs["image"].std() > 10


def test_image_conventions_relate_by_flips(libero_long_env):
    base = libero_long_env.unwrapped
    libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    upright = base._render()["image"]
    try:
        base.image_convention = "openvla"
        rotated = base._render()["image"]
        base.image_convention = "raw"
        raw = base._render()["image"]
    finally:
        base.image_convention = "upright"
    np.testing.assert_array_equal(rotated, upright[:, ::-1])
    np.testing.assert_array_equal(raw, upright[::-1])


def _project(base, world, camera: str = "agentview") -> np.ndarray:
    """(row from the top, column from the left) where a world point appears in a photo taken by
    a MuJoCo camera: it looks along its −z axis, +y up and +x right, vertical field of view fovy."""
    sim = base.backend.env.sim
    cam = sim.model.camera_name2id(camera)
    x, y, z = sim.data.cam_xmat[cam].reshape(3, 3).T @ (np.asarray(world) - sim.data.cam_xpos[cam])
    h, w = base.image_size
    focal = 0.5 * h / np.tan(np.deg2rad(sim.model.cam_fovy[cam]) / 2)
    return np.array([h / 2 - focal * y / -z, w / 2 + focal * x / -z])


def test_image_conventions_against_camera_projection(libero_long_env):
    """An object moved to a known point shows up where the camera's projection puts it: upright
    like a photo, flipped top-bottom in ``raw`` (MuJoCo's rows), mirrored left-right in
    ``openvla`` (MuJoCo's rows rotated 180°)."""
    base = libero_long_env.unwrapped
    libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    target = [0.05, 0.18, 0.475]  # on the table, near the basket
    h, w = base.image_size
    row, col = _project(base, target)
    assert row > 0.6 * h and col > 0.6 * w  # lower right: any wrong flip puts it ≥ 25 px away
    expected = {"upright": (row, col), "raw": (h - 1 - row, col), "openvla": (row, w - 1 - col)}
    frames = {}
    try:
        for where in ("there", "away"):
            base.set_object_pose("alphabet_soup_1", target if where == "there" else [3.0, 3.0, -3.0])
            for convention in IMAGE_CONVENTIONS:
                base.image_convention = convention
                frames[where, convention] = base._render()["image"].astype(int)
    finally:
        base.image_convention = "upright"
    for convention in IMAGE_CONVENTIONS:
        can = np.abs(frames["there", convention] - frames["away", convention]).max(-1) > 40
        assert can.sum() > 50, convention
        np.testing.assert_allclose(np.argwhere(can).mean(0), expected[convention], atol=4, err_msg=convention)


def test_success_detected_when_goal_objects_are_in_basket(libero_long_env):
    base = libero_long_env.unwrapped
    libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    noop = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)
    _, _, terminated, _, info = libero_long_env.step(noop)
    assert not terminated and not info["success"]
    goal = base.goal_predicates()
    assert [g for g, _ in goal] == [
        ["in", "alphabet_soup_1", "basket_1_contain_region"],
        ["in", "tomato_sauce_1", "basket_1_contain_region"],
    ]
    basket = base.privileged_state()["objects"]["basket_1"]["pos"]
    base.set_object_pose("alphabet_soup_1", basket + [0, 0, 0.05])
    _, _, terminated, _, info = libero_long_env.step(noop)
    assert not terminated and [t for _, t in base.goal_predicates()] == [True, False]
    base.set_object_pose("tomato_sauce_1", basket + [0.0, 0.03, 0.05])
    _, reward, terminated, truncated, info = libero_long_env.step(noop)
    assert terminated and info["success"] and reward == 1.0 and not truncated


def test_perturb_eef_moves_about_two_cm(libero_long_env):
    base = libero_long_env.unwrapped
    libero_long_env.reset(seed=0, options={"task_id": 0, "episode": 0})
    moved = base.perturb_eef([0.02, 0.0, 0.0])
    assert moved[0] == pytest.approx(0.02, abs=0.006) and abs(moved[1]) < 0.006
    assert base._elapsed == 0  # perturbation steps do not count against the budget


def test_budget_and_check_env(libero_long_env):
    base = libero_long_env.unwrapped
    assert base.max_episode_steps == 520 and base.num_tasks == 10
    check_env(base, skip_render_check=True)
