"""StackCube closed loop on the episodes a policy was trained on, or on held-out ones, recording
grasp, "cube A on cube B", success and the closest the gripper came to cube A (``reach_cm``: the
expert gets within 0.3 cm, random actions 18 cm) per episode. ``--release-oracle`` opens the
gripper whenever cube A sits on cube B, so a policy that carries the cube there but never lets
go is told apart from one that never gets there (docs/results.md, StackCube at 3,000 steps).

    python scripts/stackcube_rollouts.py runs/stackcube_long/no_trace/seed0 --base-seed 1 -n 10
    python scripts/stackcube_rollouts.py checkpoints/stackcube/full --base-seed 0 -n 20 --release-oracle
    python scripts/stackcube_rollouts.py expert --base-seed 0 -n 10    # or random: the ceiling and floor
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ivlr_gym.envs.base import episode_seed  # noqa: E402
from ivlr_gym.registration import register_envs  # noqa: E402
from policies import IVLRPolicy, ManiSkillExpert, RandomPolicy  # noqa: E402

ENV = "IVLR-ManiSkill-StackCube-v0"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="an IVLR checkpoint folder, or `expert` / `random` for the reference rows")
    p.add_argument("--base-seed", type=int, default=1, help="1: the demos' episodes (collect --seed 1); 0: held out")
    p.add_argument("-n", type=int, default=10, help="episodes k = 0..n-1 of the base seed")
    p.add_argument("--release-oracle", action="store_true", help="open the gripper while cube A is on cube B")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    register_envs()
    reference = args.checkpoint in ("expert", "random")
    if reference:
        policy, hook = (ManiSkillExpert() if args.checkpoint == "expert" else RandomPolicy()), {}
    else:
        policy = IVLRPolicy.from_pretrained(args.checkpoint)
        hook = {"trace_generator": policy} if policy.model.config.uses_trace else {}
    env = gym.make(ENV, image_size=64, wrist=True, **hook)
    totals = {"grasp": 0, "on": 0, "success": 0}
    reach: list[float] = []
    try:
        for k in range(args.n):
            seed = episode_seed(args.base_seed, 0, k)
            obs, _ = env.reset(seed=seed)
            if isinstance(policy, ManiSkillExpert):
                policy.bind(env)
            policy.reset(seed=seed if reference else 0)
            seen = dict.fromkeys(totals, False)
            closest = np.inf
            for _ in range(env.unwrapped.max_episode_steps):
                state = env.unwrapped.privileged_state()
                gap = (
                    np.asarray(state["tcp_pos"]).reshape(-1)[:3]
                    - np.asarray(state["objects"]["cubeA"]["pos"]).reshape(-1)[:3]
                )
                closest = min(closest, float(np.linalg.norm(gap)) * 100)
                action = np.array(policy.act(obs))
                on = bool(np.asarray(state["evaluate"]["is_cubeA_on_cubeB"]).any())
                seen["on"] |= on
                if args.release_oracle and on:
                    action[6] = -1.0
                obs, _, terminated, truncated, info = env.step(action)
                seen["grasp"] |= bool(info["grasp"])
                seen["success"] |= bool(info["success"])
                if seen["success"] or terminated or truncated:
                    break
            reach.append(round(closest, 2))
            print(json.dumps({"episode": k, **seen, "reach_cm": reach[-1]}), flush=True)
            for key, value in seen.items():
                totals[key] += value
    finally:
        env.close()
    print(json.dumps({"checkpoint": args.checkpoint, "base_seed": args.base_seed, "episodes": args.n,
                      "release_oracle": args.release_oracle, **totals,
                      "reach_cm_median": float(np.median(reach)) if reach else None}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
