"""``ivlr-gym bench env``: harness overhead, render-on-demand and parallel-evaluation ratios.

Each ratio compares two things measured in the same run, interleaved in blocks so a noisy
machine affects both sides alike; the medians over blocks are reported.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ivlr_gym.bench.timing import paired
from ivlr_gym.trace import Stage, Trace


class StaticTrace:
    """A fixed 8-stage trace with keyframes, so the wrapper copies real-sized arrays."""

    def __init__(self, stages: int = 8, size: int = 64) -> None:
        rng = np.random.default_rng(0)
        self.trace = Trace(
            [Stage(f"stage {i}", rng.integers(0, 255, (size, size, 3), dtype=np.uint8)) for i in range(stages)]
        )

    def generate_trace(self, obs: dict[str, np.ndarray]) -> Trace:
        return self.trace


def bench_overhead(env_id: str, steps: int, pairs: int = 12, **make_kwargs: Any) -> dict[str, float]:
    """Wrapped step (adapter + TraceWrapper + gymnasium's make wrappers) vs the raw backend step."""
    import gymnasium as gym

    env = gym.make(env_id, trace_generator=StaticTrace(), **make_kwargs)
    base = env.unwrapped
    steps = min(steps, base.max_episode_steps)  # both sides step one episode, no reset inside
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (steps, 7)).astype(np.float32)
    env.reset(seed=0)  # loads the task, so the backend exists
    raw_step = _raw_stepper(base)

    def wrapped_block() -> float:
        env.reset(seed=0)
        base.request_images(False)
        start = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        return (time.perf_counter() - start) / steps

    def raw_block() -> float:
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            raw_step(a)
        return (time.perf_counter() - start) / steps

    raw, wrapped, ratio = paired(raw_block, wrapped_block, pairs)
    env.close()
    return {"raw_ms": 1e3 * raw, "wrapped_ms": 1e3 * wrapped, "ratio": ratio}


def _raw_stepper(base) -> Callable[[np.ndarray], Any]:
    """The backend's own step with the action already in its convention (no harness code)."""
    from ivlr_gym.envs.libero import LiberoEnv

    if isinstance(base, LiberoEnv):
        sim = base.backend
        return lambda a: sim.step(a.astype(np.float64))
    from ivlr_gym.envs.maniskill import harness_to_backend_action

    ms = base.backend
    return lambda a, conv=harness_to_backend_action: ms.step(conv(a))


def bench_render_on_demand(steps: int, every: int = 8) -> dict[str, float]:
    """LIBERO-Long agentview + wrist at 128 px: images every step vs every ``every``-th step."""
    import gymnasium as gym

    env = gym.make("IVLR-LiberoLong-v0", task_id=0)
    base = env.unwrapped
    zero = np.zeros(7, np.float32)
    zero[6] = -1

    def run(period: int) -> float:
        env.reset(seed=0, options={"task_id": 0, "episode": 0})
        start = time.perf_counter()
        for t in range(steps):
            base.request_images(t % period == period - 1)
            env.step(zero)
        return steps / (time.perf_counter() - start)

    every_step, sparse, ratio = paired(lambda: run(1), lambda: run(every), pairs=4)
    env.close()
    return {"steps_per_s_every_step": every_step, f"steps_per_s_every_{every}": sparse, "ratio": ratio}


def bench_reset(pairs: int = 6, resets: int = 8) -> dict[str, float]:
    """The deterministic ManiSkill reset (scene rebuilt) of PushCube, both 64 px cameras, in a
    process that holds a trained policy (an evaluation's heap): ManiSkill's forced full
    ``gc.collect()`` on every rebuild vs on every 8th (the adapter's default on a CPU renderer)."""
    import gymnasium as gym

    from ivlr_gym.bench.evaluation import DEFAULT_CHECKPOINT
    from policies.ivlr import IVLRPolicy

    policy = IVLRPolicy.from_pretrained(DEFAULT_CHECKPOINT)  # noqa: F841  (its tensors and modules are the heap)
    env = gym.make("IVLR-ManiSkill-PushCube-v0", image_size=64)
    base = env.unwrapped
    env.reset(seed=0)

    def block(every: int) -> float:
        base.FULL_GC_EVERY = every
        start = time.perf_counter()
        for seed in range(resets):
            env.reset(seed=seed)
        return (time.perf_counter() - start) / resets

    forced, amortised, ratio = paired(lambda: block(1), lambda: block(8), pairs)
    env.close()
    return {"forced_gc_ms": 1e3 * forced, "gc_every_8th_ms": 1e3 * amortised, "ratio": ratio}


