"""stable-baselines3's evaluate_policy runs unchanged on a trace-wrapped IVLR env."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from policies import RandomPolicy

from conftest import ListTraceGenerator

pytestmark = pytest.mark.maniskill


def test_evaluate_policy_on_wrapped_env():
    env = Monitor(
        gym.make("IVLR-ManiSkill-PickCube-v0", trace_generator=ListTraceGenerator(2), wrist=False, step_budget=15)
    )
    try:
        rewards, lengths = evaluate_policy(RandomPolicy(), env, n_eval_episodes=2, return_episode_rewards=True)
    finally:
        env.close()
    assert lengths == [15, 15] and rewards == [0.0, 0.0]


def test_predict_batches_and_resets_queues():
    policy = RandomPolicy(chunk_size=4)
    obs = {"state": np.zeros((3, 8), np.float32)}
    a1, _ = policy.predict(obs, episode_start=np.array([True, True, True]))
    a2, _ = policy.predict(obs, episode_start=np.array([False, True, False]))
    assert a1.shape == (3, 7) and a2.shape == (3, 7)
    assert len(policy._queues[0]) == 2 and len(policy._queues[1]) == 3  # env 1 restarted its chunk
