"""``train(config)``: the paper's recipe in one loop — one CPU process or ``accelerate launch``.

Read top to bottom: build the model and its data once (codec fit and latents cached on disk),
prepare everything with accelerate (DDP/FSDP, device placement, mixed precision), then per
optimiser step: set the learning rates, forward + backward over ``grad_accum`` micro-batches,
clip, step; log, checkpoint and evaluate at their intervals. A resumed run restores model,
optimiser, RNG and data position, so it continues the same loss curve.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ivlr_gym.entry_points import IVLR_POLICY, load_entry_point
from ivlr_gym.errors import IVLRError
from ivlr_gym.evaluation import evaluate
from ivlr_gym.model.config import preset
from ivlr_gym.model.persistence import CheckpointError
from ivlr_gym.registration import make
from ivlr_gym.training import checkpoint as ckpt
from ivlr_gym.training.config import TrainConfig
from ivlr_gym.training.data import (
    EpochSampler,
    LatentCache,
    RowDataset,
    first_frames,
    fit_codec,
    load_episodes,
    normalisation_stats,
    split_validation,
)
from ivlr_gym.training.optim import make_optimizer, set_lr
from ivlr_gym.training.self_keyframes import SelfKeyframeBank
from ivlr_gym.writer_lock import writer_lock

RESUME_MUST_MATCH = ("model", "data.demos", "data.traces", "data.image_convention", "data.demo_ids", "seed")
"""Config entries a resumed run must share with its checkpoint (others may change, e.g.
``max_steps``; batch size and world size may change too, with a warning)."""


class TrainingError(IVLRError, RuntimeError):
    """Training stopped: a non-finite loss (naming the step and samples) or a bad set-up."""


@dataclass
class TrainResult:
    out_dir: str
    step: int
    last: str | None
    best: dict[str, Any] | None
    history: list[dict[str, Any]] = field(default_factory=list)


# ---- the model and its data ----------------------------------------------------------------
RETRAINABLE_FIELDS = ("binary_action_dims",)
"""Model fields a ``model.init`` run may change: they reinterpret the same weights (a gripper
regressed with L1 becomes a logit), so a fine-tune can switch them."""


def build_model(cfg: TrainConfig, episodes, progress: bool = True):
    """A fresh model for ``cfg`` (tokenizer from the data, small codec fitted on its frames,
    normalisation statistics from its actions and states), or the one ``model.init`` names."""
    from ivlr_gym.model.ivlr import IVLRModel
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    mc = cfg.model
    aux = {"aux_dim": episodes[0].aux.shape[-1]} if episodes and episodes[0].aux is not None else {}
    config = preset(mc.preset, variant=mc.variant, **{**aux, **mc.overrides})
    info: dict[str, Any] = {}
    if mc.init and not mc.init.startswith("backbone:"):
        model = IVLRModel.from_pretrained(mc.init)
        if not model.config.aux_dim and config.aux_dim:  # a head the fine-tune adds, trained from scratch
            model.add_aux_head(config.aux_dim)
        if (model.config.variant, model.config.trace_read) != (config.variant, config.trace_read):
            info["warm_start"] = warm_start(model, config, episodes, mc.init)
        saved, wanted = model.config.to_dict(), config.to_dict()
        fixed = [k for k in saved if k not in RETRAINABLE_FIELDS]
        if [saved[k] for k in fixed] != [wanted.get(k) for k in fixed]:
            raise CheckpointError(
                f"model.init {mc.init} has another config than model.preset/overrides: {_diff(saved, wanted)}"
            )
        if saved != wanted:  # the same weights, trained and decoded another way from here on
            model.config = config
            model.action_head.set_binary(config.binary_action_dims)
        return model, {"init": mc.init, **info}
    if mc.init:
        model = IVLRModel.from_backbone(mc.init.split(":", 1)[1], config)
    else:
        torch.manual_seed(cfg.seed)
        model = IVLRModel(config, build_word_tokenizer(vocabulary_texts(episodes)))
    codec_seed = cfg.seed if cfg.data.codec_seed is None else cfg.data.codec_seed
    info["codec"] = fit_codec(model, cfg.data, episodes, codec_seed, progress)
    model.action_head.set_stats(*normalisation_stats([e.actions for e in episodes]))
    model.set_state_stats(*normalisation_stats([model.state_features(e.states).numpy() for e in episodes]))
    model.env_hint = env_hint(cfg, episodes)
    return model, info


def vocabulary_texts(episodes) -> list[str]:
    """What a word-level tokenizer must spell: the demos' instructions and captions."""
    return [e.instruction for e in episodes] + [c for e in episodes for c in e.captions]


