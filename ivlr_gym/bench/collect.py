"""``ivlr-gym bench collect``: LIBERO demo collection, rendering while acting (live) vs
rendering the stored states afterwards in worker processes (deferred)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np


def bench_collect(
    task_id: int = 0, pairs: int = 2, per_block: int = 2, image_size: int = 128, workers: int = 2
) -> dict[str, float]:
    """LIBERO-Long demos/hour with both cameras: render every step while acting (live) vs act
    camera-free and render the stored states in worker processes (deferred, overlapped with the
    next episode's acting). Blocks of ``per_block`` init states alternate the order; the
    renderer's start-up (paid once per collection) is reported apart."""
    import tempfile

    import gymnasium as gym

    import ivlr_gym  # noqa: F401
    from ivlr_gym.data.collect.collect_libero import DeferredWriter, StateRenderer, record_episode
    from ivlr_gym.data.io.demo import write_demos
    from policies.libero_expert import LiberoExpert

    env = gym.make("IVLR-LiberoLong-v0", image_size=image_size)
    expert = LiberoExpert()
    expert.bind(env)
    tmp = Path(tempfile.mkdtemp(prefix="ivlr-bench-collect-"))
    t0 = time.perf_counter()
    renderer = StateRenderer({"suite": "long", "image_size": image_size}, workers)
    warm = renderer.submit(task_id, _first_state(env, task_id)).result()
    startup = time.perf_counter() - t0
    assert warm["image"].shape[1] == image_size

    def live(inits: list[int]) -> float:
        start = time.perf_counter()
        for i in inits:
            demo, _ = record_episode(env, expert, task_id, i, live_images=True)
            write_demos(tmp / "live.hdf5", [demo])
        return (time.perf_counter() - start) / len(inits)

    writer = DeferredWriter(tmp / "deferred.hdf5", renderer)

    def deferred(inits: list[int]) -> float:
        start = time.perf_counter()
        for i in inits:
            writer.put(record_episode(env, expert, task_id, i)[0], task_id)
        writer.flush()
        return (time.perf_counter() - start) / len(inits)

    t_live, t_def = [], []
    for k in range(pairs):  # both sides play the same init states; the order alternates
        inits = list(range(k * per_block, (k + 1) * per_block))
        if k % 2 == 0:
            t_live.append(live(inits))
            t_def.append(deferred(inits))
        else:
            t_def.append(deferred(inits))
            t_live.append(live(inits))
    renderer.close()
    env.close()
    live_s, def_s = statistics.median(t_live), statistics.median(t_def)
    return {
        "live_demos_per_h": 3600.0 / live_s,
        "deferred_demos_per_h": 3600.0 / def_s,
        "renderer_startup_s": startup,
        "ratio": live_s / def_s,
    }


def _first_state(env: Any, task_id: int) -> np.ndarray:
    env.reset(options={"task_id": int(task_id), "episode": 0})
    return np.stack([env.unwrapped.backend.get_sim_state()])
