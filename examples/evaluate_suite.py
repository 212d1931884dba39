"""Evaluate a policy on a suite's protocol with resumable results, videos and trace storyboards.

python examples/evaluate_suite.py IVLR-ManiSkill-StackCube-v0 maniskill-expert 4
"""

import sys

import ivlr_gym
from ivlr_gym.cli import load_policy

if __name__ == "__main__":
    env_id = sys.argv[1] if len(sys.argv) > 1 else "IVLR-ManiSkill-StackCube-v0"
    policy = load_policy(sys.argv[2] if len(sys.argv) > 2 else "maniskill-expert")
    episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    result = ivlr_gym.evaluate(policy, env_id, episodes=episodes, out_dir=f"runs/{env_id}", video=True)
    print(result.table())