def warm_start(model, config, episodes, init: str) -> dict[str, Any]:
    """``model.init``'s model as the variant and trace reading ``config`` asks for (e.g. a
    no_trace checkpoint as a gated full model: it starts acting as the checkpoint did)."""
    before = {"variant": model.config.variant, "trace_read": model.config.trace_read}
    try:
        added = model.warm_start(config.variant, config.trace_read, vocabulary_texts(episodes))
    except ValueError as exc:
        raise CheckpointError(f"model.init {init}: {exc}") from exc
    return {"from": before, "words_added": added}


def env_hint(cfg: TrainConfig, episodes) -> dict[str, Any] | None:
    """The env the model is trained for: the evaluation env of the config, else the harness env
    the demos were collected in (at the frame size they were rendered at, with the meshes they
    were drawn with)."""
    from ivlr_gym.registration import ENV_IDS

    if cfg.eval.env:
        return {"id": cfg.eval.env, "kwargs": dict(cfg.eval.env_kwargs)}
    ids = {e.env_id for e in episodes}
    if len(ids) != 1 or next(iter(ids)) not in ENV_IDS:
        return None
    kwargs: dict[str, Any] = {}
    sizes = {e.image_size for e in episodes}
    if len(sizes) == 1 and None not in sizes:
        kwargs["image_size"] = sizes.pop()
    if next(iter(ids)).startswith("IVLR-Libero"):
        kwargs["image_convention"] = cfg.data.image_convention
        if all(e.low_poly_meshes for e in episodes):  # evaluated on the frames it learnt from
            kwargs["low_poly_meshes"] = True
    return {"id": ids.pop(), "kwargs": kwargs}


def build_dataset(cfg: TrainConfig, model, episodes, progress: bool = True, self_keyframes: bool = True) -> RowDataset:
    """Rows of ``episodes`` over their cached latents; ``self_keyframes=False``: no action row
    draws the model's own keyframe samples (the validation rows)."""
    keys = dict.fromkeys(["image", *model.config.observation_keys])
    latents = {k: LatentCache.build(model, cfg.data, episodes, k, progress) for k in keys}
    fraction = cfg.self_keyframes.fraction if self_keyframes else 0.0
    return RowDataset(model, episodes, latents, cfg.data, cfg.augment, cfg.seed, self_fraction=fraction)


def make_loader(dataset: RowDataset, cfg: TrainConfig) -> tuple[torch.utils.data.DataLoader, EpochSampler]:
    sampler = EpochSampler(len(dataset), cfg.seed)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=sampler,
        collate_fn=dataset.collate,
        num_workers=cfg.data.num_workers,
    )
    return loader, sampler


