"""LIBERO episodes against the official evaluation loop run on raw LIBERO (OpenVLA's and openpi's
``run_libero_eval``): ``OffScreenRenderEnv`` with hard resets, ``env.seed(0)`` once, then per
episode ``reset()`` + ``set_init_state(init_states[k])`` + 10 dummy steps before the policy acts.

LIBERO-10 task 3 has two placed fixtures (cabinet, wine rack) and an open/close sampler, the
case where the official loop's placements depend on the episode index."""

import os

import numpy as np
import pytest

from ivlr_gym.envs.libero import NOOP_ACTION, SETTLE_STEPS, LiberoEnv, _benchmark

pytestmark = pytest.mark.libero

TASK = 3
EPISODES = 3
SIZE = 64


def _fixture_xpos(inner) -> dict[str, np.ndarray]:
    return {n: np.array(inner.sim.data.body_xpos[inner.obj_body_id[n]]) for n in inner.fixtures_dict}


@pytest.fixture(scope="module")
def official():
    """Per episode of the raw official loop: fixture positions, model body poses, the state after
    set_init_state, and the state and policy-facing frames after the 10 dummy steps."""
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    bench = _benchmark("libero_10")
    task = bench.get_task(TASK)
    init_states = bench.get_task_init_states(TASK)
    env = OffScreenRenderEnv(
        bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        camera_heights=SIZE,
        camera_widths=SIZE,
    )
    env.seed(0)
    records = []
    for k in range(EPISODES):
        env.reset()
        env.set_init_state(init_states[k])
        model = env.env.sim.model
        rec = {
            "fixtures": _fixture_xpos(env.env),
            "body_pos": model.body_pos.copy(),
            "body_quat": model.body_quat.copy(),
            "init_sim_state": env.get_sim_state().copy(),
        }
        for _ in range(SETTLE_STEPS):
            obs, _, _, _ = env.step(NOOP_ACTION.tolist())
        rec["sim_state"] = env.get_sim_state().copy()
        # OpenVLA's get_libero_image / openpi's main.py: both frames rotated 180°
        rec["image"] = obs["agentview_image"][::-1, ::-1].copy()
        rec["wrist_image"] = obs["robot0_eye_in_hand_image"][::-1, ::-1].copy()
        records.append(rec)
    env.close()  # before ours is built: closing one LIBERO env breaks another's EGL rendering
    return records


def _assert_same_episode(env: LiberoEnv, obs, rec) -> None:
    inner = env.backend.env
    for name, pos in rec["fixtures"].items():
        np.testing.assert_allclose(_fixture_xpos(inner)[name], pos, rtol=0, atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(inner.sim.model.body_pos, rec["body_pos"])
    np.testing.assert_array_equal(inner.sim.model.body_quat, rec["body_quat"])
    np.testing.assert_array_equal(env.backend.get_sim_state(), rec["sim_state"])
    np.testing.assert_array_equal(obs["image"], rec["image"])
    np.testing.assert_array_equal(obs["wrist_image"], rec["wrist_image"])


def test_official_fixtures_move_between_episodes(official):
    moved = max(
        np.abs(official[k]["fixtures"][n] - official[0]["fixtures"][n]).max()
        for k in range(1, EPISODES)
        for n in official[0]["fixtures"]
    )
    assert moved > 0.005  # ≈ 1.8 cm: the case this module guards


def test_episodes_out_of_order_match_the_official_loop(official):
    def global_rng() -> tuple:
        state = np.random.get_state()
        return state[1].tobytes(), state[2]

    env = LiberoEnv("long", task_id=TASK, image_size=SIZE, image_convention="openvla")
    try:
        # a fresh worker whose first episode is 2, then an earlier one (shard-style order)
        for k in (2, 0):
            obs, _ = env.reset(seed=0, options={"episode": k})
            _assert_same_episode(env, obs, official[k])
        # other code drawing from (or reseeding) the global RNG between episodes changes nothing,
        # and resets (a task load included) leave the global RNG as they found it
        np.random.seed(123)
        np.random.uniform(size=17)
        outside = global_rng()
        obs, _ = env.reset(seed=7, options={"episode": 1})
        _assert_same_episode(env, obs, official[1])
        assert global_rng() == outside
        # without settle steps the episode starts at the official state right after set_init_state
        env.settle_steps = 0
        env.reset(seed=0, options={"episode": 2})
        np.testing.assert_array_equal(env.backend.get_sim_state(), official[2]["init_sim_state"])
        np.testing.assert_array_equal(env.backend.env.sim.model.body_pos, official[2]["body_pos"])
    finally:
        env.close()


def test_seeded_fixtures_follow_the_seed_not_the_history():
    env = LiberoEnv("long", task_id=TASK, image_size=SIZE, fixtures="seeded")
    try:
        np.random.seed(5)
        outside = np.random.get_state()[1].copy()
        env.reset(seed=1, options={"episode": 0})  # loads the task: LIBERO's constructor draws too
        assert np.array_equal(np.random.get_state()[1], outside)
        first = _fixture_xpos(env.backend.env)
        env.reset(seed=2, options={"episode": 0})
        other = _fixture_xpos(env.backend.env)
        env.reset(seed=1, options={"episode": 1})
        again = _fixture_xpos(env.backend.env)
    finally:
        env.close()
    assert any(np.abs(first[n] - other[n]).max() > 1e-4 for n in first)
    for n in first:
        np.testing.assert_array_equal(first[n], again[n])
    with pytest.raises(ValueError, match="fixtures="):
        LiberoEnv("long", task_id=TASK, fixtures="fixed")
