"""``ivlr-gym bench env|model|collect|eval|render``: harness overhead, render-on-demand, parallel-evaluation,
model-decoding and LIBERO demo-collection ratios.

Each ratio compares two things measured in the same run, interleaved in blocks so a noisy
machine affects both sides alike; the medians over blocks are reported.
"""

from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ivlr_gym.bench_timing import paired  # noqa: F401  (re-exported: the timing helper lives there)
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
            RandomPolicy(), "IVLR-ManiSkill-PickCube-v0", episodes=episodes, workers=workers,
            progress=False, env_kwargs={"wrist": False},
        )
        done = sorted(r.finished_at for r in result.records)
        out[f"total_eph_{workers}w"] = episodes * 3600 / (done[-1] - start)
        out[f"steady_eph_{workers}w"] = (episodes - workers) * 3600 / (done[-1] - done[workers - 1])
    out["total_ratio"] = out["total_eph_2w"] / out["total_eph_1w"]
    out["ratio"] = out["steady_eph_2w"] / out["steady_eph_1w"]
    return out


def _bench_model_inputs(instruction: str, stages: int, size: int, seed: int = 0):
    from ivlr_gym.model.sequence import Context

    rng = np.random.default_rng(seed)
    images = lambda n: list(rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8))  # noqa: E731
    captions = [f"stage {i} grasp the red cube and place it" for i in range(stages)]
    return Context(instruction, images(1)[0], captions, images(stages), images(1)[0], rng.normal(size=8))


def bench_model(repeats: int = 20) -> list[tuple[str, dict[str, float]]]:
    """Tiny preset on this CPU: cached vs uncached decoding, 8 vs 2 cached stages, trace
    generation time, actions/s; parameter counts of both presets (1.5B on the meta device)."""
    import torch

    from ivlr_gym.model.config import preset
    from ivlr_gym.model.ivlr import IVLRModel, count_parameters_meta
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    torch.manual_seed(0)
    instruction = "pick up the red cube and stack it on top of the green cube"
    tok = build_word_tokenizer([instruction, "stage grasp the red cube and place it 0 1 2 3 4 5 6 7"])
    model = IVLRModel(preset("tiny"), tok).eval()
    size = model.config.image_size
    rows = []

    def per_chunk(fn) -> Callable[[], float]:
        def run() -> float:
            start = time.perf_counter()
            for _ in range(repeats):
                fn()
            return (time.perf_counter() - start) / repeats
        return run

    ctx8 = _bench_model_inputs(instruction, 8, size)
    cache8 = model.build_prefix(ctx8)
    cached = per_chunk(lambda: model.decode_actions(cache8, ctx8.obs, ctx8.state))
    uncached = per_chunk(lambda: model.decode_actions_uncached(ctx8))
    t_cached, t_full, ratio = paired(cached, uncached, pairs=6)
    rows.append(("cached vs full-context decoding, 8 stages (speed-up)",
                 {"cached_ms": 1e3 * t_cached, "uncached_ms": 1e3 * t_full, "ratio": ratio}))
    # the pure cache gain: the full-context pass with o_0 and the keyframes already encoded
    # (the ratio above also re-encodes them through the codec on every decode)
    context = model.context_row(ctx8)

    def full_pass_pre_encoded() -> None:
        row = copy.deepcopy(context)
        row.query(model.observation_tokens(ctx8.obs), ctx8.state)
        model.action_head.decode(model._run_row(row)[-1])

    with torch.no_grad():
        t_cached, t_pre, ratio = paired(cached, per_chunk(full_pass_pre_encoded), pairs=6)
    rows.append(("cached vs full-context decoding, 8 stages, context images pre-encoded (pure cache gain)",
                 {"cached_ms": 1e3 * t_cached, "uncached_ms": 1e3 * t_pre, "ratio": ratio}))
    ctx2 = _bench_model_inputs(instruction, 2, size)
    cache2 = model.build_prefix(ctx2)
    two = per_chunk(lambda: model.decode_actions(cache2, ctx2.obs, ctx2.state))
    t2, t8, ratio = paired(two, cached, pairs=6)
    rows.append(("cached decode time, 8 vs 2 stages in the cache",
                 {"ms_2_stages": 1e3 * t2, "ms_8_stages": 1e3 * t8, "ratio": ratio}))
    start = time.perf_counter()
    trace, _ = model.generate_trace(instruction, ctx8.obs0, generator=torch.Generator().manual_seed(0), max_stages=8)
    gen_s = time.perf_counter() - start
    rows.append(("trace generation, tiny preset (8 stages max)",
                 {"seconds": gen_s, "stages": float(len(trace)), "flow_steps": float(model.config.flow_steps),
                  "ratio": float("nan")}))
    rows.append(
        (
            "closed-loop actions/s, tiny preset (K = 8 per decode)",
            {"decode_ms": 1e3 * t8, "ratio": model.config.chunk_size / t8},
        )
    )
    for name in ("tiny", "showo2-1.5b"):
        counts = count_parameters_meta(preset(name), vocab_size=len(tok) if name == "tiny" else None)
        rows.append(
            (
                f"parameters, {name} preset (millions)",
                {k: v / 1e6 for k, v in counts.items() if k != "total"} | {"ratio": counts["total"] / 1e6},
            )
        )
    return rows


def bench_collect(
    task_id: int = 0, pairs: int = 2, per_block: int = 2, image_size: int = 128, workers: int = 2
) -> dict[str, float]:
    """LIBERO-Long demos/hour with both cameras: render every step while acting (live) vs act
    camera-free and render the stored states in worker processes (deferred, overlapped with the
    next episode's acting). Blocks of ``per_block`` init states alternate the order; the
    renderer's start-up (paid once per collection) is reported apart."""
    import tempfile
    from pathlib import Path

    import gymnasium as gym

    import ivlr_gym  # noqa: F401
    from ivlr_gym.data.collect_libero import DeferredWriter, StateRenderer, record_episode
    from ivlr_gym.data.demo import write_demos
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


