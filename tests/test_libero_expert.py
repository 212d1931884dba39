"""The LIBERO scripted expert and LIBERO demo collection, on the real simulator (plus unit tests
of the grasp geometry on synthetic point clouds)."""

import json

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ivlr_gym
from ivlr_gym.data.collect.collect_libero import (
    NOISE_HOLD,
    ActionNoise,
    collect_libero,
    libero_demo_id,
    record_episode,
    render_states,
    replay_libero,
)
from ivlr_gym.data.io.demo import read_demos, write_demos
from policies.libero_expert import (
    ArticulationGoal,
    Box,
    Grasp,
    LiberoExpert,
    PlaceGoal,
    TurnOnGoal,
    grasp_candidates,
    hand_penetration,
    handle_grasp,
    parse_goals,
    wrap_yaw,
)


# ---- geometry (no simulator) ------------------------------------------------------------------
def _box_cloud(size, yaw=0.0, centre=(0.0, 0.0, 0.0)):
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (0, 1)], float) * [0.5, 0.5, 1.0]
    return Rotation.from_euler("z", yaw).apply(corners * size) + centre


def test_parse_goals_opens_first_closes_last_and_reports_the_rest():
    goals, rest = parse_goals(
        [
            ["Close", "white_cabinet_1_bottom_region"],
            ["On", "a_1", "plate_1"],
            ["Turnon", "flat_stove_1"],
            ["In", "b_1", "basket_1_contain_region"],
            ["Open", "microwave_1"],
            ["Upright", "a_1"],
        ]
    )
    assert goals == [
        ArticulationGoal("open", "microwave_1"),
        PlaceGoal("on", "a_1", "plate_1"),
        TurnOnGoal("flat_stove_1"),
        PlaceGoal("in", "b_1", "basket_1_contain_region"),
        ArticulationGoal("close", "white_cabinet_1_bottom_region"),
    ]
    assert rest == [["Upright", "a_1"]]


def test_handle_grasp_pinches_across_a_mugs_handle():
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    body = np.concatenate(
        [np.stack([0.05 * np.cos(ang), 0.05 * np.sin(ang), np.full_like(ang, z)], 1) for z in (0.0, 0.1)]
    )
    handle = np.array([[x, y, z] for x in (-0.006, 0.006) for y in (-0.05, -0.075) for z in (0.02, 0.085)])
    assert handle_grasp(body) is None  # a plain cylinder has no handle
    grasp, out = handle_grasp(np.concatenate([body, handle]) + [0.3, 0.1, 0.0])
    np.testing.assert_allclose(out, [0.0, -1.0], atol=0.05)  # the handle points -y
    assert grasp.kind == "handle" and grasp.pos[1] < 0.1 - 0.05
    closing = np.array([-np.sin(grasp.yaw), np.cos(grasp.yaw)])
    assert abs(closing[0]) == pytest.approx(1.0, abs=1e-6)  # fingers close across the handle (along x)
    assert grasp.pos[2] == pytest.approx(0.085 - 0.012)


def test_wrap_yaw_uses_the_finger_symmetry_and_stays_in_range():
    assert wrap_yaw(np.pi, 0.0) == pytest.approx(0.0)
    assert wrap_yaw(-np.pi / 2 + 0.05, 1.4) == pytest.approx(np.pi / 2 + 0.05)
    for y in np.linspace(-4, 4, 33):
        assert abs(wrap_yaw(y, 0.0)) <= np.pi / 2 + 0.3 + 1e-9


@pytest.mark.parametrize("yaw", [0.0, np.deg2rad(30), np.deg2rad(-60)])
def test_narrow_box_is_grasped_across_its_narrow_side(yaw):
    cloud = _box_cloud([0.08, 0.04, 0.02], yaw, centre=(0.1, -0.2, 0.0))
    g = grasp_candidates(cloud, table_z=0.0)[0]
    assert g.kind == "centre"
    np.testing.assert_allclose(g.pos[:2], [0.1, -0.2], atol=1e-6)
    closing = np.array([-np.sin(g.yaw), np.cos(g.yaw)])  # yaw 0: fingers close along world y
    narrow = Rotation.from_euler("z", yaw).apply([0.0, 1.0, 0.0])[:2]
    assert abs(closing @ narrow) == pytest.approx(1.0, abs=0.01)
    assert 0.012 <= g.pos[2] <= 0.02  # inside the object, fingertips above the table


