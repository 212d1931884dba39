"""``scripts/gpu_check.sh``: the CUDA path measured in one prepared run, its figures as JSON.

Made for the first time a GPU machine is lent (at most 8 minutes there), and runnable on a CPU
(``--device cpu --preset tiny``, a few seconds per part) so the code cannot rot. Parts, each
fail-soft (an exception is recorded under the part's ``error`` and the next part runs; the JSON
file is rewritten after every part, so even a crash of the interpreter keeps what was measured):

* ``environment``: torch / CUDA versions, the card, its memory.
* ``train_tiny``: the tiny preset on one fixed packed batch — the fp32 losses on the device equal
  the CPU's within :data:`LOSS_RTOL` (TF32 off, so the device computes in real fp32), then
  ``--steps`` AdamW steps in fp32 and under bf16 autocast: finite and decreasing.
* ``decode_shipped``: every shipped checkpoint decodes the same action chunk on the device as on
  the CPU (same trace, same frames) within :data:`ACTION_ATOL`; the trace regenerated on the
  device is compared too (greedy captions equal, keyframe pixel difference).
* ``inference``: the ``--preset`` (``showo2-1.5b`` on a GPU) in ``--dtype`` (bf16 weights, the
  normalisation statistics kept fp32): peak GPU memory, trace generation time with its
  ``flow_steps``-step sampler per keyframe (split into keyframe sampling and caption tokens),
  time to the first action and closed-loop actions/s, against the paper's ≈ 10 s per trace and
  10 Hz. Random weights: the timings depend on shapes and stage count, not on values.
* ``train_step``: one optimiser step of the preset through the project's ``update()`` in a child
  process — on CUDA under ``accelerate launch`` with ``configs/accelerate/fsdp_showo2.yaml``, one
  rank, bf16, activation checkpointing of every transformer layer (FSDP's own, as accelerate
  applies it); on a CPU the same step without FSDP. Peak memory and step time.

Usage: ``bash scripts/gpu_check.sh [--device cuda] [--preset showo2-1.5b] [--out DIR]``; the
figures go to ``DIR/gpu_check.json`` (``DIR`` defaults to ``$OUT``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import platform
import resource
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

LOSS_RTOL = 1e-4
"""Relative tolerance of the device's fp32 losses against the CPU's on the same batch."""
ACTION_ATOL = 1e-4
"""Absolute tolerance of the device's decoded actions against the CPU's (actions are O(1))."""
PAPER_TRACE_S = 10.0
PAPER_ACTION_HZ = 10.0
INSTRUCTION = "push the cube forward into the target region"
CHECKPOINT_ROOT = Path("checkpoints/pushcube")
FSDP_CONFIG = Path("configs/accelerate/fsdp_showo2.yaml")
CHECKPOINTED_LAYERS = ("Qwen2DecoderLayer", "SiglipEncoderLayer", "ModulatedBlock")
"""Layers activation checkpointing wraps (the FSDP config's ``transformer_layer_cls_to_wrap``)."""


# ---- small helpers ---------------------------------------------------------------------------
def _torch():
    import torch

    return torch


def sync(device: str) -> None:
    if device.startswith("cuda"):
        _torch().cuda.synchronize()


def reset_peak(device: str) -> None:
    torch = _torch()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def free(device: str) -> None:
    """Release what the finished part left (the train_step child needs the whole card)."""
    import gc

    gc.collect()
    reset_peak(device)


def memory(device: str, prefix: str = "") -> dict[str, float]:
    """Peak allocated / reserved GPU memory since the last :func:`reset_peak` (GiB); on a CPU the
    process's peak RSS (every part of the run counts there, so it is an upper bound)."""
    torch = _torch()
    if device.startswith("cuda"):
        return {
            f"{prefix}peak_allocated_gib": torch.cuda.max_memory_allocated() / 2**30,
            f"{prefix}peak_reserved_gib": torch.cuda.max_memory_reserved() / 2**30,
        }
    return {f"{prefix}process_max_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


@contextlib.contextmanager
def exact_fp32(device: str):
    """Real fp32 on CUDA for the equality checks (cuDNN convolutions default to TF32)."""
    torch = _torch()
    old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


class Timer:
    """Wraps a model's bound method to count its calls and sum their (synchronised) seconds."""

    def __init__(self, obj: Any, name: str, device: str) -> None:
        self.obj, self.name, self.device = obj, name, device
        self.calls, self.seconds = 0, 0.0

    def __enter__(self) -> "Timer":
        inner = getattr(self.obj, self.name)

        def timed(*args, **kwargs):
            sync(self.device)
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            sync(self.device)
            self.seconds += time.perf_counter() - t0
            self.calls += 1
            return out

        setattr(self.obj, self.name, timed)  # an instance attribute shadows the method
        return self

    def __exit__(self, *exc) -> None:
        self.obj.__dict__.pop(self.name, None)


def tiny_tokenizer():
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    return build_word_tokenizer([INSTRUCTION, "stage 0 1 2 3 approach the cube and push it to the goal"])


def build_model(preset_name: str, device: str = "cpu", full_vocab: bool = True):
    """A randomly initialised model of ``preset_name``, allocated directly on ``device`` (the
    1.5B preset initialises in seconds on a GPU, minutes on a CPU). ``full_vocab``: the 1.5B
    preset with Show-o2's 151,669-row embedding and LM head (the word tokenizer covers a few
    of them; the rest decode to nothing), so memory and the LM head's cost are the real ones."""
    torch = _torch()
    from ivlr_gym.model.config import SHOWO2_1P5B_BACKBONE, SHOWO2_VOCAB, preset
    from ivlr_gym.model.ivlr import IVLRModel

    overrides = {}
    if preset_name == "showo2-1.5b" and full_vocab:
        overrides["backbone"] = {**SHOWO2_1P5B_BACKBONE, "vocab_size": SHOWO2_VOCAB}
    torch.manual_seed(0)
    with torch.device(device):
        return IVLRModel(preset(preset_name, **overrides), tiny_tokenizer())


NORMALISATION = ("state_mean", "state_std", "action_head.mean", "action_head.std")
"""The model's buffers of normalisation statistics (state input, action head)."""


def cast_model(model, dtype):
    """``model.to(dtype)`` keeping the action/state normalisation statistics in float32."""
    stats = {n: b.detach().clone() for n, b in model.named_buffers() if n in NORMALISATION}
    model.to(dtype)
    for name, value in stats.items():
        owner, _, attr = name.rpartition(".")
        setattr(model.get_submodule(owner), attr, value.float())
    return model


def synthetic_samples(model, n: int, stages: int, queries: int, seed: int = 0):
    """``n`` training samples at the model's resolution (random frames, a ``stages``-stage trace,
    ``queries`` action queries each), deterministic in ``seed``."""
    from ivlr_gym.model.ivlr import TraceSample

    rng = np.random.default_rng(seed)
    size = model.config.image_size
    img = lambda: rng.integers(0, 255, (size, size, 3), dtype=np.uint8)  # noqa: E731
    out = []
    for _ in range(n):
        obs = {k: img() for k in model.config.observation_keys}
        out.append(
            [TraceSample(
                INSTRUCTION, img(), [f"stage {s} approach the cube and push it" for s in range(stages)],
                [img() for _ in range(stages)], obs={k: v for k, v in obs.items()},
                state=rng.normal(size=model.config.state_dim).astype(np.float32),
                actions=rng.uniform(-1, 1, (model.config.chunk_size, model.config.action_dim)).astype(np.float32),
            ) for _ in range(queries)]
        )  # fmt: skip
    return out


def fixed_batch(model, rows, seed: int = 0):
    """One packed batch as training builds it (a reasoning prefix with noisy keyframe copies,
    then each query's live frames, state and action target), encoded once with ``model``."""
    torch = _torch()
    from ivlr_gym.model.action_head import pad_chunk
    from ivlr_gym.model.sequence import collate

    gen = torch.Generator().manual_seed(seed)
    built = []
    with torch.no_grad():
        for queries in rows:
            first = queries[0]
            row = model.new_row()
            obs0 = model.encode_images(np.asarray(first.obs0)[None])[0] if model.config.uses_trace else None
            stages = model.stage_inputs(first, noise=True, generator=gen)
            row.prefix(model.tokens(first.instruction), obs0, stages, predict=True)
            for q in queries:
                row.query(model.observation_tokens(q.obs), q.state)
                row.action_target(*pad_chunk(q.actions, model.config.chunk_size))
            built.append(row)
    batch = collate(built, model.token_dim)
    return batch.to("cpu", torch.float32)


def _losses(model, batch, weights=None) -> dict[str, Any]:
    from ivlr_gym.model.ivlr import LossWeights

    losses = model(batch)
    losses["total"] = (weights or LossWeights()).total(losses)
    return losses


# ---- parts -----------------------------------------------------------------------------------
def part_environment(device: str) -> dict[str, Any]:
    torch = _torch()
    out: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda_available": torch.cuda.is_available(),
        "torch_cuda": torch.version.cuda,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
    }
    for mod in ("transformers", "accelerate", "diffusers"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception as exc:  # noqa: BLE001
            out[mod] = f"missing ({type(exc).__name__})"
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        out.update(
            device_name=props.name, device_memory_gib=props.total_memory / 2**30,
            capability=f"{props.major}.{props.minor}", bf16_supported=torch.cuda.is_bf16_supported(),
            cudnn=torch.backends.cudnn.version(), device_count=torch.cuda.device_count(),
        )  # fmt: skip
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but torch.cuda.is_available() is False (a CPU build of torch, or no driver)")
    return out


def part_train_tiny(device: str, steps: int, lr: float = 1e-3) -> dict[str, Any]:
    """fp32 device losses vs CPU on one batch; then fp32 and bf16-autocast steps on it."""
    torch = _torch()
    ref = build_model("tiny").train()
    batch = fixed_batch(ref, synthetic_samples(ref, n=2, stages=2, queries=4))
    with torch.no_grad():
        cpu = {k: float(v) for k, v in _losses(ref, batch).items()}
    dev_model = copy.deepcopy(ref).to(device)
    with torch.no_grad(), exact_fp32(device):
        dev = {k: float(v) for k, v in _losses(dev_model, batch).items()}
    rel = {k: abs(dev[k] - cpu[k]) / max(abs(cpu[k]), 1e-8) for k in cpu}
    out: dict[str, Any] = {
        "batch": {"rows": 2, "queries": batch.num_queries, "positions": int(batch.kind.shape[1])},
        "fp32_losses_cpu": cpu, "fp32_losses_device": dev, "fp32_rel_diff": rel,
        "fp32_rtol": LOSS_RTOL, "fp32_equal": all(r <= LOSS_RTOL for r in rel.values()),
    }  # fmt: skip
    for name, autocast in (("fp32", False), ("bf16_autocast", True)):
        model = copy.deepcopy(ref).to(device).train()
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
        curve, t0 = [], time.perf_counter()
        for _ in range(steps):
            ctx = torch.autocast(device.split(":")[0], dtype=torch.bfloat16) if autocast else contextlib.nullcontext()
            with ctx:
                total = _losses(model, batch)["total"]
            total.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            curve.append(float(total.detach()))
        sync(device)
        out[name] = {
            "losses": curve, "finite": bool(np.all(np.isfinite(curve))),
            "decreasing": bool(len(curve) > 1 and curve[-1] < curve[0]),
            "seconds_per_step": (time.perf_counter() - t0) / max(steps, 1),
        }  # fmt: skip
    out["ok"] = out["fp32_equal"] and all(out[k]["finite"] and out[k]["decreasing"] for k in ("fp32", "bf16_autocast"))
    return out


def part_decode_shipped(device: str, root: Path = CHECKPOINT_ROOT) -> dict[str, Any]:
    """Each shipped checkpoint: the same trace and frames, actions on the device vs the CPU."""
    torch = _torch()
    from ivlr_gym.model.ivlr import IVLRModel
    from ivlr_gym.model.sequence import Context

    folders = sorted(p for p in Path(root).iterdir() if (p / "config.json").exists()) if Path(root).is_dir() else []
    if not folders:
        raise FileNotFoundError(f"no shipped checkpoints under {root} (run from the repository root)")
    out: dict[str, Any] = {"atol": ACTION_ATOL}
    for folder in folders:
        entry: dict[str, Any] = {}
        try:
            model = IVLRModel.from_pretrained(folder).eval()
            rng = np.random.default_rng(0)
            size = model.config.image_size
            obs0 = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            obs = {k: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for k in model.config.observation_keys}
            state = rng.normal(size=model.config.state_dim).astype(np.float32)
            trace, _ = model.generate_trace(INSTRUCTION, obs0, generator=torch.Generator().manual_seed(0))
            ctx = Context.from_trace(INSTRUCTION, obs0, trace)
            cpu_actions = model.decode_actions(model.build_prefix(ctx), obs, state)
            model.to(device)
            with exact_fp32(device):
                dev_actions = model.decode_actions(model.build_prefix(ctx), obs, state)
                dev_trace, _ = model.generate_trace(INSTRUCTION, obs0, generator=torch.Generator().manual_seed(0))
            diff = float(np.abs(dev_actions - cpu_actions).max())
            entry.update(
                variant=model.config.variant, stages=len(trace), max_abs_action_diff=diff, equal=diff <= ACTION_ATOL
            )
            entry["trace_captions_equal"] = [s.caption for s in trace.stages] == [s.caption for s in dev_trace.stages]
            pairs = [
                (a.keyframe, b.keyframe)
                for a, b in zip(trace.stages, dev_trace.stages)
                if a.keyframe is not None and b.keyframe is not None
            ]
            if pairs:
                entry["keyframe_mean_abs_diff_255"] = float(
                    np.mean([np.abs(a.astype(int) - b.astype(int)).mean() for a, b in pairs])
                )
        except Exception as exc:  # noqa: BLE001  (one checkpoint's failure keeps the others)
            entry["error"] = _describe(exc)
        out[folder.name] = entry
    out["ok"] = all(e.get("equal", False) for k, e in out.items() if isinstance(e, dict))
    return out


def part_inference(
    device: str, preset_name: str, dtype_name: str, max_stages: int, decodes: int = 10
) -> dict[str, Any]:
    """Peak memory, trace generation time and closed-loop action rate of ``preset_name``."""
    torch = _torch()
    from ivlr_gym.model.sequence import Context

    dtype = {"bf16": torch.bfloat16, "fp32": torch.float32}[dtype_name]
    reset_peak(device)
    t0 = time.perf_counter()
    model = cast_model(build_model(preset_name, device), dtype).eval()
    sync(device)
    reset_peak(device)  # the peak counts inference from here, not the fp32 build before the cast
    out: dict[str, Any] = {
        "preset": preset_name, "dtype": dtype_name, "build_s": time.perf_counter() - t0,
        "parameters_m": model.num_parameters() / 1e6, "flow_steps": model.config.flow_steps,
        "image_size": model.config.image_size, "max_stages": max_stages, "chunk_size": model.config.chunk_size,
    }  # fmt: skip
    if device.startswith("cuda"):
        out["weights_gib"] = torch.cuda.memory_allocated() / 2**30
    rng = np.random.default_rng(0)
    size = model.config.image_size
    obs0 = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
    obs = {k: obs0 for k in model.config.observation_keys}
    state = np.zeros(model.config.state_dim, np.float32)
    runs = []
    for r in range(2):  # the first run warms kernels and the allocator up
        with Timer(model, "_sample_keyframe", device) as kf, Timer(model, "_feed_token", device) as tok:
            sync(device)
            t0 = time.perf_counter()
            trace, _ = model.generate_trace(
                INSTRUCTION, obs0, generator=torch.Generator().manual_seed(r), max_stages=max_stages
            )
            sync(device)
            t1 = time.perf_counter()
        cache = model.build_prefix(Context.from_trace(INSTRUCTION, obs0, trace))
        model.decode_actions(cache, obs, state)
        sync(device)
        t2 = time.perf_counter()
        for _ in range(decodes):
            model.decode_actions(cache, obs, state)
        sync(device)
        t3 = time.perf_counter()
        runs.append({
            "trace_s": t1 - t0, "stages": len(trace), "keyframes": kf.calls,
            "keyframe_s_each": kf.seconds / max(kf.calls, 1),
            "caption_tokens": tok.calls, "token_ms_each": 1e3 * tok.seconds / max(tok.calls, 1),
            "first_action_s": t2 - t0, "decode_ms": 1e3 * (t3 - t2) / decodes,
        })  # fmt: skip
    best = runs[-1]
    out.update(best)
    out["first_run_trace_s"] = runs[0]["trace_s"]
    out["actions_per_s"] = model.config.chunk_size / (best["decode_ms"] / 1e3)
    out["decodes_per_s"] = 1e3 / best["decode_ms"]
    out["paper"] = {"trace_s": PAPER_TRACE_S, "actions_hz": PAPER_ACTION_HZ}
    out["trace_vs_paper"] = best["trace_s"] / PAPER_TRACE_S
    out["actions_vs_paper"] = out["actions_per_s"] / PAPER_ACTION_HZ
    out.update(memory(device))
    del model, cache, kf, tok  # the timers hold the model too
    free(device)
    return out


def part_train_step(device: str, preset_name: str, timeout_s: float, batch_rows: int, out_dir: Path) -> dict[str, Any]:
    """One training step of the preset in a child process (FSDP through accelerate on CUDA)."""
    free(device)
    child = out_dir / "gpu_check_train_step.json"
    child.unlink(missing_ok=True)
    module = [sys.executable, "-m", "ivlr_gym.gpu_check", "--part", "train_step", "--device", device,
              "--preset", preset_name, "--batch-rows", str(batch_rows), "--json", str(child)]  # fmt: skip
    if device.startswith("cuda"):
        launch = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(FSDP_CONFIG),
                  "--num_processes", "1", "--num_machines", "1", "--fsdp_activation_checkpointing", "true",
                  "--main_process_port", str(_free_port())]  # fmt: skip
        cmd = launch + module[1:]  # accelerate launch runs `-m ivlr_gym.gpu_check ...` under torchrun
    else:
        cmd = module
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(Path.cwd()), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    )
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"train_step child ran past {timeout_s:.0f} s: {str(exc.stderr or '')[-1500:]}") from exc
    result: dict[str, Any] = json.loads(child.read_text()) if child.exists() else {}
    result["command"] = " ".join(cmd)
    result["child_wall_s"] = time.perf_counter() - t0
    result["returncode"] = proc.returncode
    if proc.returncode != 0 or "error" in result:
        result["stderr_tail"] = proc.stderr[-3000:]
        result.setdefault("error", f"child exited with {proc.returncode}")
    return result