def bench_latency(
    presets: Sequence[str] = ("tiny",),
    devices: Sequence[str] | None = None,
    checkpoint: str | None = None,
    repeats: int = 3,
) -> list[tuple[str, dict[str, float]]]:
    """The paper's latency paragraph (§4.5: ≈ 10 s trace generation, then 10 Hz): per preset
    and device, the seconds to generate a full trace, the time to the first action (trace +
    prefix cache + first decode), and closed-loop actions/s from the cached prefix (K actions
    per decode). Medians over ``repeats``; random weights unless ``checkpoint`` is given (the
    timings depend on shapes and stage count, not on the values)."""
    import torch

    from ivlr_gym.model.config import preset as make_preset
    from ivlr_gym.model.ivlr import IVLRModel
    from ivlr_gym.model.sequence import Context
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    devices = list(devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]))
    instruction = "pick up the red cube and stack it on top of the green cube"
    rows = []
    for name in [checkpoint] if checkpoint else presets:
        if checkpoint:
            model = IVLRModel.from_pretrained(checkpoint)
            label = f"checkpoint {Path(checkpoint).name} ({model.config.variant})"
        else:
            torch.manual_seed(0)
            tok = build_word_tokenizer([instruction, "grasp lift place the red cube on green"])
            model = IVLRModel(make_preset(name), tok)
            label = f"{name} preset, random weights"
        model.eval()
        size = model.config.image_size
        for device in devices:
            model.to(device)
            sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
            ctx = _bench_model_inputs(instruction, 1, size)
            live = {key: ctx.obs["image"] for key in model.config.observation_keys}  # every camera the model reads
            gen, first, decode, stages = [], [], [], []
            for r in range(repeats + 1):  # the first round warms up (allocators, kernels)
                sync()
                t0 = time.perf_counter()
                trace, _ = model.generate_trace(instruction, ctx.obs0, generator=torch.Generator().manual_seed(r))
                sync()
                t1 = time.perf_counter()
                cache = model.build_prefix(Context.from_trace(instruction, ctx.obs0, trace))
                model.decode_actions(cache, live, ctx.state)
                sync()
                t2 = time.perf_counter()
                for _ in range(5):
                    model.decode_actions(cache, live, ctx.state)
                sync()
                t3 = time.perf_counter()
                if r:
                    gen.append(t1 - t0)
                    first.append(t2 - t0)
                    decode.append((t3 - t2) / 5)
                    stages.append(len(trace))
            med = lambda xs: float(np.median(xs))  # noqa: E731
            rows.append((f"latency, {label}, {device}", {
                "trace_s": med(gen), "stages": med(stages), "first_action_s": med(first),
                "decode_ms": 1e3 * med(decode), "ratio": model.config.chunk_size / med(decode),
            }))  # fmt: skip
        model.to("cpu")
    return rows


def _print_rows(rows: list[tuple[str, dict[str, float]]]) -> None:
    print("| benchmark | measurements | ratio |")
    print("|---|---|---|")
    for name, res in rows:
        detail = ", ".join(f"{k}={v:.2f}" for k, v in res.items() if k != "ratio")
        print(f"| {name} | {detail} | {res['ratio']:.3f} |")


def main(what: str, args: Any) -> int:
    if what in ("eval", "render"):  # an episode's wall time split into its parts; a render's stages
        from ivlr_gym import bench_eval

        return bench_eval.main(what, args)
    if what == "model":
        _print_rows(bench_model())
        return 0
    if what == "train":
        from ivlr_gym.bench_train import bench_train

        _print_rows(
            bench_train(
                args.demos or "demos/stackcube/stackcube_64.hdf5", pairs=args.pairs, memory_demos=args.memory_demos
            )
        )
        return 0
    if what == "lerobot":
        from ivlr_gym.bench_lerobot import bench_lerobot

        _print_rows(bench_lerobot(args.demos or "demos/pushcube/pushcube_64.hdf5", pairs=args.pairs))
        return 0
    if what == "latency":
        presets = args.preset.split(",") if getattr(args, "preset", None) else ["tiny"]
        rows = bench_latency(presets, checkpoint=getattr(args, "checkpoint", None))
        print("ratio = closed-loop actions/s from the cached trace")
        _print_rows(rows)
        return 0
    if what == "collect":
        _print_rows([("LIBERO-Long task 0 demos/hour, both cameras 128 px (deferred vs live)", bench_collect())])
        return 0
    if what != "env":
        raise SystemExit(f"unknown benchmark {what!r}")
    rows: list[tuple[str, dict[str, float]]] = []
    rows.append(
        (
            "overhead ManiSkill StackCube (state)",
            bench_overhead("IVLR-ManiSkill-StackCube-v0", args.steps, pairs=16, wrist=False),
        )
    )
    if not args.skip_libero:
        rows.append(
            (
                "overhead LIBERO-Long task 0 (no cameras)",
                bench_overhead("IVLR-LiberoLong-v0", min(args.steps, 60), pairs=8, task_id=0),
            )
        )
        rows.append(("render on demand LIBERO-Long (1/8 vs 1/1)", bench_render_on_demand(min(args.steps, 80))))
    if not args.skip_parallel:
        rows.append(("parallel eval ManiSkill PickCube, steady state (2 vs 1 workers)", bench_parallel(args.episodes)))
    _print_rows(rows)
    return 0