def steady_seconds(records: list[Any], workers: int) -> float:
    """Seconds per episode once all ``workers`` run: from the ``workers``-th finished episode to
    the last (worker start-up and the first episodes' imports excluded)."""
    done = sorted(r.finished_at for r in records)
    if len(done) <= workers:
        raise ValueError(f"{len(done)} episodes on {workers} workers leave no steady state; run more episodes")
    return (done[-1] - done[workers - 1]) / (len(done) - workers)


def bench_parallel(episodes: int) -> dict[str, float]:
    """Episodes/hour of evaluate() on state-only ManiSkill PickCube with 1 and 2 workers.

    ``total``: wall clock including worker start-up (spawn, imports, env creation);
    ``steady``: from the ``w``-th to the last finished episode, i.e. once all workers run.
    """
    import ivlr_gym
    from policies import RandomPolicy

    out = {}
    for workers in (1, 2):
        start = time.time()
        result = ivlr_gym.evaluate(
            RandomPolicy(),
            "IVLR-ManiSkill-PickCube-v0",
            episodes=episodes,
            workers=workers,
            progress=False,
            env_kwargs={"wrist": False},
        )
        done = sorted(r.finished_at for r in result.records)
        out[f"total_eph_{workers}w"] = episodes * 3600 / (done[-1] - start)
        out[f"steady_eph_{workers}w"] = 3600 / steady_seconds(result.records, workers)
    out["total_ratio"] = out["total_eph_2w"] / out["total_eph_1w"]
    out["ratio"] = out["steady_eph_2w"] / out["steady_eph_1w"]
    return out


def bench_policy_server(episodes: int = 6, checkpoint: str = "checkpoints/pushcube/full", pairs: int = 2):
    """Episodes/hour (steady state) of 2 env workers that each hold the IVLR policy vs 2 served
    by one policy in this process (``policy_server=True``), blocks alternating ABBA; ``ratio`` =
    served / own: what one model for all simulators costs on a CPU, where nothing is batched."""
    import ivlr_gym
    from policies.ivlr import IVLRPolicy

    policy = IVLRPolicy.from_pretrained(checkpoint)
    hint = policy.model.env_hint or {}
    env_id = hint.get("id", "IVLR-ManiSkill-PushCube-v0")

    def run(served: bool) -> float:
        result = ivlr_gym.evaluate(policy, env_id, episodes=episodes, workers=2, policy_server=served,
                                   progress=False, env_kwargs=hint.get("kwargs", {}))  # fmt: skip
        return steady_seconds(result.records, 2)

    own, served, ratio = paired(lambda: run(False), lambda: run(True), pairs=pairs)
    return {"own_eph": 3600 / own, "served_eph": 3600 / served, "ratio": 1 / ratio}


def bench_ray(episodes: int = 8, pairs: int = 2) -> dict[str, float]:
    """Episodes/hour (steady state) of 2 workers on state-only ManiSkill PickCube: Ray actors on a
    local Ray vs this machine's process pool, blocks alternating ABBA; ``ratio`` = Ray / local
    (the goal: within 5 %). Ray is started once, before the first block, so its start-up is not
    an episode's cost."""
    import ivlr_gym
    from ivlr_gym.distributed import ray_session
    from policies import RandomPolicy

    def run(backend: str) -> float:
        result = ivlr_gym.evaluate(RandomPolicy(), "IVLR-ManiSkill-PickCube-v0", episodes=episodes, workers=2,
                                   backend=backend, progress=False, env_kwargs={"wrist": False})  # fmt: skip
        return steady_seconds(result.records, 2)

    with ray_session(None):
        local, ray, ratio = paired(lambda: run("local"), lambda: run("ray"), pairs=pairs)
    return {"local_eph": 3600 / local, "ray_eph": 3600 / ray, "ratio": 1 / ratio}
