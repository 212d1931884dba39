"""``ivlr-gym bench model|latency``: the model's decoding ratios (cached vs uncached, 8 vs 2
stages) and the paper's latency paragraph (trace seconds, time to first action, actions/s).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ivlr_gym.bench.timing import paired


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
    rows.append(
        (
            "cached vs full-context decoding, 8 stages (speed-up)",
            {"cached_ms": 1e3 * t_cached, "uncached_ms": 1e3 * t_full, "ratio": ratio},
        )
    )
    # the pure cache gain: the full-context pass with o_0 and the keyframes already encoded
    # (the ratio above also re-encodes them through the codec on every decode)
    context = model.context_row(ctx8)

    def full_pass_pre_encoded() -> None:
        row = copy.deepcopy(context)
        row.query(model.observation_tokens(ctx8.obs), ctx8.state)
        model.action_head.decode(model._run_row(row)[-1])

    with torch.no_grad():
        t_cached, t_pre, ratio = paired(cached, per_chunk(full_pass_pre_encoded), pairs=6)
    rows.append(
        (
            "cached vs full-context decoding, 8 stages, context images pre-encoded (pure cache gain)",
            {"cached_ms": 1e3 * t_cached, "uncached_ms": 1e3 * t_pre, "ratio": ratio},
        )
    )
    ctx2 = _bench_model_inputs(instruction, 2, size)
    cache2 = model.build_prefix(ctx2)
    two = per_chunk(lambda: model.decode_actions(cache2, ctx2.obs, ctx2.state))
    t2, t8, ratio = paired(two, cached, pairs=6)
    rows.append(
        (
            "cached decode time, 8 vs 2 stages in the cache",
            {"ms_2_stages": 1e3 * t2, "ms_8_stages": 1e3 * t8, "ratio": ratio},
        )
    )
    start = time.perf_counter()
    trace, _ = model.generate_trace(instruction, ctx8.obs0, generator=torch.Generator().manual_seed(0), max_stages=8)
    gen_s = time.perf_counter() - start
    rows.append(
        (
            "trace generation, tiny preset (8 stages max)",
            {
                "seconds": gen_s,
                "stages": float(len(trace)),
                "flow_steps": float(model.config.flow_steps),
                "ratio": float("nan"),
            },
        )
    )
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
