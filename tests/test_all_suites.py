"""Every registered LIBERO suite and ManiSkill task makes, resets and passes check_env."""

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env

import ivlr_gym
from ivlr_gym.registration import MANISKILL_TASKS

LIBERO = {"Spatial": (10, 220), "Object": (10, 280), "Goal": (10, 300), "90": (90, 400)}


@pytest.mark.libero
@pytest.mark.parametrize("suite", sorted(LIBERO))
def test_libero_suite(suite):
    tasks, budget = LIBERO[suite]
    env = gym.make(f"IVLR-Libero{suite}-v0", task_id=tasks - 1, image_size=64)
    try:
        base = env.unwrapped
        assert base.num_tasks == tasks and base.max_episode_steps == budget
        obs, info = env.reset(seed=0, options={"task_id": tasks - 1, "episode": 49})
        assert obs["image"].shape == (64, 64, 3) and obs["image"].std() > 5
        assert ivlr_gym.decode_text(obs["instruction"]) == base.instruction != ""
        assert not info["success"] and base.goal_predicates()
        check_env(base, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.maniskill
@pytest.mark.parametrize("task", MANISKILL_TASKS)
def test_maniskill_task(task):
    env = gym.make(f"IVLR-ManiSkill-{task}-v0", image_size=64)
    try:
        obs, info = env.reset(seed=0)
        assert obs["image"].shape == (64, 64, 3) and obs["wrist_image"].shape == (64, 64, 3)
        assert not info["success"]
        assert ("grasp" in info) == env.unwrapped.has_grasp_metric
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
