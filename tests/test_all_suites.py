"""Every registered LIBERO suite and ManiSkill task makes, resets and passes check_env."""

import gymnasium as gym
import numpy as np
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
        # closing the empty gripper high above the table grasps nothing (a grasp check that
        # reported the closed gripper itself would fail here; test_maniskill_expert sees real grasps)
        for _ in range(6):
            obs, _, _, _, info = env.step(np.array([0, 0, 0.3, 0, 0, 0, 1.0], np.float32))
        assert obs["state"][6:].max() < 0.03  # the fingers did close
        assert info.get("grasp", False) is False and ("grasp" in info) == env.unwrapped.has_grasp_metric
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
