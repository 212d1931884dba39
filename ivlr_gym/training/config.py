"""The training configuration: one dataclass tree, YAML/JSON files, ``a.b=value`` overrides.

Defaults are the paper's Appendix B recipe (AdamW β = (0.9, 0.95), ε = 1e-8, weight decay
1e-8, clipping 1.0, accumulation 1; learning rates 1e-5 backbone / 1e-4 action model /
2.5e-5 the rest, 5 k warm-up then cosine to 1e-6; 100 k steps or 100 epochs; save every 5 k,
evaluate every 100, log every 10 steps; loss scales 0.1 reasoning / 1.0 action). They fit a
pretrained 1.5 B model; a tiny model trained from scratch needs larger rates — the shipped
recipe (``configs/``) says which it changes and why.

Example:
    >>> cfg = TrainConfig.from_dict({"optim": {"lr": 1e-3}})
    >>> cfg = apply_overrides(cfg, ["optim.warmup_steps=100", "model.variant=no_trace"])
    >>> cfg.optim.lr, cfg.optim.warmup_steps, cfg.model.variant
    (0.001, 100, 'no_trace')
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ivlr_gym.images import IMAGE_CONVENTIONS  # one definition for envs, training and data
from ivlr_gym.model.ivlr import LossWeights
from ivlr_gym.training.augment import AugmentConfig
from ivlr_gym.training.self_keyframes import SelfKeyframeConfig


@dataclass
class DataConfig:
    demos: str = ""
    """LIBERO-layout HDF5 file of demonstrations (ours or the original LIBERO files)."""
    traces: str | None = None
    """Pseudo-traces (``traces.jsonl``); default: beside ``demos``. Not needed by ``no_trace``."""
    image_convention: str = "upright"
    """Orientation of the env the policy will act in; every file's frames are converted to it."""
    queries_per_row: int = 8
    """Action queries packed behind one shared context (reasoning : action samples = 1 : this)."""
    reasoning_fraction: float = 0.5
    """Fraction of rows whose trace is a reasoning target (L_text, L_flow); the others carry the
    augmented trace as context only."""
    reasoning_actions: bool = True
    """Reasoning rows carry action queries too. Those queries see the demo's clean keyframes —
    no trace noise, masking, shift or self-keyframe sample reaches a reasoning row — so a trace
    variant then learns half its actions from frames it never meets at inference. False: only
    context rows carry action queries (half as many action samples per batch)."""
    demo_ids: list[str] | None = None
    """Train on these demos only (default: all)."""
    val_demos_per_task: int = 0
    """Demos of each task (each instruction) held out of training, the last ones in id order;
    the model's losses on them are logged as ``val/*`` (``val.jsonl``) at every checkpoint —
    whether the model is big enough for the data, or too big for it. 0: none held out."""
    hold_last_action: bool = False
    """Action chunks that run past a demo's end repeat its last action and count in L_action (as
    diffusion policy's sequence sampler pads), instead of being left out. Collected demos end on
    the step that first succeeds; where that step is the release (StackCube: success needs the
    cube let go), only one action per demo opens the gripper. Measured there, this alone did not
    teach the release; demos collected with ``--after-success`` add the steps after it
    (docs/results.md)."""
    aux_targets: list[str] = field(default_factory=list)
    """Privileged per-step keys of the demos (``objects/cubeA/pos``) the auxiliary head regresses
    from each action query, minus ``aux_origin``: supervision, at training time only, of where
    the objects are (``IVLRConfig.aux_dim`` follows their width). Empty: no auxiliary loss."""
    aux_origin: str | None = "tcp_pos"
    """Privileged key subtracted from every ``aux_targets`` entry (the hand: targets become the
    offsets the arm must travel); None: the targets as recorded."""
    lerobot_mapping: str | dict | None = None
    """For a LeRobotDataset ``demos`` folder: the name of a known feature mapping
    (:data:`ivlr_gym.data.io.lerobot.KNOWN_MAPPINGS`) or a dict of :class:`LeRobotMapping` fields;
    None detects it from the feature names."""
    cache_dir: str | None = None
    """Latent cache folder (default: ``<demos>.ivlr-cache`` beside the file)."""
    num_workers: int = 0
    codec_fit_steps: int = 3000
    """Steps of fitting the small codec on the demo frames (tiny preset; cached)."""
    codec_fit_frames: int = 20000
    codec_fit_batch: int = 64
    codec_fit_lr: float = 1e-3
    codec_seed: int | None = None
    """Seed of the small codec's initialisation and fit (default: the run's ``seed``). Training
    replicates over seeds set it to one value, so every seed trains on the same latents."""

    def __post_init__(self) -> None:
        if self.image_convention not in IMAGE_CONVENTIONS:
            raise ValueError(f"data.image_convention={self.image_convention!r}; choose one of {IMAGE_CONVENTIONS}")
        if self.queries_per_row < 1:
            raise ValueError(f"data.queries_per_row must be >= 1, got {self.queries_per_row}")
        if not 0.0 <= self.reasoning_fraction <= 1.0:
            raise ValueError(f"data.reasoning_fraction must be in [0, 1], got {self.reasoning_fraction}")
        if self.val_demos_per_task < 0:
            raise ValueError(f"data.val_demos_per_task must be >= 0, got {self.val_demos_per_task}")


