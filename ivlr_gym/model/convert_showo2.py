"""Start IVLR from the released Show-o2 1.5B checkpoint (showlab/show-o2-1.5B on disk).

The checkpoint (``config.json`` + ``pytorch_model.bin``, or safetensors) holds Show-o2's whole
model: the Qwen2.5 LM (``showo.``), the dual-path image embedding, the timestep embedding and
the flow head. Every key maps onto :class:`~ivlr_gym.model.ivlr.IVLRModel` by prefix (the
modules keep Show-o2's names, see :mod:`ivlr_gym.model.showo2`); a key left over, a part the
model expects but the file lacks, or a tensor of another shape is an error that names it. What
Show-o2 has no counterpart for — the ``[ACT]`` query, state input and action head, and the
token rows of IVLR's tokens (appended after Show-o2's) — starts fresh.

The LM's configuration and tokenizer come from the Qwen2.5 directory Show-o2 was built from
(``llm_model_path`` in its config); the image latents from the Wan2.1 VAE (a diffusers
``AutoencoderKLWan`` folder).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import torch

from ivlr_gym.model.config import preset
from ivlr_gym.model.persistence import CONFIG_FILE, CheckpointError

SHOWO2_CLASS = "Showo2Qwen2_5"
SHOWO2_ADDED_TOKENS = ("<image>", "<|vid_start|>", "<|vid_end|>")
"""Appended by Show-o2 after its ``[PAD]`` pad token (``get_text_tokenizer``, qwen2_5)."""

PREFIXES: tuple[tuple[str, str], ...] = (
    ("showo.model.", "backbone."),
    ("showo.lm_head.", "lm_head."),
    ("image_embedder_gen.", "image_embedder.image_embedder_gen."),
    ("image_embedder_und.", "image_embedder.image_embedder_und."),
    ("position_embedding.", "image_embedder.position_embedding."),
    ("und_trans.", "image_embedder.und_trans."),
    ("fusion_proj.", "image_embedder.fusion_proj."),
    ("time_embed_proj.", "time_embedder.time_embed_proj."),
    ("time_embed.", "time_embedder.time_embed."),
    ("diff_proj.", "flow_head.diff_proj."),
    ("diffusion_head_a.", "flow_head.diffusion_head_a."),
    ("diffusion_head_b.", "flow_head.diffusion_head_b."),
)
"""Show-o2 key prefix → IVLRModel key prefix (first match wins)."""

SHOWO2_PARTS = tuple(dict.fromkeys(target.split(".")[0] + "." for _, target in PREFIXES))
"""IVLRModel prefixes whose every key must come from the checkpoint."""

VOCAB_KEYS = ("backbone.embed_tokens.weight", "lm_head.weight")
"""Token rows: the checkpoint fills Show-o2's rows, IVLR's rows after them start fresh."""

ROW_INIT = {"[BOS]": "<|im_start|>", "[IMG]": "<|vision_start|>", "[EOT]": "<|im_end|>"}
"""IVLR tokens whose rows start as a copy of the Show-o2 token with the same role (its sequence
opener, image opener, end of turn); IVLR's other rows start at the mean row."""

_IGNORED = re.compile(r"(rotary_emb\.inv_freq|image_position_ids)$")
"""Derived buffers some versions write; they are recomputed, not loaded."""

_WEIGHT_FILES = ("pytorch_model.bin", "model.safetensors", "diffusion_pytorch_model.safetensors")
_INDEX_FILES = ("pytorch_model.bin.index.json", "model.safetensors.index.json")


def _rename(key: str, pairs) -> str | None:
    for old, new in pairs:
        if key.startswith(old):
            return new + key[len(old) :]
    return None


def map_key(key: str) -> str | None:
    """The IVLRModel key of a Show-o2 key (None: no known prefix)."""
    return _rename(key, PREFIXES)


def read_showo2_config(folder: str | os.PathLike) -> dict[str, Any]:
    path = Path(folder) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{folder} has no {CONFIG_FILE}: pass the folder of the released Show-o2 checkpoint")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path} is not valid JSON: {exc}") from exc
    name = config.get("_class_name")
    if name not in (None, SHOWO2_CLASS):
        raise CheckpointError(f"{path} describes a {name!r}, not Show-o2's {SHOWO2_CLASS}")
    if not config.get("add_time_embeds", True):
        raise CheckpointError(f"{path}: add_time_embeds=false; IVLR's image blocks always open with a timestep token")
    return config