def test_wide_ring_is_grasped_on_the_rim_nearest_the_robot():
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ring = np.concatenate(
        [np.stack([0.055 * np.cos(ang), 0.055 * np.sin(ang), np.full_like(ang, z)], 1) for z in (0.0, 0.05)]
    )
    g = grasp_candidates(ring, robot_xy=np.array([-0.6, 0.0]), table_z=0.0)[0]
    assert g.kind == "rim"
    np.testing.assert_allclose(g.pos[:2], [-0.047, 0.0], atol=1e-3)  # on the wall, robot side
    closing = np.array([-np.sin(g.yaw), np.cos(g.yaw)])
    assert abs(closing[0]) == pytest.approx(1.0, abs=1e-6)  # fingers close across the wall (radially)


def test_hand_penetration_sees_a_neighbour_under_the_fingers():
    hand = (np.array([[0.0, 0.04, 0.0], [0.0, -0.04, 0.0], [0.0, 0.0, -0.1]]), np.zeros((0, 3)))
    grasp = Grasp(np.array([0.0, 0.0, 0.02]), 0.0, "centre")
    under = Box(np.array([0.0, -0.04, 0.0]), np.eye(3), np.array([0.02, 0.02, 0.05]))
    away = Box(np.array([0.3, 0.0, 0.0]), np.eye(3), np.array([0.02, 0.02, 0.05]))
    assert hand_penetration(hand, grasp, [under]) > 0.01
    assert hand_penetration(hand, grasp, [away]) == 0.0


# ---- real LIBERO ------------------------------------------------------------------------------
def _bound_expert(env) -> LiberoExpert:
    expert = LiberoExpert()
    expert.bind(env)
    return expert


def _solve(env, task_id: int, init: int = 0) -> tuple[bool, int, LiberoExpert, dict]:
    expert = _bound_expert(env)
    obs, _ = env.reset(options={"task_id": task_id, "episode": init})
    expert.reset()
    for t in range(env.unwrapped.max_episode_steps):
        env.unwrapped.request_images(False)
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return bool(info["success"]), t + 1, expert, info


@pytest.mark.libero
def test_expert_solves_libero_object_task_from_first_init_state():
    env = gym.make("IVLR-LiberoObject-v0", image_size=32)
    try:
        env.reset(options={"task_id": 0, "episode": 0})
        for _ in range(5):  # open gripper, nothing held: the grasp metric stays off
            _, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1], np.float32))
        assert info["grasp"] is False
        ok, steps, expert, info = _solve(env, 0)
        assert ok, expert.log
        assert info["grasp"] is True  # both finger pads were on the alphabet soup
        assert steps < env.unwrapped.max_episode_steps
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.parametrize(
    ("task_id", "primitive", "max_steps"),
    [(7, "knob grasp", 300), (0, "open slide", 199)],
    ids=["stove_on", "drawer_open"],
)
def test_expert_works_a_fixture(task_id, primitive, max_steps):
    """LIBERO-Goal task 7: grip the knob lever and twist the wrist past the "on" angle; task 0
    ("open the middle drawer of the cabinet"): a horizontal pinch across the handle bar and a pull
    along the slide. The goal starts false (the stove off, the drawer shut)."""
    env = gym.make("IVLR-LiberoGoal-v0", image_size=32)
    try:
        env.reset(options={"task_id": task_id, "episode": 0})
        assert not env.unwrapped.goal_predicates()[0][1]
        ok, steps, expert, _ = _solve(env, task_id)
        assert ok, expert.log
        assert any(primitive in line for line in expert.log) and steps <= max_steps
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.parametrize(
    ("task_id", "closing"),
    [(3, ["close", "white_cabinet_1_bottom_region"]), (9, ["close", "microwave_1"])],
    ids=["drawer", "microwave_door"],
)
def test_expert_puts_it_in_and_closes_it(task_id, closing):
    """LIBERO-Long task 3 (the bowl into the bottom drawer, then close it) and task 9 (the mug into
    the microwave, then close its door): success holds only once the drawer/door is closed, and
    not while the object is already inside with it open."""
    env = gym.make("IVLR-LiberoLong-v0", image_size=32)
    try:
        expert = _bound_expert(env)
        obs, _ = env.reset(options={"task_id": task_id, "episode": 0})
        expert.reset()
        inner = env.unwrapped.backend.env
        place = next(g for g in inner.parsed_problem["goal_state"] if g[0].lower() == "in")
        assert not inner._eval_predicate(closing)  # it starts open
        inside_while_open = 0
        for _ in range(env.unwrapped.max_episode_steps):
            env.unwrapped.request_images(False)
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            closed = bool(inner._eval_predicate(closing))
            assert not (info["success"] and not closed), "success reported with it still open"
            inside_while_open += bool(inner._eval_predicate(place)) and not closed
            if terminated or truncated:
                break
        assert info["success"] and terminated, expert.log
        assert inside_while_open > 0  # the object was in before the closing, and that was no success
        assert any(f"{closing[0]} " in line and closing[1] in line for line in expert.log)
    finally:
        env.close()