def train_step_child(device: str, preset_name: str, batch_rows: int) -> dict[str, Any]:
    """Runs inside the child: build, (FSDP-)prepare, two optimiser steps through ``update()``."""
    _torch()
    from accelerate import Accelerator
    from accelerate.utils import DistributedType

    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.loop import update
    from ivlr_gym.training.optim import make_optimizer

    cuda = device.startswith("cuda")
    accelerator = Accelerator(cpu=not cuda, mixed_precision="bf16" if cuda else "no")
    fsdp = accelerator.distributed_type == DistributedType.FSDP
    out: dict[str, Any] = {"preset": preset_name, "distributed_type": str(accelerator.distributed_type),
                           "num_processes": accelerator.num_processes,
                           "mixed_precision": accelerator.mixed_precision}  # fmt: skip
    reset_peak(device)
    t0 = time.perf_counter()
    model = build_model(preset_name, str(accelerator.device)).train()
    out["build_s"] = time.perf_counter() - t0
    stages = 3 if preset_name == "showo2-1.5b" else 2
    batch = fixed_batch(
        model, synthetic_samples(model, n=batch_rows, stages=stages, queries=8)
    )  # latents cached, as training does
    out["batch"] = {
        "rows": batch_rows,
        "stages": stages,
        "queries": batch.num_queries,
        "positions": int(batch.kind.shape[1]),
    }
    if not fsdp:  # under FSDP accelerate applies activation checkpointing itself (fsdp_activation_checkpointing)
        apply_checkpointing(model)
    cfg = TrainConfig()
    optimizer = make_optimizer(model, cfg.optim)
    model, optimizer = accelerator.prepare(model, optimizer)
    out["checkpointed_layers"] = sum(type(m).__name__ == "CheckpointWrapper" for m in model.modules())
    times, metrics = [], {}
    for step in range(2):  # the first step allocates the optimiser state; the peak covers both
        sync(device)
        t0 = time.perf_counter()
        metrics = update(model, batch, optimizer, accelerator, cfg, step)
        sync(device)
        times.append(time.perf_counter() - t0)
    out.update(step_s=times[-1], first_step_s=times[0], losses=metrics, finite=bool(np.isfinite(metrics["total"])))
    out.update(memory(device))
    out["fsdp"] = fsdp
    return out