def read_showo2_state(folder: str | os.PathLike) -> dict[str, torch.Tensor]:
    """All tensors of the checkpoint (``.bin`` read with ``weights_only=True``, memory-mapped)."""
    folder = Path(folder)
    files = [folder / f for f in _WEIGHT_FILES if (folder / f).is_file()]
    for index in _INDEX_FILES:
        if (folder / index).is_file():
            try:
                shards = sorted(set(json.loads((folder / index).read_text())["weight_map"].values()))
            except (json.JSONDecodeError, KeyError, TypeError) as exc:
                raise CheckpointError(f"{folder / index} is not a weight index: {exc}") from exc
            files = [folder / s for s in shards]
            break
    if not files:
        raise CheckpointError(
            f"{folder} holds no Show-o2 weights: expected one of {list(_WEIGHT_FILES + _INDEX_FILES)}"
        )
    state: dict[str, torch.Tensor] = {}
    for path in files:
        try:
            if path.suffix == ".safetensors":
                from safetensors.torch import load_file

                state.update(load_file(str(path)))
            else:
                state.update(torch.load(path, map_location="cpu", weights_only=True, mmap=True))
        except Exception as exc:  # noqa: BLE001 — every reader error becomes one message naming the file
            raise CheckpointError(f"{path} is not a readable checkpoint file: {exc}") from exc
    return state


def showo2_tokenizer(llm_dir: str | os.PathLike):
    """Qwen2.5's tokenizer with Show-o2's additions (``[PAD]`` as pad, then its three tokens)
    and IVLR's after them: Qwen's and Show-o2's ids are unchanged."""
    from transformers import AutoTokenizer

    from ivlr_gym.model.tokenizer import add_ivlr_tokens

    try:
        tok = AutoTokenizer.from_pretrained(str(llm_dir), local_files_only=True)
    except (OSError, ValueError) as exc:
        raise CheckpointError(
            f"no tokenizer in {llm_dir}: pass the Qwen2.5 directory Show-o2 was built from ({exc})"
        ) from exc
    if "[PAD]" not in tok.get_vocab():
        tok.add_special_tokens({"pad_token": "[PAD]"})
    tok.pad_token = "[PAD]"
    tok.add_tokens([t for t in SHOWO2_ADDED_TOKENS if t not in tok.get_vocab()])
    showo2_vocab = len(tok)
    return add_ivlr_tokens(tok), showo2_vocab