@pytest.mark.libero
def test_expert_runs_in_evaluate_on_libero_long(tmp_path):
    """Long task 0 (two objects into the basket), first init state, through ``evaluate``."""
    env = gym.make("IVLR-LiberoLong-v0", image_size=32)
    try:
        result = ivlr_gym.evaluate(LiberoExpert(), env, episodes=1, tasks=[0], progress=False, out_dir=tmp_path)
        assert result.success_rate == 1.0
        line = json.loads((tmp_path / "episodes.jsonl").read_text().splitlines()[0])
        assert line["success"] and line["length"] < 520
    finally:
        env.close()


@pytest.mark.libero
def test_expert_rejects_other_envs(fake_env):
    with pytest.raises(ValueError, match="LIBERO env"):
        LiberoExpert().bind(fake_env)


@pytest.mark.libero
def test_recorded_demo_writes_reads_and_replays_to_success(tmp_path):
    env = gym.make("IVLR-LiberoLong-v0", image_size=32)
    try:
        demo, ok = record_episode(env, _bound_expert(env), 0, 0)
        assert ok and demo.demo_id == libero_demo_id(0, 0) == "task0_init0"
        length = demo.num_steps + 1
        assert demo.states.shape[0] == length and demo.obs["ee_states"].shape == (length, 6)
        assert demo.privileged["goal/0"][-1] and demo.privileged["goal/1"][-1]
        assert not demo.privileged["goal/0"][0]
        grasped = demo.privileged["evaluate/is_alphabet_soup_1_grasped"]
        assert grasped.any() and not grasped[0] and not grasped[-1]  # picked up, then let go
        write_demos(tmp_path / "d.hdf5", [demo])
        back = read_demos(tmp_path / "d.hdf5")[0]
        np.testing.assert_array_equal(back.actions, demo.actions)
        np.testing.assert_array_equal(back.states, demo.states)
        assert back.metadata["task_id"] == 0 and back.env_id == "IVLR-LiberoLong-v0"
        assert replay_libero(back, env)
    finally:
        env.close()


def test_action_noise_moves_only_the_position_held_per_chunk_and_repeats_from_its_seed():
    action = np.array([0.1, -0.2, 0.95, 0.01, 0.02, 0.03, 1.0], np.float32)
    noise, again = ActionNoise(0.5, seed=3), ActionNoise(0.5, seed=3)
    out = np.stack([noise(action) for _ in range(3 * NOISE_HOLD)])
    np.testing.assert_array_equal(out, np.stack([again(action) for _ in range(3 * NOISE_HOLD)]))
    np.testing.assert_array_equal(out[:, 3:], np.repeat(action[None, 3:], len(out), 0))  # rotation, gripper
    blocks = out[:, :3].reshape(3, NOISE_HOLD, 3)
    assert (blocks == blocks[:, :1]).all() and not np.allclose(blocks[0, 0], blocks[1, 0])
    assert np.abs(out[:, :3]).max() <= 1.0 and not np.allclose(out[:, :3], action[:3])
    other = np.stack([ActionNoise(0.5, seed=4)(action) for _ in range(2)])
    assert not np.allclose(other[:, :3], out[:2, :3])
    with pytest.raises(ValueError, match="action noise must be >= 0"):
        ActionNoise(-0.1, seed=0)