def apply_checkpointing(model) -> int:
    """Activation checkpointing of every :data:`CHECKPOINTED_LAYERS` layer (non-reentrant, the
    wrapper accelerate's FSDP path uses); returns how many were wrapped."""
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
        CheckpointImpl,
        apply_activation_checkpointing,
        checkpoint_wrapper,
    )

    def wrap(module):
        return checkpoint_wrapper(module, checkpoint_impl=CheckpointImpl.NO_REENTRANT)

    apply_activation_checkpointing(
        model, checkpoint_wrapper_fn=wrap, check_fn=lambda m: type(m).__name__ in CHECKPOINTED_LAYERS
    )
    return sum(type(m).__name__ == "CheckpointWrapper" for m in model.modules())


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:2000]


# ---- the run -------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "gpu_check.json"
    device = args.device
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    report: dict[str, Any] = {"device": device, "preset": args.preset, "started": started,
                              "tolerances": {"loss_rtol": LOSS_RTOL, "action_atol": ACTION_ATOL},
                              "parts": {}}  # fmt: skip
    parts: list[tuple[str, Callable[[], dict[str, Any]]]] = [
        ("environment", lambda: part_environment(device)),
        ("train_tiny", lambda: part_train_tiny(device, args.steps)),
        ("decode_shipped", lambda: part_decode_shipped(device)),
        ("inference", lambda: part_inference(device, args.preset, args.dtype, args.max_stages)),
        ("train_step", lambda: part_train_step(device, args.preset, args.train_step_timeout, args.batch_rows, out_dir)),
    ]
    skip = set(args.skip or [])
    t_all = time.perf_counter()
    for name, fn in parts:
        if name in skip:
            report["parts"][name] = {"skipped": True}
            continue
        t0 = time.perf_counter()
        try:
            result = fn()
        except Exception as exc:  # noqa: BLE001  (fail soft: record, go on)
            result = {"error": _describe(exc), "traceback": traceback.format_exc()[-4000:]}
        result["seconds"] = time.perf_counter() - t0
        report["parts"][name] = result
        report["seconds"] = time.perf_counter() - t_all
        path.write_text(json.dumps(report, indent=2, default=str))
        print(
            f"[gpu_check] {name}: {'ERROR ' + result['error'] if 'error' in result else 'done'} "
            f"({result['seconds']:.1f} s)",
            flush=True,
        )
    report["errors"] = sorted(k for k, v in report["parts"].items() if "error" in v)
    report["seconds"] = time.perf_counter() - t_all
    path.write_text(json.dumps(report, indent=2, default=str))
    print(f"[gpu_check] wrote {path}", flush=True)
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gpu_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    p.add_argument(
        "--preset",
        default=None,
        help="model of the inference/train_step parts (default: showo2-1.5b on cuda, tiny on cpu)",
    )
    p.add_argument(
        "--dtype", default=None, choices=["bf16", "fp32"], help="inference weights (default bf16 on cuda, fp32 on cpu)"
    )
    p.add_argument(
        "--out", default=os.environ.get("OUT") or "runs/gpu_check", help="folder of gpu_check.json (default $OUT)"
    )
    p.add_argument(
        "--steps", type=int, default=None, help="train_tiny steps per precision (default 20 on cuda, 3 on cpu)"
    )
    p.add_argument(
        "--max-stages", type=int, default=None, help="trace stages at most (default 4 for showo2-1.5b, 2 tiny)"
    )
    p.add_argument("--batch-rows", type=int, default=1, help="train_step rows (8 action queries each)")
    p.add_argument("--train-step-timeout", type=float, default=300.0, help="seconds the train_step child may take")
    p.add_argument("--skip", action="append", help="a part to skip (repeatable)")
    p.add_argument("--part", default=None, help=argparse.SUPPRESS)  # the child: train_step
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.device is None:
        try:
            args.device = "cuda" if _torch().cuda.is_available() else "cpu"
        except ImportError:
            args.device = "cpu"
    cuda = args.device.startswith("cuda")
    args.preset = args.preset or ("showo2-1.5b" if cuda else "tiny")
    args.dtype = args.dtype or ("bf16" if cuda else "fp32")
    args.steps = args.steps or (20 if cuda else 3)
    args.max_stages = args.max_stages or (4 if args.preset == "showo2-1.5b" else 2)
    if args.part == "train_step":
        try:
            result = train_step_child(args.device, args.preset, args.batch_rows)
        except Exception as exc:  # noqa: BLE001
            result = {"error": _describe(exc), "traceback": traceback.format_exc()[-4000:]}
        rank = int(os.environ.get("RANK", "0"))
        if rank == 0 and args.json:
            Path(args.json).write_text(json.dumps(result, indent=2, default=str))
        return 0 if "error" not in result else 1
    report = run(args)
    return 0 if not report["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