# ---- one optimiser step ----------------------------------------------------------------------
def update(model, batch, optimizer, accelerator, cfg: TrainConfig, step: int) -> dict[str, float] | None:
    """Forward + backward of one micro-batch; the optimiser steps when accumulation is complete.
    Returns the micro-batch's losses. Raises :class:`TrainingError` on a non-finite loss."""
    with accelerator.accumulate(model):
        losses = model(batch)
        total = cfg.loss.total(losses)
        bad = accelerator.gather(torch.tensor([0.0 if torch.isfinite(total) else 1.0], device=total.device))
        if bad.sum() > 0:
            values = {k: float(v.detach()) for k, v in losses.items()}
            raise TrainingError(
                f"non-finite loss at step {step} (losses {values}) on samples {batch.sample_ids[:8]}; "
                f"the last good checkpoint is {ckpt.last_checkpoint(cfg.out_dir)}; lower optim.lr or check the data"
            )
        accelerator.backward(total)
        grad_norm = None
        if accelerator.sync_gradients and cfg.optim.grad_clip > 0:
            trainable = [p for p in model.parameters() if p.requires_grad]
            if accelerator.distributed_type == "FSDP":  # accelerate takes FSDP's global norm only when
                trainable = list(model.parameters())  # given every parameter (a subset: each rank its own shard's)
            grad_norm = accelerator.clip_grad_norm_(trainable, cfg.optim.grad_clip)
            if not torch.isfinite(grad_norm):
                raise TrainingError(
                    f"non-finite gradient norm at step {step} on samples {batch.sample_ids[:8]} (the loss was "
                    f"{float(total.detach()):.4g}); the last good checkpoint is {ckpt.last_checkpoint(cfg.out_dir)}"
                )
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    out = {k: float(v.detach()) for k, v in losses.items()}
    out["total"] = float(total.detach())
    if grad_norm is not None:
        out["grad_norm"] = float(grad_norm)
    return out


