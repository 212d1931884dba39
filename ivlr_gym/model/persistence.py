"""Saving and loading IVLR models, transformers-style: ``config.json`` + ``model.safetensors``
+ tokenizer files in one folder; local Qwen2 directories as a starting backbone.

Every way a folder can be wrong — a missing file, unreadable weights, tensors of other
shapes, a checkpoint of another variant — raises :class:`CheckpointError` naming the file and
the mismatch, before any weight is copied into a model. Tensors that moved to another module
since a folder was written load under their new names (:data:`LEGACY_KEYS`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ivlr_gym.errors import IVLRError
from ivlr_gym.model.config import IVLRConfig

if TYPE_CHECKING:
    from ivlr_gym.model.ivlr import IVLRModel

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TOKENIZER_FILE = "tokenizer.json"
FORMAT = 3
"""2: the state normalisation buffers and the ``[MASK]`` token were added. 3: the action
statistics moved into the action head and the token head's timestep MLP took the one name
both flow heads' time embedders have (:data:`LEGACY_KEYS`)."""
READS = (2, 3)
"""Formats this version loads: format 2 through :func:`rename_legacy_keys`."""
LEGACY_KEYS = (
    ("action_mean", "action_head.mean"),
    ("action_std", "action_head.std"),
    ("time_in.", "time_embedder."),
)
"""(format 2's name or name prefix, today's) of every tensor that has moved. Applied on every
load — :func:`load_pretrained`, and ``IVLRModel.load_state_dict`` through a pre-hook (the
training state a run resumes from) — so old checkpoints and result folders load and resume."""

_QWEN_SHAPE_KEYS = (
    "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads",
    "max_position_embeddings", "rms_norm_eps", "rope_theta", "vocab_size", "tie_word_embeddings",
)  # fmt: skip


class CheckpointError(IVLRError, ValueError):
    """A checkpoint folder that cannot be loaded (missing file, corrupt weights, mismatch)."""


def save_pretrained(model: "IVLRModel", folder: str | os.PathLike, state_dict: dict | None = None) -> Path:
    """``state_dict``: the full weights when the module holds only a shard (FSDP), as
    ``accelerator.get_state_dict`` gathers them."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "ivlr": model.config.to_dict(),
        "backbone": model.backbone.config.to_dict(),
        "codec": model.codec.config_dict(),
        "action_mean": model.action_head.mean.tolist(),
        "action_std": model.action_head.std.tolist(),
        "env": model.env_hint,
        "format": FORMAT,
    }
    (folder / CONFIG_FILE).write_text(json.dumps(meta, indent=2, default=str))
    source = model.state_dict() if state_dict is None else state_dict
    state = {k: v.detach().cpu().contiguous() for k, v in source.items()}
    if model.tied_lm_head:  # safetensors stores no shared tensors; it is re-tied on load
        state.pop("lm_head.weight", None)
    save_file(state, str(folder / WEIGHTS_FILE), metadata={"format": "pt"})
    model.tokenizer.save_pretrained(str(folder))
    return folder


def read_config(folder: str | os.PathLike) -> tuple[dict[str, Any], IVLRConfig]:
    """The raw ``config.json`` of a checkpoint and its :class:`IVLRConfig`."""
    folder = Path(folder)
    for name in (CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE):
        if not (folder / name).exists():
            raise CheckpointError(f"checkpoint {folder} has no {name}; save it with IVLRModel.save_pretrained")
    try:
        meta = json.loads((folder / CONFIG_FILE).read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{folder / CONFIG_FILE} is not an IVLR config: not JSON ({exc})") from exc
    _check_required(meta, folder / CONFIG_FILE)
    try:
        config = IVLRConfig.from_dict(meta["ivlr"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / CONFIG_FILE} is not an IVLR config: {exc}") from exc
    if meta.get("format", 1) not in READS:
        raise CheckpointError(
            f"{folder / CONFIG_FILE} has checkpoint format {meta.get('format', 1)}, this version reads {READS}; "
            "retrain or convert it with the ivlr-gym version that wrote it"
        )
    return meta, config


REQUIRED = ("ivlr", "backbone", "codec")
"""Sections of a checkpoint's ``config.json`` without which no model can be built."""
REQUIRED_IVLR = ("variant", "observation_keys")
"""``ivlr`` fields that decide the model's behaviour but not its weights' shapes: a default in
their place would load a no_trace checkpoint as ``full``, or drop the wrist camera, silently."""


