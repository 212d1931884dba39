"""``ivlr-gym bench …``: benchmarks that print side-by-side ratios, one module per subject.

* :mod:`~ivlr_gym.bench.timing` — the paired timing helper every benchmark shares;
* :mod:`~ivlr_gym.bench.env` — ``bench env``: harness overhead, render on demand, parallel evaluation;
  ``bench serve``: one policy served to the env workers vs a copy in each; ``bench ray``: Ray vs the local pool;
* :mod:`~ivlr_gym.bench.model` — ``bench model`` and ``bench latency``;
* :mod:`~ivlr_gym.bench.collect` — ``bench collect``: LIBERO demo collection, deferred vs live rendering;
* :mod:`~ivlr_gym.bench.evaluation` — ``bench eval`` and ``bench render``: where an episode's and a
  render's wall time goes;
* :mod:`~ivlr_gym.bench.lerobot` — ``bench lerobot``: LeRobotDataset decoding, reading and training;
* :mod:`~ivlr_gym.bench.train` — ``bench train``: the training loop's throughput and memory.

:func:`main` is the dispatcher; it imports the module of the benchmark asked for only.
"""

from __future__ import annotations

from typing import Any


def _print_rows(rows: list[tuple[str, dict[str, float]]]) -> None:
    print("| benchmark | measurements | ratio |")
    print("|---|---|---|")
    for name, res in rows:
        detail = ", ".join(f"{k}={v:.2f}" for k, v in res.items() if k != "ratio")
        print(f"| {name} | {detail} | {res['ratio']:.3f} |")


def main(what: str, args: Any) -> int:
    """Run the benchmark ``what`` (``ivlr-gym bench``'s argument) with the parsed ``args``."""
    if what in ("eval", "render"):  # an episode's wall time split into its parts; a render's stages
        from ivlr_gym.bench import evaluation

        return evaluation.main(what, args)
    if what == "model":
        from ivlr_gym.bench.model import bench_model

        _print_rows(bench_model())
        return 0
    if what == "train":
        from ivlr_gym.bench.train import bench_train

        _print_rows(
            bench_train(
                args.demos or "demos/stackcube/stackcube_64.hdf5", pairs=args.pairs, memory_demos=args.memory_demos
            )
        )
        return 0
    if what == "lerobot":
        from ivlr_gym.bench.lerobot import bench_lerobot

        _print_rows(bench_lerobot(args.demos or "demos/pushcube/pushcube_64.hdf5", pairs=args.pairs))
        return 0
    if what == "latency":
        from ivlr_gym.bench.model import bench_latency

        presets = args.preset.split(",") if getattr(args, "preset", None) else ["tiny"]
        rows = bench_latency(presets, checkpoint=getattr(args, "checkpoint", None))
        print("ratio = closed-loop actions/s from the cached trace")
        _print_rows(rows)
        return 0
    if what == "collect":
        from ivlr_gym.bench.collect import bench_collect

        _print_rows([("LIBERO-Long task 0 demos/hour, both cameras 128 px (deferred vs live)", bench_collect())])
        return 0
    if what == "ray":
        from ivlr_gym.bench.env import bench_ray

        _print_rows([("eval episodes/h, 2 workers: Ray actors vs the local pool (ABBA)", bench_ray())])
        return 0
    if what == "serve":
        from ivlr_gym.bench.env import bench_policy_server

        row = bench_policy_server(checkpoint=getattr(args, "checkpoint", None) or "checkpoints/pushcube/full")
        _print_rows([("eval episodes/h, 2 env workers: one served policy vs a copy in each (ABBA)", row)])
        return 0
    if what != "env":
        raise SystemExit(f"unknown benchmark {what!r}")
    from ivlr_gym.bench.env import bench_overhead, bench_parallel, bench_render_on_demand, bench_reset

    rows: list[tuple[str, dict[str, float]]] = []
    rows.append(("deterministic reset ManiSkill PushCube, policy loaded (gc every 8th vs each)", bench_reset()))
    rows.append(
        (
            "overhead ManiSkill StackCube (state)",
            bench_overhead("IVLR-ManiSkill-StackCube-v0", args.steps, pairs=16, wrist=False),
        )
    )
    if not args.skip_libero:
        rows.append(
            (
                "overhead LIBERO-Long task 0 (no cameras)",
                bench_overhead("IVLR-LiberoLong-v0", min(args.steps, 60), pairs=8, task_id=0),
            )
        )
        rows.append(("render on demand LIBERO-Long (1/8 vs 1/1)", bench_render_on_demand(min(args.steps, 80))))
    if not args.skip_parallel:
        rows.append(("parallel eval ManiSkill PickCube, steady state (2 vs 1 workers)", bench_parallel(args.episodes)))
    _print_rows(rows)
    return 0
