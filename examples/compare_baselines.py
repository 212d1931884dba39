"""The paper's tables for your checkpoints: main results (Table 1), the trace-modality ablation
(Table 3) and the stress tests (Table 4, with the drop from base), every cell with its episode
count and 95 % Wilson interval; JSON and a bar chart with error bars beside them.

    python examples/compare_baselines.py                                  # the shipped checkpoints
    python examples/compare_baselines.py --quick                          # 2 episodes per cell
    python examples/compare_baselines.py --checkpoint runs/a/full --checkpoint runs/a/no_trace \\
        --policy mypkg.policies:MyVLA --env IVLR-ManiSkill-PushCube-v0 --episodes 50 --out runs/cmp
    python examples/compare_baselines.py --checkpoint runs/r/full --checkpoint runs/r/no_trace   # seed replicates

Rows: each checkpoint (named by its variant), the suite's privileged scripted expert (upper
bound), random (lower bound) and any ``--policy module:Class``. Columns: the base protocol and
each stress setting (``--settings``). Cells run through ``ivlr_gym.evaluate`` — rerunning
resumes, ``--workers`` and ``--shard i/n`` split the work — each in a folder named by a digest
of all its parameters, so a changed parameter starts a new evaluation.

Training-seed replicates (``ivlr-gym train --seeds 0,1,2`` writes ``<out_dir>/seed<N>/``): a
replicate folder given as ``--checkpoint`` is expanded into its seeds, and ``.../seed<N>`` runs
of one folder given one by one join into one row group. The tables show such a group as one
row — every seed's rate, their mean and range, a bootstrap interval over seeds and episodes and
the Wilson interval of the pooled episodes (``ivlr_gym.evaluation.replicates.replicate_summary``);
``results.json`` holds each seed's cells and one ``kind: replicate`` entry per group and cell.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # policies/ and wrappers/ live beside ivlr_gym/

from ivlr_gym import experiments as ex  # noqa: E402

SHIPPED = sorted(p for p in (ROOT / "checkpoints").glob("*/*") if (p / "config.json").is_file())


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--checkpoint", action="append",
        help="IVLR checkpoint or run folder, or a replicate folder of seed<N>/ runs "
        "(repeatable; default: the shipped ones)",
    )  # fmt: skip
    p.add_argument("--policy", action="append", default=[], help="extra reference policy, module:Class (repeatable)")
    p.add_argument(
        "--env", action="append", help="env id (repeatable; default: the one the first checkpoint was trained for)"
    )
    p.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="gym.make kwargs for every env")
    p.add_argument("--settings", default=",".join(s.name for s in ex.DEFAULT_SETTINGS),
                   help=f"comma-separated subset of {list(ex.SETTINGS)} (default: the paper's)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=50, help="episodes per cell")
    p.add_argument(
        "--oracle-episodes", type=int, default=None,
        help="episodes of the oracle_trace cells (default --episodes; the expert plays each one first)",
    )  # fmt: skip
    p.add_argument("--quick", action="store_true", help="2 episodes per cell: a smoke run of the whole grid")
    p.add_argument("--no-expert", action="store_true", help="leave out the scripted-expert row")
    p.add_argument("--no-random", action="store_true", help="leave out the random row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--shard", default=None, help="i/n: this process runs every n-th episode of each cell")
    p.add_argument("--out", default="runs/compare", help="result folder (resumes)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from ivlr_gym.cli import parse_env_kwargs
    from policies import IVLRPolicy

    args = parse(argv)
    checkpoints = args.checkpoint or [str(p) for p in SHIPPED]
    rows: list[ex.Row] = []
    hint = None
    expanded = ex.expand_checkpoints(checkpoints)
    labels: dict[str, str] = {}  # replicate group folder → its row label
    for ckpt, group, train_seed in expanded:
        policy = IVLRPolicy.from_pretrained(ckpt)
        hint = hint or policy.model.env_hint
        if group is None:  # a seed<N> run stays in its replicate group even alone: its cells keep their folders
            rows.append(ex.Row(policy.name, "ivlr", ckpt, kind="ivlr"))
            continue
        if group not in labels:
            taken = set(labels.values()) | {r.name for r in rows}
            labels[group] = policy.name if policy.name not in taken else f"{policy.name} [{group}]"
        name = f"{labels[group]} seed{train_seed}"
        rows.append(ex.Row(name, "ivlr", ckpt, kind="ivlr", group=labels[group], train_seed=train_seed))
    envs = args.env or ([hint["id"]] if hint else None)
    if not envs:
        raise SystemExit("no --env given and no checkpoint says which env it was trained for")
    extra = parse_env_kwargs(args.env_kwarg)
    env_kwargs = {e: {**(hint.get("kwargs", {}) if hint and hint["id"] == e else {}), **extra} for e in envs}
    experts = {ex.expert_for(e) for e in envs} - {None}
    if not args.no_expert:
        rows += [ex.Row(f"expert ({name})", name) for name in sorted(experts)]
    if not args.no_random:
        rows.append(ex.Row("random", "random"))
    rows += [ex.Row(spec.rpartition(":")[2], spec) for spec in args.policy]
    known = ex.SETTINGS
    unknown = [s for s in args.settings.split(",") if s not in known]
    if unknown:
        raise SystemExit(f"unknown setting(s) {unknown}; known: {sorted(known)}")
    settings = [known[s] for s in args.settings.split(",")]
    episodes = 2 if args.quick else args.episodes
    out = Path(args.out)
    cells = []
    for env_id in envs:
        env_rows = [r for r in rows if not r.name.startswith("expert") or r.policy == ex.expert_for(env_id)]
        cells += ex.run_grid(env_rows, [env_id], settings, episodes, out, args.seed, args.workers, args.shard,
                             env_kwargs, progress=not args.no_progress,
                             setting_episodes=None if args.quick or args.oracle_episodes is None
                             else {ex.ORACLE_SETTING.name: args.oracle_episodes})  # fmt: skip
    text = ex.report(cells)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(text)
    ex.write_json(cells, out / "results.json")
    for env_id in envs:
        ex.bar_chart(cells, out / f"chart_{env_id}.png", env_id)
    print(f"\nwrote {out / 'report.md'}, {out / 'results.json'} and the charts in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