@dataclass
class ModelConfig:
    preset: str = "tiny"
    variant: str = "full"
    overrides: dict[str, Any] = field(default_factory=dict)
    """IVLRConfig fields that differ from the preset (e.g. ``observation_keys``)."""
    init: str | None = None
    """Start from a saved IVLR checkpoint folder, or ``backbone:DIR`` for a local Qwen2 directory."""


@dataclass
class OptimConfig:
    lr: float = 2.5e-5
    """Base learning rate: image/time interfaces, LM and flow heads."""
    backbone_lr: float = 1e-5
    action_lr: float = 1e-4
    """State input, ``[ACT]`` query and action head."""
    min_lr: float = 1e-6
    warmup_steps: int = 5000
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-8
    grad_clip: float = 1.0
    grad_accum: int = 1

    def __post_init__(self) -> None:
        self.betas = tuple(self.betas)
        if self.grad_accum < 1:
            raise ValueError(f"optim.grad_accum must be >= 1, got {self.grad_accum}")
        for name in ("lr", "backbone_lr", "action_lr"):
            if getattr(self, name) < self.min_lr:
                raise ValueError(f"optim.{name}={getattr(self, name)} is below optim.min_lr={self.min_lr}")


SELECTIONS = ("last", "best")
"""Which model a run folder stands for (``eval.select``)."""

MIN_VALIDATION_EPISODES = 30
"""Episodes a best-checkpoint pick needs at least: a best-of-10-episodes pick regressed from
40 % at selection to 22 % on 50 fresh episodes (PushCube, 2026-12)."""

REPORT_SEED = 0
"""Base seed of the reported evaluations (``ivlr-gym eval`` and ``compare_baselines.py``
default ``--seed 0``); validation episodes must come from another base seed."""


@dataclass
class TrainEvalConfig:
    env: str | None = None
    """Harness env id evaluated during training (None: no evaluation)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    episodes: int = 5
    every: int = 100
    """Evaluate every this many optimiser steps (and at the end)."""
    seed: int = 1000
    """Base seed of the validation episodes (episode seeds derive from it, the task and the
    episode index), apart from the report's (:data:`REPORT_SEED`)."""
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    """``IVLRPolicy`` arguments (e.g. ``n_action_steps``)."""
    select: str = "last"
    """What the run folder stands for: ``last`` (the last checkpoint; evaluations only log) or
    ``best`` (``best/``, the best evaluation, which then needs ``episodes`` >= 30 on a base
    seed other than the report's). ``last`` is the default: the best of a few small evaluations
    is a biased pick."""

    def __post_init__(self) -> None:
        if self.select not in SELECTIONS:
            raise ValueError(f"eval.select={self.select!r}; choose one of {SELECTIONS}")
        if self.episodes < 1:
            raise ValueError(f"eval.episodes must be >= 1, got {self.episodes}")
        if self.select == "best":
            if not self.env:
                raise ValueError("eval.select='best' needs a validation env: set eval.env, or use eval.select=last")
            if self.episodes < MIN_VALIDATION_EPISODES:
                raise ValueError(
                    f"eval.select='best' with eval.episodes={self.episodes}: picking the best of fewer than "
                    f"{MIN_VALIDATION_EPISODES} episodes selects noise; set eval.episodes>={MIN_VALIDATION_EPISODES} "
                    "or eval.select=last"
                )
            if self.seed == REPORT_SEED:
                raise ValueError(
                    f"eval.select='best' with eval.seed={self.seed}, the reported evaluations' base seed: the pick "
                    "would be scored on the episodes it was picked on; set eval.seed to another value (e.g. 1000)"
                )


