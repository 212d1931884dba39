"""Where a checkpoint's action queries look: per backbone layer, the share of each [ACT]
position's attention (mean over heads) that goes to the shared prefix (instruction, o_0 and the
trace) and to the query's own live camera frames, on context rows of its training data.

A diagnostic for issue 18: StackCube's full policy acts worse than no_trace on the same live
frames whether or not its trace is there at evaluation; this shows how much of its attention the
prefix takes. Rows are context rows as training draws them (the demos' keyframes under the
config's augmentation; no self-sampled keyframes), teacher-forced.

    python scripts/attention_share.py checkpoints/stackcube_noroute/full --rows 64
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ivlr_gym.model.ivlr import IVLRModel
from ivlr_gym.model.sequence import KIND_ACT, KIND_IMAGE, SHARED, attention_bias
from ivlr_gym.training.config import TrainConfig, apply_overrides
from ivlr_gym.training.data import load_episodes
from ivlr_gym.training.loop import build_dataset


def attention_shares(checkpoint: str, rows: int, overrides: list[str], config: str | None = None) -> dict:
    config_file = Path(config) if config else Path(checkpoint) / "train_config.json"
    if not config_file.is_file():
        raise SystemExit(f"no train config at {config_file}: pass --config RUN/train_config.json of its training run")
    cfg = apply_overrides(TrainConfig.from_dict(json.loads(config_file.read_text())), overrides)
    cfg.self_keyframes.fraction = 0.0  # the demos' own keyframes: no bank to build
    model = IVLRModel.from_pretrained(checkpoint).eval()
    dataset = build_dataset(cfg, model, load_episodes(cfg.data, cfg.model.variant != "no_trace"), progress=False)
    stride = max(1, len(dataset) // (2 * rows))
    picked = [i for i in range(0, len(dataset), stride) if not dataset.plan(i).reasoning][:rows]
    batch = dataset.collate([dataset[i] for i in picked]).to(model.device)
    with torch.no_grad():
        embeds = model.embed(batch)
        reference = model.run(embeds, batch)  # the model's own (sdpa) pass
        model.backbone.set_attn_implementation("eager")  # sdpa returns no attention weights
        bias = attention_bias(model.attention_allowed(batch), embeds.dtype)
        out = model.backbone(
            inputs_embeds=embeds,
            attention_mask={"full_attention": bias},
            position_ids=batch.position,
            output_attentions=True,
        )
    if not torch.allclose(out.last_hidden_state, reference, atol=1e-4):
        raise SystemExit("the eager pass differs from the model's own: the attention weights would not be its own")
    act = batch.kind == KIND_ACT
    row_of = act.nonzero()[:, 0]  # the row of each [ACT] position
    shared = (batch.segment == SHARED) & batch.valid
    prefix = shared[row_of].float()
    live = ((batch.kind == KIND_IMAGE) & (batch.segment != SHARED))[row_of].float()  # only its own are visible
    layers = []
    for weights in out.attentions:  # (B, heads, L, L)
        w = weights.mean(1)[act]
        layers.append(
            {
                "prefix": round(float((w * prefix).sum(-1).mean()), 3),
                "live_frames": round(float((w * live).sum(-1).mean()), 3),
            }
        )
    return {
        "checkpoint": checkpoint,
        "rows": len(picked),
        "prefix_positions": round(float(shared.sum(1).float().mean()), 1),
        "layers": layers,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint folder with its train_config.json")
    parser.add_argument("--rows", type=int, default=64, help="context rows to average over")
    parser.add_argument("--config", help="its train_config.json (default: the checkpoint folder's)")
    parser.add_argument("--set", action="append", default=[], help="train-config override, e.g. data.demos=PATH")
    args = parser.parse_args()
    summary = attention_shares(args.checkpoint, args.rows, args.set, args.config)
    print(f"{summary['checkpoint']}: {summary['rows']} rows, {summary['prefix_positions']} prefix positions per row")
    for i, layer in enumerate(summary["layers"]):
        shares = f"to the prefix {layer['prefix']:.3f}, to its live frames {layer['live_frames']:.3f}"
        print(f"  layer {i}: [ACT] attention {shares}")


if __name__ == "__main__":
    main()
