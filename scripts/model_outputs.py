"""Record, or compare against a recording, what IVLR models compute: the shipped checkpoints
and two seeded tiny models (token and sequence flow heads, saved once by ``record``).

Why: a refactor of the model's modules must leave every loaded checkpoint's losses, gradients
(in parameter order, which resumed optimiser states depend on), traces and actions bit-identical.

    python scripts/model_outputs.py record OUT_DIR    # before the change
    python scripts/model_outputs.py compare OUT_DIR   # after it: exits 1 on any difference
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from ivlr_gym.model.config import preset
from ivlr_gym.model.ivlr import IVLRModel, TraceSample
from ivlr_gym.model.sequence import Context
from ivlr_gym.model.tokenizer import build_word_tokenizer

ROOT = Path(__file__).resolve().parents[1]
WORDS = ["push", "the", "cube", "to", "goal", "move", "gripper"]
SEQUENCE = dict(
    image_embedder="dual_path",
    flow_head_type="sequence",
    semantic=dict(width=24, layers=1, heads=2, intermediate=40, positions=16),
    sequence_head=dict(hidden=48, layers=2, heads=4, kv_heads=2, head_dim=12, intermediate=96, frequency_dim=16),
    time_shift=3.0,
)


def _seeded_model(tmp: Path, name: str, **overrides) -> Path:
    """A fresh model with every tensor random (zero-initialised heads would hide differences)."""
    torch.manual_seed(0)
    model = IVLRModel(preset("tiny", **overrides), build_word_tokenizer([" ".join(WORDS)]))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.05 * torch.randn(p.shape, generator=g))
    return model.save_pretrained(tmp / name)


def _folders(out: Path, create: bool) -> dict[str, Path]:
    folders = {f"{p.parent.name}/{p.name}": p for p in sorted((ROOT / "checkpoints").glob("*/*")) if p.is_dir()}
    for name, overrides in (("seeded/token", {}), ("seeded/sequence", SEQUENCE)):
        folder = out / name
        if create:
            _seeded_model(out, name, **overrides)
        folders[name] = folder
    return folders


def _sample(model: IVLRModel, seed: int) -> TraceSample:
    rng = np.random.default_rng(seed)
    cfg = model.config

    def img():
        return rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)

    return TraceSample(
        "push the cube to the goal", img(), ["move the gripper", "push the cube"], [img(), img()],
        obs={k: img() for k in cfg.observation_keys}, state=rng.normal(size=cfg.state_dim).astype(np.float32),
        actions=rng.normal(size=(cfg.chunk_size - 2, cfg.action_dim)).astype(np.float32),
    )  # fmt: skip


def outputs(folder: Path) -> dict[str, object]:
    torch.manual_seed(0)
    model = IVLRModel.from_pretrained(folder)
    samples = [_sample(model, 0), _sample(model, 1)]
    losses = model.compute_losses(samples, generator=torch.Generator().manual_seed(0))
    losses["total"].backward()
    out: dict[str, object] = {f"loss/{k}": v.detach() for k, v in losses.items()}
    out["grads"] = [p.grad.clone() if p.grad is not None else None for p in model.parameters()]
    out["groups"] = {k: [tuple(p.shape) for p in v] for k, v in model.param_groups().items()}
    out["names"] = [n for n, _ in model.named_parameters()]
    out["state"] = sorted(model.state_dict())
    model.zero_grad(set_to_none=True)
    s = samples[0]
    for temperature in (0.0, 1.0):
        trace, cache = model.generate_trace(
            s.instruction, s.obs0, temperature=temperature, generator=torch.Generator().manual_seed(2)
        )
        key = f"t{temperature}"
        out[f"{key}/captions"] = [st.caption for st in trace.stages]
        out[f"{key}/keyframes"] = [st.keyframe for st in trace.stages]
        out[f"{key}/cached"] = model.decode_actions(cache, s.obs, s.state)
    ctx = Context(s.instruction, s.obs0, s.captions, s.keyframes, obs=s.obs, state=s.state)
    out["prefix"] = model.decode_actions(model.build_prefix(ctx), s.obs, s.state)
    out["uncached"] = model.decode_actions_uncached(ctx)
    return out


def _equal(a, b) -> bool:
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if torch.is_tensor(a):
        return torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def _today(names: list[str]) -> list[str]:
    """Recorded parameter/buffer names as this version calls them (``LEGACY_KEYS``), in order."""
    from ivlr_gym.model.persistence import rename_legacy_keys

    return [next(iter(rename_legacy_keys({n: None}))) for n in names]


def main(argv: list[str]) -> int:
    mode, out = argv[0], Path(argv[1])
    folders = _folders(out, create=mode == "record")
    results = {name: outputs(folder) for name, folder in folders.items()}
    if mode == "record":
        torch.save(results, out / "outputs.pt")
        print(f"recorded {len(results)} models in {out / 'outputs.pt'}")
        return 0
    recorded = torch.load(out / "outputs.pt", weights_only=False)
    bad = []
    for name, got in results.items():
        want = recorded[name]
        want["names"], want["state"] = _today(want["names"]), sorted(_today(want["state"]))  # moved tensors
        diff = [k for k in want if not _equal(want[k], got[k])]
        print(f"{name}: {'identical' if not diff else 'DIFFERENT ' + str(diff)}")
        bad += diff
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