@dataclass
class TrainConfig:
    out_dir: str = "runs/train"
    seed: int = 0
    batch_size: int = 32
    """Rows per process and micro-step (each packs ``data.queries_per_row`` action samples)."""
    max_steps: int = 100_000
    max_epochs: int = 100
    save_every: int = 5000
    log_every: int = 10
    keep_checkpoints: int = 2
    """Step checkpoints kept besides ``last`` and ``best`` (0: keep all)."""
    mixed_precision: str = "auto"
    """``auto`` (bf16 on a GPU, fp32 on the CPU), ``no``, ``bf16`` or ``fp16``."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    deterministic: bool = True
    """``torch.use_deterministic_algorithms`` (warn-only): reruns and resumes are bit-identical.
    Measured here at no cost in step time; without it parallel index-adds differ by ~1e-6."""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    self_keyframes: SelfKeyframeConfig = field(default_factory=SelfKeyframeConfig)
    """Action rows that condition on the model's own sampled keyframes (off by default)."""
    eval: TrainEvalConfig = field(default_factory=TrainEvalConfig)

    def __post_init__(self) -> None:
        if self.mixed_precision not in ("auto", "no", "bf16", "fp16"):
            raise ValueError(f"mixed_precision={self.mixed_precision!r}; choose auto, no, bf16 or fp16")
        for name in ("batch_size", "max_steps", "save_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval.policy_kwargs:  # now, not at the first evaluation thousands of steps in
            from ivlr_gym.entry_points import IVLR_POLICY, load_entry_point
            from ivlr_gym.errors import check_kwargs, check_types

            policy = load_entry_point(IVLR_POLICY)
            check_kwargs(policy, self.eval.policy_kwargs, "eval.policy_kwargs")
            check_types(policy, self.eval.policy_kwargs, "eval.policy_kwargs")
        if self.eval.env:  # the validation env is made at the first evaluation: its kwargs are checked now
            from ivlr_gym.registration import check_make_kwargs

            check_make_kwargs(self.eval.env, self.eval.env_kwargs, "eval.env_kwargs")

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        return _build(cls, data, "")

    @classmethod
    def from_file(cls, path: str | Path) -> "TrainConfig":
        """A YAML (``.yaml``/``.yml``) or JSON file holding any subset of the fields."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"training config {path} does not exist")
        text = path.read_text()
        try:
            data = (yaml_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)) or {}
        except ValueError as exc:  # JSONDecodeError
            raise ValueError(f"{path} is not valid JSON: {exc}") from exc
        except Exception as exc:
            if type(exc).__module__.startswith("yaml"):
                raise ValueError(f"{path} is not valid YAML: {exc}") from exc
            raise
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a training config is a mapping of fields, got {type(data).__name__}")
        return cls.from_dict(data)


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"config section {where or 'root'!r} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(
            f"unknown config field(s) {[where + u for u in unknown]}; known: {sorted(where + n for n in names)}"
        )
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        kwargs[key] = (
            _build(hint, value, f"{where}{key}.")
            if dataclasses.is_dataclass(hint)
            else _convert(hint, value, where + key)
        )
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a __post_init__ comparing what the hints cannot say (e.g. Any)
        raise ValueError(f"config section {where.rstrip('.') or 'root'!r}: {exc}") from exc


RANGES: dict[str, tuple[float | None, float | None]] = {
    "seed": (0, None), "batch_size": (1, None), "max_steps": (1, None), "max_epochs": (1, None),
    "save_every": (1, None), "log_every": (1, None), "keep_checkpoints": (0, None), "threads": (1, None),
    "data.num_workers": (0, None), "data.codec_fit_steps": (0, None), "data.codec_fit_frames": (1, None),
    "data.codec_fit_batch": (1, None), "data.codec_seed": (0, None),
    "optim.lr": (0, None), "optim.backbone_lr": (0, None), "optim.action_lr": (0, None), "optim.min_lr": (0, None),
    "optim.warmup_steps": (0, None), "optim.eps": (0, None), "optim.weight_decay": (0, None),
    "optim.grad_clip": (0, None),
    "eval.every": (1, None), "eval.seed": (0, None),
}  # fmt: skip
"""Inclusive bounds (None: open) of the numeric fields, checked by :func:`_convert` (the
dataclasses' own ``__post_init__`` checks the relations between fields)."""


def _convert(hint: Any, value: Any, name: str) -> Any:
    """``value`` as the field's declared type: YAML text that reads as a number (``5e-4``, which
    YAML 1.1 leaves a string; ``"6"``) becomes the number, an integral float an int; anything
    else that does not fit is a ValueError naming the field, the value and the type."""
    try:
        out = _as(hint, value)
    except (TypeError, ValueError):
        raise ValueError(f"config field {name}={value!r}: expected {_describe_type(hint)}") from None
    lo, hi = RANGES.get(name, (None, None))
    if isinstance(out, (int, float)) and not isinstance(out, bool):
        if (lo is not None and out < lo) or (hi is not None and out > hi):
            bounds = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise ValueError(f"config field {name}={value!r}: must be {bounds}")
    return out


def _as(hint: Any, value: Any) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or hint is object:
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        members = [a for a in args if a is not type(None)]
        for a in members:  # the member the value already is, before any conversion
            if _is(a, value):
                return _as(a, value)
        for a in members:
            try:
                return _as(a, value)
            except (TypeError, ValueError):
                continue
        raise ValueError(value)
    if hint is type(None):
        if value is None:
            return None
        raise ValueError(value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "false"):
            return value.strip().lower() == "true"
        raise ValueError(value)
    if hint is int:
        if isinstance(value, bool):
            raise ValueError(value)
        if isinstance(value, int):
            return value
        number = float(value) if isinstance(value, (str, float)) else None
        if number is None or not number.is_integer():
            raise ValueError(value)
        return int(number)
    if hint is float:
        if isinstance(value, bool):
            raise ValueError(value)
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            return float(value)
        raise ValueError(value)
    if hint is str:
        if isinstance(value, str):
            return value
        raise ValueError(value)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ValueError(value)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ValueError(value)
            return tuple(_as(a, v) for a, v in zip(args, value))
        item = args[0] if args else Any
        items = [_as(item, v) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ValueError(value)
        return value
    return value  # a type the hints do not spell out: the dataclass checks it


def _is(hint: Any, value: Any) -> bool:
    base = typing.get_origin(hint) or hint
    if base is float:
        return isinstance(value, float)
    if base in (int, bool, str, list, tuple, dict):
        return isinstance(value, base) and not (base is int and isinstance(value, bool))
    return False


def _describe_type(hint: Any) -> str:
    text = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(hint)
    if text:
        return text
    return str(hint).replace("typing.", "").replace("NoneType", "null")


def yaml_load(text: str) -> Any:
    """``yaml.safe_load`` that reads ``5e-4`` and ``1e5`` as numbers (YAML 1.2; PyYAML follows
    YAML 1.1, which needs a dot in a float: ``5.0e-4``)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:\d[\d_]*(?:\.\d*)?|\.\d+)[eE][-+]?\d+$"),
        list("-+0123456789."),
    )
    return yaml.load(text, Loader=Loader)


def apply_overrides(config: TrainConfig, overrides: Sequence[str]) -> TrainConfig:
    """``["optim.lr=1e-3", "data.demos=demos/x.hdf5"]`` → a new config (values parsed as YAML)."""
    data = config.to_dict()
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} is not key=value (e.g. optim.lr=1e-4)")
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"override {item!r}: {part!r} is not a config section")
            node = node[part]
        if parts[-1] not in node and not (len(parts) > 2 and parts[-2] in ("overrides", "env_kwargs", "policy_kwargs")):
            raise ValueError(f"override {item!r}: unknown field {key!r}; known here: {sorted(node)}")
        try:
            node[parts[-1]] = yaml_load(raw)
        except Exception as exc:
            raise ValueError(f"override {item!r}: the value is not YAML ({exc})") from exc
    return TrainConfig.from_dict(data)