def _count_layers(state: dict[str, torch.Tensor], prefix: str) -> int:
    found = {int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
    return max(found) + 1 if found else 0


def _tensor(state: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    if key not in state:
        import difflib

        near = difflib.get_close_matches(key, list(state), n=1)
        hint = f"; it has {near[0]!r} instead (renamed?)" if near else ""
        raise CheckpointError(f"the Show-o2 checkpoint has no {key!r} (needed to read the architecture){hint}")
    return state[key]


def architecture(
    state: dict[str, torch.Tensor], showo2_config: dict[str, Any], semantic_heads: int = 16
) -> dict[str, Any]:
    """IVLRConfig fields of the checkpoint's parts, read from its tensors' shapes (SigLIP's head
    count is not in the shapes: so400m's 16 unless told otherwise)."""
    head_dim = _tensor(state, "diffusion_head_a.0.self_attn.q_norm.weight").shape[0]
    semantic = dict(
        width=_tensor(state, "position_embedding.weight").shape[1],
        layers=_count_layers(state, "und_trans.layers."),
        heads=semantic_heads,
        intermediate=_tensor(state, "und_trans.layers.0.mlp.fc1.weight").shape[0],
        positions=_tensor(state, "position_embedding.weight").shape[0],
    )
    sequence_head = dict(
        hidden=_tensor(state, "diffusion_head_a.0.input_layernorm.weight").shape[0],
        layers=_count_layers(state, "diffusion_head_a."),
        heads=_tensor(state, "diffusion_head_a.0.self_attn.q_proj.weight").shape[0] // head_dim,
        kv_heads=_tensor(state, "diffusion_head_a.0.self_attn.k_proj.weight").shape[0] // head_dim,
        head_dim=head_dim,
        intermediate=_tensor(state, "diffusion_head_a.0.mlp.gate_proj.weight").shape[0],
        frequency_dim=_tensor(state, "time_embed.mlp.0.weight").shape[1],
    )
    patch = int(showo2_config.get("patch_size", 2))
    grid = int(showo2_config.get("image_latent_height", 27))
    return dict(semantic=semantic, sequence_head=sequence_head, patch_size=patch, grid=grid)


def llm_backbone_config(llm_dir: str | os.PathLike) -> dict[str, Any]:
    """Qwen2 shape fields of the LM directory (the vocabulary comes from the tokenizer)."""
    from ivlr_gym.model.persistence import _QWEN_SHAPE_KEYS

    path = Path(llm_dir) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{llm_dir} has no {CONFIG_FILE}: pass the Qwen2.5 directory Show-o2 was built from")
    cfg = json.loads(path.read_text())
    keep = {k: cfg[k] for k in _QWEN_SHAPE_KEYS if k in cfg and k != "vocab_size"}
    keep["tie_word_embeddings"] = False  # Show-o2 holds its own lm_head
    return keep


def load_showo2(
    cls,
    folder: str | os.PathLike,
    llm: str | os.PathLike | None = None,
    codec=None,
    vae: str | os.PathLike | None = None,
    variant: str = "full",
    semantic_heads: int = 16,
    **overrides: Any,
):
    """Build an IVLRModel with Show-o2's weights (see the module docstring); ``overrides`` are
    IVLRConfig fields (e.g. ``chunk_size``)."""
    from ivlr_gym.model.codec import WanVAECodec

    showo2_config = read_showo2_config(folder)
    llm = _llm_dir(llm, showo2_config, folder)
    state = {k: v for k, v in read_showo2_state(folder).items() if not _IGNORED.search(k)}
    unmapped = sorted(k for k in state if map_key(k) is None)
    if unmapped:
        raise CheckpointError(f"{folder}: {len(unmapped)} key(s) with no IVLR counterpart: {unmapped[:8]}")
    if codec is None:
        if vae is None:
            raise CheckpointError(
                "Show-o2 works on Wan2.1 VAE latents: pass vae=DIR, a diffusers AutoencoderKLWan folder (the "
                "released Wan2.1_VAE.pth converts with diffusers' scripts/convert_wan_to_diffusers.py)"
            )
        codec = WanVAECodec.from_pretrained(vae)
    arch = architecture(state, showo2_config, semantic_heads)
    channels = int(showo2_config.get("image_latent_dim", codec.latent_channels))
    if codec.latent_channels != channels:
        raise CheckpointError(
            f"the codec has {codec.latent_channels} latent channels, Show-o2's image_latent_dim is {channels}"
        )
    tokenizer, showo2_vocab = showo2_tokenizer(llm)
    config = preset(
        "showo2-1.5b",
        backbone=llm_backbone_config(llm),
        codec=codec.config_dict(),
        semantic=arch["semantic"],
        sequence_head=arch["sequence_head"],
        patch_size=arch["patch_size"],
        image_size=arch["grid"] * arch["patch_size"] * codec.downsample,
        variant=variant,
        **overrides,
    )
    model = cls(config, tokenizer, codec=codec)
    copy_showo2_weights(model, state, showo2_vocab, where=str(folder))
    model.eval()
    return model


def _llm_dir(llm, showo2_config: dict[str, Any], folder) -> Path:
    """The Qwen2.5 folder: ``llm``, else the checkpoint's ``llm_model_path`` when it is a local folder."""
    if llm is not None:
        return Path(llm)
    named = showo2_config.get("llm_model_path") or ""
    if named and Path(named).is_dir():
        return Path(named)
    raise CheckpointError(
        f"{folder}: pass llm=DIR, the local Qwen2.5-1.5B(-Instruct) folder Show-o2 was built from (its config and "
        f"tokenizer); the checkpoint names {named!r}, which is not a local folder, and nothing is downloaded"
    )


def copy_showo2_weights(model, state: dict[str, torch.Tensor], showo2_vocab: int, where: str = "checkpoint") -> None:
    """Copy every Show-o2 tensor into ``model``; refuse unknown, missing or mis-shaped keys."""
    target = model.state_dict()
    mapped = {map_key(k): (k, v) for k, v in state.items()}
    unknown = sorted(src for dst, (src, _) in mapped.items() if dst not in target)
    missing = sorted(k for k in target if k.startswith(SHOWO2_PARTS) and k not in mapped)
    wrong = []
    for dst, (src, value) in mapped.items():
        if dst not in target:
            continue
        want = tuple(target[dst].shape)
        if dst in VOCAB_KEYS:
            want = (showo2_vocab, *want[1:])
        if tuple(value.shape) != want:
            wrong.append(f"{src}: file {tuple(value.shape)} vs model {want}")
    problems = [
        f"unknown to the model {unknown[:8]}" if unknown else "",
        f"missing from the file {[_source_key(k) for k in missing[:8]]}" if missing else "",
        f"wrong shapes {wrong[:8]}" if wrong else "",
    ]
    if any(problems):
        raise CheckpointError(f"{where} does not match Show-o2's layout: " + "; ".join(p for p in problems if p))
    vocab = model.tokenizer.get_vocab()
    twins = {
        vocab[a]: vocab[b] for a, b in ROW_INIT.items() if a in vocab and vocab.get(b, showo2_vocab) < showo2_vocab
    }
    with torch.no_grad():
        for dst, (_, value) in mapped.items():
            param = target[dst]
            if dst in VOCAB_KEYS:
                param[:showo2_vocab].copy_(value)
                param[showo2_vocab:] = value.float().mean(0).to(param.dtype)
                for row, source in twins.items():
                    param[row] = value[source]
            else:
                param.copy_(value)


def _source_key(model_key: str) -> str:
    """The Show-o2 key an IVLRModel key comes from (for messages)."""
    return _rename(model_key, [(target, source) for source, target in PREFIXES]) or model_key