# ---- the loop ----------------------------------------------------------------------------
def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, until: int | None = None) -> TrainResult:
    """Train ``cfg`` into ``cfg.out_dir``; ``resume`` continues from its ``last`` checkpoint.

    ``until`` stops (with a checkpoint) once that many steps are done, as an interruption
    would, without changing the schedule: a time-boxed run resumes into the same curve.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    before = torch.are_deterministic_algorithms_enabled()
    if cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # what deterministic cuBLAS needs
        torch.use_deterministic_algorithms(True, warn_only=True)
    main = int(os.environ.get("RANK", "0")) == 0  # under torchrun the main process holds the lock
    try:
        with writer_lock(cfg.out_dir, "training run") if main else contextlib.nullcontext():
            return _train(cfg, resume, progress, until)
    finally:
        torch.use_deterministic_algorithms(before)


def _train(cfg: TrainConfig, resume: bool, progress: bool, until: int | None) -> TrainResult:
    from accelerate import Accelerator
    from accelerate.utils import DistributedType, set_seed
    from tqdm.auto import tqdm

    out = Path(cfg.out_dir)
    mp = cfg.mixed_precision
    if mp == "auto":
        mp = "bf16" if torch.cuda.is_available() else "no"
    accelerator = Accelerator(
        cpu=not torch.cuda.is_available(),  # CPU-only: torchrun/accelerate launch give multi-process gloo DDP
        mixed_precision=mp,
        gradient_accumulation_steps=cfg.optim.grad_accum,
        log_with="tensorboard",
        project_dir=str(out),
    )
    main = accelerator.is_main_process
    if cfg.eval.env and accelerator.distributed_type == DistributedType.FSDP:
        raise TrainingError(
            "eval.env plays episodes with the whole model on the main process, which FSDP shards; set "
            "eval.env to null and evaluate the saved checkpoints with `ivlr-gym eval --policy ivlr --checkpoint DIR`"
        )
    set_seed(cfg.seed)

    last = ckpt.last_checkpoint(out) if resume else None
    state: dict[str, Any] = {"step": 0, "epoch": 0, "batches_in_epoch": 0, "samples": 0, "best": None}
    if last is not None:
        state = _check_resume(cfg, ckpt.read_state(last), accelerator.num_processes, last)
    elif main and ckpt.last_checkpoint(out) is not None:
        raise TrainingError(f"{out} already holds checkpoints; pass resume (--resume) or use another out_dir")

    episodes, held_out = split_validation(
        load_episodes(cfg.data, need_traces=cfg.model.variant != "no_trace"), cfg.data.val_demos_per_task
    )
    if last is not None:
        from ivlr_gym.model.ivlr import IVLRModel

        model, info = IVLRModel.from_pretrained(last / ckpt.MODEL_DIR), {"resumed": str(last)}
    else:
        with accelerator.main_process_first():  # one process fits the codec, the others read its cache
            model, info = build_model(cfg, episodes, progress and main)
    with accelerator.main_process_first():
        dataset = build_dataset(cfg, model, episodes, progress and main)
    self_kf = _SelfKeyframes(cfg, dataset, accelerator) if dataset.self_fraction > 0 else None
    validator = _Validator(cfg, accelerator.unwrap_model(model), held_out, dataset) if held_out and main else None
    if self_kf is not None and last is not None:
        dataset.bank = SelfKeyframeBank.load(last / ckpt.STATE_DIR)
    model.train()
    loader, sampler = make_loader(dataset, cfg)
    optimizer = make_optimizer(model, cfg.optim)
    model, optimizer, loader = accelerator.prepare(model, optimizer, loader)
    if last is not None:
        accelerator.load_state(str(last / ckpt.STATE_DIR))
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        setup = {"episodes": len(episodes), "held_out": [e.demo_id for e in held_out], **info}
        (out / "setup.json").write_text(json.dumps(setup, indent=2, default=str))
    accelerator.init_trackers("ivlr", config=_flat(cfg.to_dict()))

    steps_per_epoch = math.ceil(len(loader) / cfg.optim.grad_accum)
    total_steps = min(cfg.max_steps, cfg.max_epochs * steps_per_epoch)
    queries = cfg.data.queries_per_row * cfg.batch_size * accelerator.num_processes
    evaluator = _Evaluator(cfg) if cfg.eval.env and main else None
    stop = _StopFlag()
    history: list[dict[str, Any]] = []
    bar = tqdm(total=total_steps, initial=state["step"], disable=not (progress and main), desc="train", unit="step")
    step, epoch = state["step"], state["epoch"]
    t_log, samples_log = time.perf_counter(), 0
    try:
        while step < total_steps and not stop.requested and step != until:
            in_epoch = state["batches_in_epoch"]
            batches = accelerator.skip_first_batches(loader, in_epoch) if in_epoch else loader
            batches.set_epoch(epoch)  # accelerate's loaders count epochs themselves and re-seed the sampler
            sampler.set_epoch(epoch)
            dataset.set_epoch(epoch)
            for batch in batches:
                set_lr(optimizer, step, cfg.optim, total_steps)
                metrics = update(model, batch, optimizer, accelerator, cfg, step)
                in_epoch += 1
                samples_log += queries
                if not accelerator.sync_gradients:
                    continue
                step += 1
                state.update(step=step, epoch=epoch, batches_in_epoch=in_epoch, samples=state["samples"] + queries)
                bar.update(1)
                if step % cfg.log_every == 0 or step == total_steps:
                    dt = time.perf_counter() - t_log
                    metrics.update({f"lr/{g['name']}": g["lr"] for g in optimizer.param_groups})
                    metrics["samples_per_s"] = samples_log / dt if dt > 0 else float("nan")
                    reader = accelerator.unwrap_model(model).trace_reader
                    if reader is not None:  # how far the gated reader lets the trace in
                        metrics["reader/attention"], metrics["reader/ff"] = reader.output_norms
                    t_log, samples_log = time.perf_counter(), 0
                    accelerator.log({f"train/{k}": v for k, v in metrics.items()}, step=step)
                    history.append({"step": step, **metrics})
                    if main:
                        _append_jsonl(out / "metrics.jsonl", {"step": step, "epoch": epoch, **metrics})
                    bar.set_postfix(
                        loss=f"{metrics['total']:.4f}",
                        act=f"{metrics['action']:.4f}",
                        sps=f"{metrics['samples_per_s']:.0f}",
                    )
                if cfg.eval.env and (step % cfg.eval.every == 0 or step == total_steps):
                    if evaluator is not None:
                        state["best"] = evaluator.run(accelerator.unwrap_model(model), step, state["best"], accelerator)
                    accelerator.wait_for_everyone()
                    t_log = time.perf_counter()
                if self_kf is not None and cfg.self_keyframes.due(step):
                    stats = self_kf.refresh(accelerator.unwrap_model(model), step)
                    accelerator.log({f"self_keyframes/{k}": v for k, v in stats.items()}, step=step)
                    if main:
                        _append_jsonl(out / "self_keyframes.jsonl", {"step": step, **stats})
                    t_log = time.perf_counter()
                halt = step >= total_steps or stop.requested or step == until
                if validator is not None and (step % cfg.save_every == 0 or halt):
                    losses = validator.run(accelerator.unwrap_model(model))
                    accelerator.log({f"val/{k}": v for k, v in losses.items()}, step=step)
                    _append_jsonl(out / "val.jsonl", {"step": step, **losses})
                    t_log = time.perf_counter()
                if step % cfg.save_every == 0 or halt:
                    state.update(world_size=accelerator.num_processes, config=cfg.to_dict())
                    ckpt.save_checkpoint(
                        accelerator, model, out, step, dict(state), cfg.keep_checkpoints,
                        extra=dataset.bank.save if self_kf is not None else None,
                    )  # fmt: skip
                if halt:
                    break
            else:  # the epoch ran out
                epoch += 1
                state.update(epoch=epoch, batches_in_epoch=0)
    finally:
        bar.close()
        stop.restore()
        if evaluator is not None:
            evaluator.close()
        accelerator.end_training()
    last_path = ckpt.last_checkpoint(out)
    return TrainResult(str(out), step, str(last_path) if last_path else None, state.get("best"), history)


def _check_resume(cfg: TrainConfig, saved: dict[str, Any], world: int, where: Path) -> dict[str, Any]:
    old = saved.get("config", {})
    new = cfg.to_dict()
    diffs = []
    for key in RESUME_MUST_MATCH:
        a, b = _get(old, key), _get(new, key)
        if a != b:
            diffs.append(f"{key}: checkpoint {a!r} vs now {b!r}")
    if diffs:
        raise CheckpointError(f"cannot resume from {where}: the config differs in " + "; ".join(diffs))
    if saved.get("world_size") not in (None, world) or old.get("batch_size") != cfg.batch_size:
        warnings.warn(
            f"resuming {where} with world size {world} and batch size {cfg.batch_size} (it ran with "
            f"{saved.get('world_size')} and {old.get('batch_size')}): the data order and effective batch change",
            stacklevel=3,
        )
    return saved


def _get(d: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        d = d.get(part, {}) if isinstance(d, dict) else {}
    return d


def _diff(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    """One line per step: a torn tail (a kill mid-write) is repaired first, and lines of steps
    this record's run redoes (a resume from an earlier checkpoint) are replaced."""
    from ivlr_gym.jsonl import append_jsonl

    append_jsonl(path, record, key="step", fsync=False)


