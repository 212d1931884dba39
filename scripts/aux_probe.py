"""Where a model's auxiliary head puts the objects (issue 18): teacher-forced over every action
query of a demo file, the distance in cm between the head's prediction of each ``aux_targets``
position (relative to the hand) and the recorded one, de-normalised with the training file's
statistics, beside a constant guess (the training mean), over all queries, over the first 10
steps (the arm still far away) and before cube A is first grasped (the reach). Run on the
training demos and on held-out ones (collected from another seed): a head that is right on both
localises the objects; one right on the training demos only recognises their scenes.

    python scripts/aux_probe.py runs/stackcube_aux/ship/full_seed0 \\
        --train demos/stackcube_as10/stackcube_64.hdf5 --probe demos/stackcube_probe/seed0.hdf5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ivlr_gym.data.io.demo import demo_ids, read_demos  # noqa: E402
from ivlr_gym.model.ivlr import IVLRModel  # noqa: E402
from ivlr_gym.training.augment import AugmentConfig  # noqa: E402
from ivlr_gym.training.config import DataConfig  # noqa: E402
from ivlr_gym.training.data import LatentCache, RowDataset, aux_stats, load_episodes  # noqa: E402

GRASPED = "evaluate/is_cubeA_grasped"
CLEAN = AugmentConfig(trace_noise=False, context_mask=False, obs_shift=0)


def predictions(model: IVLRModel, data: RowDataset, batch_rows: int = 16) -> tuple[np.ndarray, np.ndarray, list]:
    """(queries, aux_dim) predicted and recorded targets, both de-normalised, and each query's
    (episode, step)."""
    pred, true, where = [], [], []
    for start in range(0, len(data), batch_rows):
        plans = [data.plan(i) for i in range(start, min(start + batch_rows, len(data)))]
        where += [(plan.episode, t) for plan in plans for t in plan.steps]
        batch = data.collate([(data.row(plan), data.sample_id(plan)) for plan in plans]).to(model.device)
        with torch.no_grad():
            hidden = model.run(model.embed(batch), batch)
            pred.append(model.aux_head(model.action_states(hidden, batch)).float().numpy())
        true.append(batch.aux_targets.numpy())
    pred, true = np.concatenate(pred), np.concatenate(true)
    return pred * data.aux_std + data.aux_mean, true * data.aux_std + data.aux_mean, where


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="an IVLR model folder with an auxiliary head (aux_dim > 0)")
    p.add_argument("--train", required=True, help="the demo file the model was trained on (its statistics)")
    p.add_argument("--probe", required=True, nargs="+", help="demo files to probe (the training one, a held-out one)")
    p.add_argument("--aux-targets", default="objects/cubeA/pos,objects/cubeB/pos")
    p.add_argument("--aux-origin", default="tcp_pos")
    p.add_argument("--demos", type=int, default=20, help="first N demos of each probe file")
    p.add_argument("--out", default=None, help="write the table as JSON here too")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = IVLRModel.from_pretrained(args.checkpoint).eval()
    if model.aux_head is None:
        raise SystemExit(f"{args.checkpoint} has no auxiliary head (aux_dim 0); train it with data.aux_targets")
    keys = args.aux_targets.split(",")
    aux = dict(aux_targets=keys, aux_origin=args.aux_origin, reasoning_fraction=0.0)
    mean, std = aux_stats(load_episodes(DataConfig(demos=args.train, **aux), need_traces=False))
    rows = []
    for path in args.probe:
        ids = demo_ids(path)[: args.demos]
        cfg = DataConfig(demos=path, demo_ids=ids, **aux)
        episodes = load_episodes(cfg, need_traces=model.config.uses_trace)
        cams = dict.fromkeys(["image", *model.config.observation_keys])
        latents = {k: LatentCache.build(model, cfg, episodes, k, progress=False) for k in cams}
        data = RowDataset(model, episodes, latents, cfg, CLEAN)
        data.aux_mean, data.aux_std = mean, std
        pred, true, where = predictions(model, data)
        demos = read_demos(path, keys=["ee_states"], ids=ids)  # the grasp flags, which episodes do not keep
        grasped = {d.demo_id: d.privileged[GRASPED] for d in demos}
        before = np.array([not grasped[ids[e]][: t + 1].any() for e, t in where])
        early = np.array([t < 10 for _, t in where])
        widths = [np.asarray(demos[0].privileged[k])[0].size for k in keys]  # each target's share of aux_dim
        ends = np.cumsum(widths)
        for phase, mask in (("all", np.ones_like(before)), ("first 10", early), ("before the grasp", before)):
            for key, end, width in zip(keys, ends, widths):
                part = slice(end - width, end)
                err = np.linalg.norm(pred[mask, part] - true[mask, part], axis=1) * 100
                guess = np.linalg.norm(mean[part] - true[mask, part], axis=1) * 100
                rows.append(
                    {"probe": path, "phase": phase, "target": key, "queries": len(err),
                     "median_cm": float(np.median(err)), "mean_cm": float(err.mean()),
                     "constant_guess_median_cm": float(np.median(guess))}
                )  # fmt: skip
    print("| probe | steps | target | queries | head: median (mean) cm | training mean: median cm |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['probe']} | {r['phase']} | {r['target']} | {r['queries']} | {r['median_cm']:.1f} "
              f"({r['mean_cm']:.1f}) | {r['constant_guess_median_cm']:.1f} |")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
