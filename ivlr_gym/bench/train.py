"""``ivlr-gym bench train``: where training time goes, as ratios measured side by side.

1. Training samples/s of the packed trainer step (cached latents, several action queries
   behind one context, tensors built once per batch) vs the per-sample path
   (:meth:`IVLRModel.compute_losses`: every image through the codec, one context per query) on
   action samples of the same rows — and vs the same rows unpacked (one query per row) with
   cached latents, which isolates what packing alone buys.
2. The data path: optimiser steps fed by the real loader vs the same batches held in memory.
3. Peak memory (max RSS) of a short training run on ``memory_demos`` demos, in a subprocess.

Every step is forward + backward + AdamW, on the tiny preset with both cameras.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _config(demos: str, out: str, **extra: Any):
    from ivlr_gym.training.config import TrainConfig

    cfg = {
        "out_dir": out,
        "batch_size": 32,
        "data": {"demos": demos, "codec_fit_steps": 50, "codec_fit_frames": 2000},
        "model": {"overrides": {"observation_keys": ["image", "wrist_image"]}},
        "optim": {"lr": 1e-4, "backbone_lr": 1e-4, "action_lr": 1e-4, "warmup_steps": 0, "min_lr": 1e-6},
    }
    for key, value in extra.items():
        cfg[key] = {**cfg.get(key, {}), **value} if isinstance(value, dict) else value
    return TrainConfig.from_dict(cfg)


def _reference_samples(dataset, plans, demos_path: str, limit: int) -> list:
    """TraceSamples with raw frames for the first ``limit`` queries of ``plans`` (the clean
    trace of each row, its reasoning flag, the query's frames, state and chunk)."""
    from ivlr_gym.data.io.demo import read_demos
    from ivlr_gym.model.ivlr import TraceSample
    from ivlr_gym.training.data import camera_source, convert_frames

    keys = {k: camera_source(demos_path, k) for k in ("image", *dataset.obs_keys)}
    samples = []
    for plan in plans:
        ep = dataset.episodes[plan.episode]
        demo = read_demos(demos_path, keys=sorted(set(keys.values())), ids=[ep.demo_id])[0]
        frames = {
            k: convert_frames(demo.obs[src], ep.convention, dataset.cfg.image_convention) for k, src in keys.items()
        }
        keyframes = [None if k is None else frames["image"][k] for k in ep.keyframes]
        for t in plan.steps:
            samples.append(
                TraceSample(
                    ep.instruction, frames["image"][0], ep.captions, keyframes,
                    {k: frames[k][t] for k in dataset.obs_keys}, ep.states[t],
                    actions=ep.actions[t : t + dataset.chunk], reasoning=plan.reasoning,
                )
            )  # fmt: skip
            if len(samples) == limit:
                return samples
    return samples


def bench_train(demos: str, pairs: int = 6, memory_demos: int = 500) -> list[tuple[str, dict[str, float]]]:

    from ivlr_gym.bench.timing import paired
    from ivlr_gym.model.sequence import collate
    from ivlr_gym.training.data import load_episodes
    from ivlr_gym.training.loop import build_dataset, build_model, make_loader
    from ivlr_gym.training.optim import make_optimizer

    if not Path(demos).is_file():
        raise SystemExit(
            f"{demos} does not exist; collect demos first: ivlr-gym collect --env IVLR-ManiSkill-StackCube-v0 "
            f"-n 50 --image-size 64 --out {demos} && ivlr-gym traces build {demos}"
        )
    cfg = _config(demos, tempfile.mkdtemp(prefix="ivlr-bench-train-"))
    episodes = load_episodes(cfg.data)
    model, _ = build_model(cfg, episodes, progress=False)
    dataset = build_dataset(cfg, model, episodes, progress=False)
    model.train()
    opt = make_optimizer(model, cfg.optim)
    rows_per_batch = min(cfg.batch_size, len(dataset))
    plans = [dataset.plan(int(i)) for i in np.linspace(0, len(dataset) - 1, rows_per_batch)]
    packed = collate([dataset.row(p) for p in plans], model.token_dim)
    unpacked = collate([dataset.row(p, [j]) for p in plans for j in range(len(p.steps))], model.token_dim)
    reference = _reference_samples(dataset, plans, demos, limit=32)
    weights = cfg.loss

    def step(fn) -> float:
        start = time.perf_counter()
        loss = fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - start

    n_packed = packed.num_queries
    t_packed = lambda: step(lambda: weights.total(model(packed))) / n_packed  # noqa: E731
    t_unpacked = lambda: step(lambda: weights.total(model(unpacked))) / n_packed  # noqa: E731
    t_reference = lambda: step(lambda: model.compute_losses(reference, weights=weights)["total"]) / len(reference)  # noqa: E731
    rows = []
    a, b, ratio = paired(t_packed, t_reference, pairs=pairs)
    rows.append((
        "training samples/s, packed trainer vs per-sample compute_losses (tiny, both cameras)",
        {"packed_sps": 1 / a, "per_sample_sps": 1 / b, "queries_per_row": float(cfg.data.queries_per_row),
         "ratio": ratio},
    ))  # fmt: skip
    a, b, ratio = paired(t_packed, t_unpacked, pairs=pairs)
    rows.append(("training samples/s, packed vs the same rows unpacked (cached latents both)",
                 {"packed_sps": 1 / a, "unpacked_sps": 1 / b, "ratio": ratio}))  # fmt: skip

    loader, sampler = make_loader(dataset, cfg)
    held = [batch for _, batch in zip(range(4), loader)]

    def through_loader() -> float:
        start = time.perf_counter()
        for _, batch in zip(range(4), loader):
            step(lambda: weights.total(model(batch)))
        return time.perf_counter() - start

    def from_memory() -> float:
        start = time.perf_counter()
        for batch in held:
            step(lambda: weights.total(model(batch)))
        return time.perf_counter() - start

    a, b, ratio = paired(from_memory, through_loader, pairs=pairs)
    rows.append(("step time, real loader vs the same batches in memory (4 steps)",
                 {"memory_s": a, "loader_s": b, "ratio": ratio}))  # fmt: skip
    if memory_demos:
        rows.append((f"peak memory, training on {memory_demos} demos (GB)", peak_memory(cfg, demos, memory_demos)))
    return rows


def peak_memory(cfg, demos: str, n: int, steps: int = 10) -> dict[str, float]:
    """Max RSS of a subprocess that builds the caches and trains ``steps`` steps on ``n``
    demos (the file's demos repeated under new ids when it holds fewer)."""
    from ivlr_gym.data.io.demo import demo_ids

    have = demo_ids(demos)
    path = Path(demos)
    if len(have) < n:
        path = Path(tempfile.mkdtemp(prefix="ivlr-bench-mem-")) / "demos.hdf5"
        _repeat_demos(Path(demos), path, n)
    traces = Path(demos).with_name("traces.jsonl")
    lines = traces.read_text().splitlines()
    by_id = {json.loads(line)["demo_id"]: line for line in lines}
    out_traces = path.with_name("traces.jsonl")
    if path != Path(demos):
        with out_traces.open("w") as f:
            for k in range(n):
                rec = json.loads(by_id[have[k % len(have)]])
                rec["demo_id"] = f"demo_{k}"
                f.write(json.dumps(rec) + "\n")
    run = _config(str(path), tempfile.mkdtemp(prefix="ivlr-bench-mem-run-"), max_steps=steps, log_every=steps,
                  save_every=10 * steps)  # fmt: skip
    code = (
        "import json, sys; from ivlr_gym.training.config import TrainConfig; from ivlr_gym.training import train; "
        "train(TrainConfig.from_dict(json.loads(sys.argv[1])), progress=False)"
    )
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, json.dumps(run.to_dict())], check=True)
    rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"demos": float(n), "distinct_demos": float(min(n, len(have))), "seconds": time.perf_counter() - start,
            "ratio": rss_kb / 1024**2}  # fmt: skip


def _repeat_demos(src: Path, dst: Path, n: int) -> None:
    """Copy the demos of ``src`` into ``dst`` round-robin as ``demo_0 .. demo_<n-1>``."""
    import h5py

    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        data = fout.create_group("data")
        for k, v in fin["data"].attrs.items():
            data.attrs[k] = v
        names = sorted(fin["data"], key=lambda s: int(s.split("_")[1]))
        for k in range(n):
            name = f"demo_{k}"
            fin.copy(fin["data"][names[k % len(names)]], data, name=name)
            data[name].attrs["ivlr_demo_id"] = name
        data.attrs["num_demos"] = n
        data.attrs["total"] = int(sum(data[f"demo_{k}"].attrs["num_samples"] for k in range(n)))