class _Evaluator:
    """``ivlr_gym.evaluate`` episodes on the validation env, logged to ``eval.jsonl`` with the
    episode seeds used; with ``eval.select="best"`` the best of them is kept as ``best/``."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.env = None

    def run(self, model, step: int, best: dict[str, Any] | None, accelerator) -> dict[str, Any] | None:
        ev = self.cfg.eval
        if self.env is None:
            self.env = make(ev.env, **ev.env_kwargs)
        model.eval()
        try:
            policy = load_entry_point(IVLR_POLICY)(model, **ev.policy_kwargs)
            result = evaluate(policy, self.env, episodes=ev.episodes, seed=ev.seed, progress=False)
        finally:
            model.train()
        rate = float(np.mean([r.success for r in result.records]))
        grasps = [r.grasp for r in result.records if r.grasp is not None]
        record = {"step": step, "success": rate, "episodes": len(result.records),
                  "grasp": float(np.mean(grasps)) if grasps else None, "select": ev.select,
                  "seed": ev.seed, "seeds": [int(r.seed) for r in result.records]}  # fmt: skip
        accelerator.log({"eval/success": rate}, step=step)
        _append_jsonl(Path(self.cfg.out_dir) / "eval.jsonl", record)
        if ev.select == "best" and (best is None or rate > best["success"]):
            ckpt.save_best(model, self.cfg.out_dir, record)
            return record
        return best

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


class _Validator:
    """Losses on the held-out demos (``data.val_demos_per_task``): the rows of one fixed epoch,
    built like the training rows (same augmentation, the training set's statistics), in eval mode."""

    MAX_ROWS = 256

    def __init__(self, cfg: TrainConfig, model, episodes, train: RowDataset) -> None:
        self.dataset = build_dataset(cfg, model, episodes, progress=False, self_keyframes=False)
        self.dataset.aux_mean, self.dataset.aux_std = train.aux_mean, train.aux_std
        self.rows = list(range(min(len(self.dataset), self.MAX_ROWS)))
        self.batch_size = cfg.batch_size

    @torch.no_grad()
    def run(self, model) -> dict[str, float]:
        was_training = model.training
        model.eval()
        try:
            sums: dict[str, float] = {}
            for i in range(0, len(self.rows), self.batch_size):
                rows = self.rows[i : i + self.batch_size]
                batch = self.dataset.collate([self.dataset[j] for j in rows])
                for k, v in model(batch).items():
                    sums[k] = sums.get(k, 0.0) + float(v) * len(rows)
        finally:
            model.train(was_training)
        return {k: v / len(self.rows) for k, v in sums.items()}


class _SelfKeyframes:
    """Refreshes the dataset's bank of self-generated keyframes (every process alike: the same
    weights and seeds give every rank the same bank, so no broadcast is needed)."""

    def __init__(self, cfg: TrainConfig, dataset: RowDataset, accelerator) -> None:
        from accelerate.utils import DistributedType

        if accelerator.distributed_type == DistributedType.FSDP:
            raise TrainingError(
                "self_keyframes samples traces with the whole model in every process, which FSDP shards; "
                "set self_keyframes.fraction=0 under FSDP"
            )
        if cfg.data.num_workers > 0:
            raise TrainingError(
                "self_keyframes updates the dataset's bank in the training process, which loader workers "
                "would not see; set data.num_workers=0 with self_keyframes.fraction > 0"
            )
        self.cfg, self.dataset = cfg, dataset
        self.frames: np.ndarray | None = None
        self.clean: list | None = None

    def refresh(self, model, step: int) -> dict[str, float]:
        if self.frames is None:
            self.frames = first_frames(model, self.cfg.data, self.dataset.episodes)
            self.clean = self.dataset.clean_keyframes()
        t0 = time.perf_counter()
        stats = self.dataset.bank.refresh(
            model, self.dataset.episodes, self.frames, self.clean, step, self.cfg.seed, self.cfg.self_keyframes.samples
        )
        stats["seconds"] = time.perf_counter() - t0
        return stats


class _StopFlag:
    """SIGTERM/SIGINT ask the loop to save and stop after the current step (a second SIGINT
    interrupts at once)."""

    def __init__(self) -> None:
        self.requested = False
        self._old = {}
        if threading.current_thread() is not threading.main_thread():
            warnings.warn(
                "training runs off the main thread, where Python cannot install signal handlers: "
                "SIGTERM/Ctrl-C will not save a checkpoint before stopping (the last periodic one stays)",
                RuntimeWarning,
                stacklevel=3,
            )
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