def _check_required(meta: Any, where: Path) -> None:
    if not isinstance(meta, dict):
        raise CheckpointError(f"{where} is not an IVLR checkpoint config (a JSON object), got {type(meta).__name__}")
    missing = [k for k in REQUIRED if not isinstance(meta.get(k), dict)]
    if not missing:
        missing = [f"ivlr.{k}" for k in REQUIRED_IVLR if k not in meta["ivlr"]]
    if missing:
        raise CheckpointError(
            f"{where} has no {', '.join(missing)}: the checkpoint does not say what model it is "
            "(no default stands in for it); save it again with IVLRModel.save_pretrained"
        )


def load_pretrained(cls: type["IVLRModel"], folder: str | os.PathLike, variant: str | None = None) -> "IVLRModel":
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    from transformers import Qwen2Config, Qwen2Model

    from ivlr_gym.model.codec import build_codec
    from ivlr_gym.model.tokenizer import load_tokenizer

    folder = Path(folder)
    meta, config = read_config(folder)
    if variant is not None and variant != config.variant:
        raise CheckpointError(
            f"{folder / CONFIG_FILE} is a {config.variant!r} checkpoint, but variant {variant!r} was asked for"
        )
    tokenizer = load_tokenizer(folder)
    qcfg = Qwen2Config(**{k: v for k, v in meta["backbone"].items() if k not in ("transformers_version",)})
    qcfg._attn_implementation = "sdpa"
    model = cls(config, tokenizer, codec=build_codec(meta["codec"]), backbone=Qwen2Model(qcfg))
    try:
        state = load_file(str(folder / WEIGHTS_FILE))
    except (SafetensorError, OSError, RuntimeError) as exc:
        raise CheckpointError(f"{folder / WEIGHTS_FILE} is not a readable safetensors file: {exc}") from exc
    rename_legacy_keys(state)
    check_state(model, state, folder / WEIGHTS_FILE)
    model.load_state_dict(state, strict=not model.tied_lm_head)
    model.env_hint = meta.get("env")
    model.eval()
    return model


def rename_legacy_keys(state: dict[str, torch.Tensor], prefix: str = "") -> dict[str, torch.Tensor]:
    """Rename, in place, the keys after ``prefix`` that :data:`LEGACY_KEYS` lists to today's names."""
    for key in list(state):
        for old, new in LEGACY_KEYS:
            if key.startswith(prefix + old):
                state[prefix + new + key[len(prefix + old) :]] = state.pop(key)
    return state


def check_state(model: torch.nn.Module, state: dict[str, torch.Tensor], where: Path | str) -> None:
    """Raise :class:`CheckpointError` unless ``state`` has exactly the model's keys and shapes."""
    expected = model.state_dict()
    if getattr(model, "tied_lm_head", False):
        expected.pop("lm_head.weight")
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in state and state[k].shape != expected[k].shape
    ]
    nonfinite = [
        k for k in expected if k in state and state[k].is_floating_point() and not torch.isfinite(state[k]).all()
    ]
    problems = [
        f"missing {missing[:5]}" if missing else "",
        f"unexpected {unexpected[:5]}" if unexpected else "",
        f"wrong shapes {wrong[:5]}" if wrong else "",
        f"non-finite values in {nonfinite[:5]}" if nonfinite else "",
    ]
    if any(problems):
        raise CheckpointError(f"{where} does not match its config: " + "; ".join(p for p in problems if p))


def load_backbone(cls: type["IVLRModel"], path: str | os.PathLike, config: IVLRConfig, codec=None) -> "IVLRModel":
    from transformers import Qwen2ForCausalLM

    from ivlr_gym.model.tokenizer import load_tokenizer

    path = Path(path)
    if not (path / CONFIG_FILE).exists():
        raise CheckpointError(f"{path} is not a Hugging Face model directory (no {CONFIG_FILE})")
    tokenizer = load_tokenizer(path)
    lm = Qwen2ForCausalLM.from_pretrained(str(path), local_files_only=True, attn_implementation="sdpa")
    lm.resize_token_embeddings(len(tokenizer))
    backbone_cfg = {k: v for k, v in lm.config.to_dict().items() if k in config.backbone or k in _QWEN_SHAPE_KEYS}
    config = IVLRConfig.from_dict({**config.to_dict(), "backbone": backbone_cfg})
    model = cls(config, tokenizer, codec=codec, backbone=lm.model)
    if not model.tied_lm_head:
        model.lm_head.weight.data.copy_(lm.lm_head.weight.data)
    return model