@pytest.mark.libero
def test_a_noisy_demo_keeps_the_experts_actions_and_replays_its_noise(tmp_path):
    """With action noise the env executes perturbed actions and the expert corrects them: the
    episode still succeeds, takes longer, its stored actions are the expert's, and replaying them
    with the noise recomputed from the seed reaches the same success."""
    env = gym.make("IVLR-LiberoLong-v0", image_size=32)
    try:
        clean, _ = record_episode(env, _bound_expert(env), 0, 0)
        demo, ok = record_episode(env, _bound_expert(env), 0, 0, action_noise=0.2)
        assert ok and demo.metadata["action_noise"] == 0.2 and clean.metadata["action_noise"] == 0.0
        assert demo.num_steps > clean.num_steps
        assert np.abs(demo.actions[:, 3:6]).max() <= 1.0 and set(np.unique(demo.actions[:, 6])) <= {-1.0, 1.0}
        assert replay_libero(demo, env)
        np.testing.assert_array_equal(demo.actions[0], clean.actions[0])  # the same first state ...
        assert not np.array_equal(demo.actions[:NOISE_HOLD], clean.actions[:NOISE_HOLD])  # ... then another path
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.slow
def test_collect_renders_stored_states_like_live_frames_and_resumes(tmp_path):
    """End to end through the CLI path: act camera-free, render in a worker, write; a re-run
    adds nothing; the frames match what the env renders live; captions name LIBERO's objects."""
    from ivlr_gym.data.annotate.pseudotrace import build_traces

    out = tmp_path / "object.hdf5"
    report = collect_libero("IVLR-LiberoObject-v0", out, inits=1, tasks=[0], image_size=32, workers=1, progress=False)
    assert report.written == ["task0_init0"] and report.per_task == {0: [1, 1]}
    again = collect_libero("IVLR-LiberoObject-v0", out, inits=1, tasks=[0], image_size=32, workers=1, progress=False)
    assert again.written == [] and again.skipped == ["task0_init0"]
    demo = read_demos(out)[0]
    assert demo.obs["agentview_rgb"].shape == (demo.num_steps + 1, 32, 32, 3)
    assert demo.obs["eye_in_hand_rgb"].shape == demo.obs["agentview_rgb"].shape
    env = gym.make("IVLR-LiberoObject-v0", image_size=32)
    try:
        obs, _ = env.reset(options={"task_id": 0, "episode": 0})
        assert np.abs(obs["image"].astype(int) - demo.obs["agentview_rgb"][0]).max() <= 2
        again = render_states({"suite": "object", "image_size": 32}, 0, demo.states[-2:], workers=1)
        np.testing.assert_array_equal(again["image"], demo.obs["agentview_rgb"][-2:])
    finally:
        env.close()
    built = build_traces(out)
    line = json.loads(open(built.out_path).read().splitlines()[0])
    captions = " | ".join(s["caption"] for s in line["stages"])
    assert len(line["stages"]) >= 2, line
    assert "alphabet soup" in captions and "basket" in captions, captions


class StandStill:
    """An "expert" that never moves: every episode it plays fails, after the whole step budget."""

    def bind(self, env):
        pass

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return np.array([0, 0, 0, 0, 0, 0, -1], np.float32)


@pytest.mark.libero
def test_a_start_the_expert_failed_is_not_played_again(tmp_path):
    """A failure repeats (an episode is a function of its seeds): a rerun skips it, as the
    failure log beside the file says, unless asked to retry."""
    out = tmp_path / "goal.hdf5"
    kwargs = dict(inits=1, tasks=[0], image_size=32, workers=1, expert=StandStill, progress=False)
    first = collect_libero("IVLR-LiberoSpatial-v0", out, **kwargs)
    assert first.failed == ["task0_init0"] and first.attempts == 1 and not out.exists()
    log = json.loads((tmp_path / "goal.hdf5.failed.json").read_text())
    assert log == {"expert": "StandStill", "action_noise": 0.0, "ids": ["task0_init0"]}
    again = collect_libero("IVLR-LiberoSpatial-v0", out, **kwargs)
    assert again.attempts == 0 and again.known_failures == ["task0_init0"] and "failed before" in again.summary()
    retried = collect_libero("IVLR-LiberoSpatial-v0", out, retry_failed=True, **kwargs)
    assert retried.attempts == 1 and retried.failed == ["task0_init0"]
    from ivlr_gym.data.collect.collect_libero import FailureLog

    assert FailureLog(out, "StandStill", 0.0).ids == {"task0_init0"}
    assert FailureLog(out, "LiberoExpert", 0.0).ids == set()  # another expert's failures are not its own
    assert FailureLog(out, "StandStill", 0.2).ids == set()  # nor those under another action noise
