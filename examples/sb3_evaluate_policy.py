"""stable-baselines3's evaluate_policy on a trace-wrapped IVLR env, unchanged.

python examples/sb3_evaluate_policy.py
"""

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import ivlr_gym  # noqa: F401  (registers the IVLR-* ids)
from ivlr_gym import Stage, Trace
from policies import RandomPolicy


def fixed_plan(obs) -> Trace:
    """A stand-in trace generator: two textual stages, the first anchored on o_0."""
    return Trace([Stage("grasp the red cube", keyframe=obs["image"]), Stage("lift it to the goal")])


if __name__ == "__main__":
    env = Monitor(gym.make("IVLR-ManiSkill-PickCube-v0", trace_generator=fixed_plan, wrist=False))
    mean, std = evaluate_policy(RandomPolicy(), env, n_eval_episodes=3)
    print(f"random policy on PickCube: mean reward {mean:.2f} ± {std:.2f} (1.0 = success)")
