"""``ivlr-gym``: list envs, evaluate policies, merge shards, run benchmarks."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Sequence

from ivlr_gym.distributed import BACKENDS

POLICIES = {
    "random": "policies.random_policy:RandomPolicy",
    "maniskill-expert": "policies.maniskill_expert:ManiSkillExpert",
    "libero-expert": "policies.libero_expert:LiberoExpert",
    "simpler-expert": "policies.simpler_expert:SimplerExpert",
    "ivlr": "policies.ivlr:IVLRPolicy",
}
"""Short names for ``--policy``; anything else is read as ``module:Class``."""

DEFAULT_ENV = "IVLR-ManiSkill-StackCube-v0"
DEFAULT_POLICY = "maniskill-expert"


def load_policy(spec: str, checkpoint: str | None = None, kwargs: dict[str, Any] | None = None) -> Any:
    """Build a policy from a short name or ``module:Class``; with ``checkpoint`` through the
    class's ``from_pretrained(checkpoint, **kwargs)``, else ``Class(**kwargs)``."""
    target = POLICIES.get(spec, spec)
    if ":" not in target:
        raise SystemExit(f"unknown policy {spec!r}; use one of {sorted(POLICIES)} or module:Class")
    module, _, name = target.partition(":")
    cls = getattr(importlib.import_module(module), name)
    kwargs = kwargs or {}
    _check_policy_kwargs(spec, cls, kwargs, checkpoint)
    if checkpoint is not None:
        if not hasattr(cls, "from_pretrained"):
            raise SystemExit(f"policy {spec!r} has no from_pretrained; --checkpoint goes with e.g. --policy ivlr")
        return cls.from_pretrained(checkpoint, **kwargs)
    if hasattr(cls, "from_pretrained") and spec == "ivlr":
        raise SystemExit(
            "--policy ivlr needs --checkpoint DIR (a folder written by save_pretrained or `ivlr-gym train`)"
        )
    return cls(**kwargs)


def _check_policy_kwargs(spec: str, cls: type, kwargs: dict[str, Any], checkpoint: str | None) -> None:
    """Unknown ``--policy-kwarg`` names fail before anything is loaded, with the known ones."""
    import inspect

    from ivlr_gym.errors import check_kwargs, check_types

    loader = (
        set(inspect.signature(cls.from_pretrained).parameters)
        if checkpoint and hasattr(cls, "from_pretrained")
        else set()
    )
    own = {k: v for k, v in kwargs.items() if k not in loader}
    check_kwargs(cls, own, f"--policy-kwarg of policy {spec!r}")
    check_types(cls, own, f"--policy-kwarg of policy {spec!r}")


def parse_tasks(text: str | None) -> list[int] | None:
    """``--tasks "0,3"`` → [0, 3] (None: all tasks)."""
    if not text:
        return None
    try:
        tasks = [int(t) for t in text.split(",")]
    except ValueError:
        raise ValueError(f"--tasks expects comma-separated task ids such as 0,3, got {text!r}") from None
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"--tasks {text!r} names a task twice; give each once, e.g. --tasks 0,3")
    return tasks


LOOKS_LIKE_JSON = re.compile(r"^\s*([\[{\"]|[-+]?\.?\d)")
"""A value that starts like a JSON number, list, object or string: it must parse as one."""


PYTHON_CONSTANTS = {"True": True, "False": False, "None": None}
"""Spellings a Python user types for ``--env-kwarg wrist=False``, read as the constants."""


def parse_env_kwargs(pairs: Sequence[str] | None, flag: str = "--env-kwarg") -> dict[str, Any]:
    """``["task_id=3", "image_size=224", "stage=stand-in"]`` → {"task_id": 3, "image_size": 224,
    "stage": "stand-in"}: JSON values; Python's ``True``/``False``/``None`` as JSON's; any other
    bare word is a string. A value that starts like a number,
    list, object or quoted string but is not valid JSON (``0,5``, ``[64``, ``1e``) is an error —
    never silently a string."""
    import json

    out: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} expects key=value, got {pair!r}")
        if value in PYTHON_CONSTANTS:
            out[key] = PYTHON_CONSTANTS[value]
            continue
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            if LOOKS_LIKE_JSON.match(value):
                raise ValueError(
                    f"{flag} {pair!r}: {value!r} is not valid JSON ({exc.msg}); quote text as '\"...\"'"
                ) from None
            out[key] = value
    return out


def _cmd_list(args: argparse.Namespace) -> int:
    from ivlr_gym.registration import ENTRIES

    for env_id, entry in ENTRIES.items():
        print(f"{env_id:40s} {entry.kind:10s} {entry.key}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    import ivlr_gym
    from ivlr_gym.evaluation import comparison_table

    kwargs = parse_env_kwargs(args.policy_kwarg, "--policy-kwarg")
    for path, flag, folder in ((args.json, "--json", False), (args.out, "--out", True)):
        if path:
            check_output(path, flag, folder)  # before the work, not after it
    repeated = sorted({c for c in args.checkpoint or [] if (args.checkpoint or []).count(c) > 1})
    if repeated:
        raise ValueError(f"--checkpoint {repeated[0]} is given twice; compare each checkpoint once")
    spec = args.policy or ("ivlr" if args.checkpoint else DEFAULT_POLICY)
    policies = [load_policy(spec, ckpt, kwargs) for ckpt in (args.checkpoint or [None])]
    hint = _env_hint(policies)
    env_id = args.env or (hint or {}).get("id") or DEFAULT_ENV
    env_kwargs = {
        **((hint or {}).get("kwargs", {}) if hint and hint.get("id") == env_id else {}),
        **parse_env_kwargs(args.env_kwarg),
    }
    tasks = parse_tasks(args.tasks)
    results = []
    for policy, folder in zip(policies, _policy_folders(policies, args.checkpoint)):
        out = args.out if args.out is None or len(policies) == 1 else f"{args.out}/{folder}"
        result = ivlr_gym.evaluate(
            policy,
            env_id,
            episodes=args.episodes,
            tasks=tasks,
            seed=args.seed,
            out_dir=out,
            video=args.video,
            storyboard=args.storyboard,
            workers=args.workers,
            shard=args.shard,
            on_error=args.on_error,
            progress=not args.no_progress,
            env_kwargs=env_kwargs,
            stress=args.stress,
            trace_source=args.trace,
            backend=args.backend,
            ray_address=args.ray_address,
            policy_server=args.policy_server,
        )
        results.append(result)
        print(result.table())
        print()
    print(comparison_table(results))
    if args.json:
        json_path = args.json
        for i, result in enumerate(results):
            result.to_json(json_path if len(results) == 1 else f"{json_path}.{i}.json")
    return 0


def _policy_folders(policies: list[Any], checkpoints: list[str] | None) -> list[str]:
    """One result folder name per compared policy: its name, and where two share one (seeds of a
    variant are all ``IVLR-full``) the checkpoint folder's name beside it, so no two write into
    one folder."""
    names = [getattr(p, "name", type(p).__name__) for p in policies]
    ckpts = checkpoints or [None] * len(policies)
    folders = [f"{n}-{Path(c).name}" if names.count(n) > 1 and c is not None else n for n, c in zip(names, ckpts)]
    if len(set(folders)) < len(folders):
        folders = [f"{f}-{i}" for i, f in enumerate(folders)]
    return folders


def _env_hint(policies: list[Any]) -> dict[str, Any] | None:
    """The env the (first) policy's checkpoint was trained for, if it says."""
    for policy in policies:
        hint = getattr(getattr(policy, "model", None), "env_hint", None)
        if hint:
            return hint
    return None


def _cmd_merge(args: argparse.Namespace) -> int:
    from ivlr_gym.evaluation import merge_results

    result = merge_results(args.folders, args.out)
    print(result.table())
    return 0


def _cmd_replicates(args: argparse.Namespace) -> int:
    from ivlr_gym.evaluation.replicates import folder_replicates, replicate_text
    from ivlr_gym.training.replicates import parse_seeds

    seeds = None if args.seeds is None else parse_seeds(args.seeds)
    summary = folder_replicates(args.folders, seeds, args.episodes)
    for seed, folder, k, n in zip(summary["seeds"], summary["folders"], summary["successes"], summary["episodes"]):
        print(f"seed {seed}: {k}/{n} = {100 * k / n:.1f} %  ({folder})")
    print(f"{summary['policy']}: {replicate_text(summary)}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from ivlr_gym import bench

    return bench.main(args.what, args)


def _cmd_collect(args: argparse.Namespace) -> int:
    for flag, value, low in (
        ("-n", args.n, 1),
        ("--seed", args.seed, 0),
        ("--image-size", args.image_size, 8),
        ("--workers", args.workers, 1),
        ("--after-success", args.after_success, 0),
        ("--action-noise", args.action_noise, 0.0),
    ):
        if value < low:
            raise ValueError(f"{flag} must be >= {low}, got {value}")
    check_output(args.out, "--out")
    if args.env.startswith("IVLR-Libero"):
        if args.after_success:
            raise ValueError("--after-success is a ManiSkill option; LIBERO demos end at their success")
        if args.exact_housing:
            raise ValueError("--exact-housing is a ManiSkill option (the Panda wrist camera's housing); leave it out")
        from ivlr_gym.data.collect.collect_libero import collect_libero

        tasks = parse_tasks(args.tasks)
        report = collect_libero(
            args.env, args.out, inits=args.n, tasks=tasks, image_size=args.image_size,
            wrist=not args.no_wrist, workers=args.workers, render=not args.no_render,
            progress=not args.no_progress, init_states=args.libero_init, seed=args.seed,
            action_noise=args.action_noise, low_poly_meshes=args.low_poly_meshes,
            rollout_workers=args.rollout_workers, retry_failed=args.retry_failed,
            backend=args.backend, ray_address=args.ray_address,
        )  # fmt: skip
        print(report.summary())
        print(report.table())
        return 0
    if args.rollout_workers != 1 or args.backend != "local" or args.ray_address:
        raise ValueError("--rollout-workers, --backend and --ray-address are LIBERO options for now; leave them out")
    if args.low_poly_meshes:
        raise ValueError("--low-poly-meshes is a LIBERO option (ManiSkill's frames: --exact-housing); leave it out")
    if args.action_noise:
        raise ValueError("--action-noise is a LIBERO option for now (measured there only); leave it out")
    from ivlr_gym.data.collect.collect import collect_maniskill

    report = collect_maniskill(
        args.env, args.n, args.out, seed=args.seed, image_size=args.image_size,
        wrist=not args.no_wrist, progress=not args.no_progress, low_poly_housing=not args.exact_housing,
        after_success=args.after_success,
    )  # fmt: skip
    print(report.summary())
    return 0


def _cmd_traces_build(args: argparse.Namespace) -> int:
    from ivlr_gym.data.annotate.pseudotrace import build_traces

    if args.out:
        check_output(args.out, "--out")
    report = build_traces(
        args.file, out_jsonl=args.out, captioner=args.captioner, min_interval=args.min_interval,
        camera=args.camera, view_transform=args.view_transform, vlm_path=args.vlm_path,
        lerobot_mapping=_lerobot_mapping(args.lerobot_mapping), max_stages=args.max_stages,
    )  # fmt: skip
    print(report.summary())
    return 0


def _lerobot_mapping(spec: str | None) -> Any:
    """``--lerobot-mapping``: a known mapping's name or a JSON file of LeRobotMapping fields."""
    if spec is None or not spec.endswith(".json"):
        return spec
    return json.loads(Path(spec).read_text())


def _cmd_convert_lerobot(args: argparse.Namespace) -> int:
    from ivlr_gym.data.io.demo import iter_demos
    from ivlr_gym.data.io.lerobot import read_info, write_lerobot
    from ivlr_gym.data.io.video import VideoEncoding

    root = write_lerobot(
        args.out, iter_demos(args.demos), fps=args.fps,
        video=not args.images, encoding=VideoEncoding(codec=args.codec), robot_type=args.robot_type,
        overwrite=args.overwrite,
    )  # fmt: skip
    info = read_info(root).info
    cams = "PNG" if args.images else f"mp4 {args.codec}"
    print(
        f"{info['total_episodes']} demos, {info['total_frames']} frames → {root} "
        f"(LeRobotDataset v3.0, cameras as {cams})"
    )
    return 0


def _cmd_convert_merge(args: argparse.Namespace) -> int:
    from ivlr_gym.data.io.demo import demo_ids, merge_demos

    written = merge_demos(args.demos, args.out)
    print(f"{len(written)} demos written, {len(demo_ids(args.out))} in {args.out}")
    return 0


def _cmd_convert_showo2(args: argparse.Namespace) -> int:
    from ivlr_gym.model.ivlr import IVLRModel

    model = IVLRModel.from_showo2(
        args.checkpoint, args.llm, vae=args.vae, variant=args.variant, semantic_heads=args.semantic_heads
    )
    out = model.save_pretrained(args.out)
    print(
        f"Show-o2 {args.checkpoint} → {out} ({model.num_parameters() / 1e9:.3f} B parameters, variant {args.variant})"
    )
    return 0


def _cmd_traces_show(args: argparse.Namespace) -> int:
    from ivlr_gym.data.annotate.pseudotrace import default_traces_path, load_traces

    check_output(args.out, "--out")
    jsonl = args.traces or default_traces_path(args.file)
    ((demo, trace),) = load_traces(jsonl, args.file, ids=[args.demo])
    trace.storyboard(args.out)
    print(f"{demo.demo_id}: {len(trace)} stages → {args.out}")
    for i, stage in enumerate(trace.stages):
        print(f"  {i + 1}. [{stage.keyframe_index}] {stage.caption}")
    return 0


def _cmd_traces_score(args: argparse.Namespace) -> int:
    from ivlr_gym.evaluation.scoring import score_traces

    if args.json:
        check_output(args.json, "--json")  # before the work, not after it
    policy = load_policy(args.policy, args.checkpoint, parse_env_kwargs(args.policy_kwarg, "--policy-kwarg"))
    hint = _env_hint([policy]) or {}
    env_id = args.env or hint.get("id") or DEFAULT_ENV
    env_kwargs = {**(hint.get("kwargs", {}) if hint.get("id") == env_id else {}), **parse_env_kwargs(args.env_kwarg)}
    tasks = parse_tasks(args.tasks)
    try:
        scores = score_traces(
            policy, env_id, episodes=args.episodes, seed=args.seed, tasks=tasks, env_kwargs=env_kwargs,
            progress=not args.no_progress,
        )  # fmt: skip
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    print(scores.table())
    if args.json:
        Path(args.json).write_text(json.dumps(scores.to_dict(), indent=2))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from ivlr_gym.training import train
    from ivlr_gym.training.config import TrainConfig, apply_overrides

    cfg = TrainConfig.from_file(args.config) if args.config else TrainConfig()
    try:
        cfg = apply_overrides(cfg, args.set or [])
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    if not cfg.data.demos:
        raise SystemExit("no demos: give data.demos in the config or --set data.demos=FILE.hdf5")
    if args.seeds is not None:
        from ivlr_gym.training.replicates import parse_seeds, train_replicates

        try:
            seeds = parse_seeds(args.seeds)
        except ValueError as exc:
            raise SystemExit(str(exc)) from exc
        results = train_replicates(
            cfg, seeds, resume=args.resume, progress=not args.no_progress, parallel=args.parallel
        )
        for seed, result in zip(seeds, results):
            print(
                f"seed {seed}: trained {result.step} steps → {result.last}"
                + (f" (best: {result.best})" if result.best else "")
            )
        return 0
    if args.parallel != 1:
        raise SystemExit("--parallel K runs K of the --seeds at once; give --seeds too (e.g. --seeds 0,1,2)")
    result = train(cfg, resume=args.resume, progress=not args.no_progress)
    print(f"trained {result.step} steps → {result.last}")
    if result.best:
        print(f"best evaluation: {result.best}")
    return 0


def _add_data_commands(sub: Any) -> None:
    """``collect`` and ``traces build|show`` (alias ``annotate`` = ``traces build``)."""
    co = sub.add_parser("collect", help="record successful expert demos of a ManiSkill or LIBERO env (resumable)")
    co.add_argument("--env", default=DEFAULT_ENV, help=f"harness env id (default {DEFAULT_ENV})")
    co.add_argument(
        "-n", type=int, required=True,
        help="ManiSkill: demos the file should hold; LIBERO: init states tried per task (0..n-1)",
    )  # fmt: skip
    co.add_argument("--out", required=True, help="LIBERO-layout .hdf5 file (appended to)")
    co.add_argument("--seed", type=int, default=0, help="base seed of the episode seeds")
    co.add_argument("--image-size", type=int, default=128)
    co.add_argument("--no-wrist", action="store_true", help="third-person camera only")
    co.add_argument(
        "--exact-housing", action="store_true",
        help="ManiSkill: the third-person frames draw the wrist camera's housing exactly, not decimated "
        "(as files collected before the decimated housing; low_poly_housing=False)",
    )  # fmt: skip
    co.add_argument(
        "--low-poly-meshes", action="store_true",
        help="LIBERO: draw the frames with decimated visual meshes (same physics, ≈ 5x cheaper renders on a "
        "CPU; evaluate with --env-kwarg low_poly_meshes=true)",
    )  # fmt: skip
    co.add_argument(
        "--after-success", type=int, default=0, metavar="N",
        help="ManiSkill: record N expert steps past the first success (default 0: a demo ends at it); "
        "where success is the release (StackCube), the release then spans more than one action",
    )  # fmt: skip
    co.add_argument("--no-progress", action="store_true")
    co.add_argument("--tasks", default=None, help="LIBERO: comma-separated task ids (default all)")
    co.add_argument("--workers", type=int, default=2, help="LIBERO: render processes")
    co.add_argument(
        "--retry-failed", action="store_true",
        help="LIBERO: play again the starts the expert failed before (<out>.failed.json; by default skipped)",
    )  # fmt: skip
    co.add_argument(
        "--rollout-workers", type=int, default=1,
        help="LIBERO: processes playing the expert side by side (the same demos, in the same order)",
    )  # fmt: skip
    co.add_argument(
        "--backend", choices=BACKENDS, default="local",
        help="LIBERO: where the --rollout-workers play: local processes, or Ray actors (ivlr-gym[distributed])",
    )  # fmt: skip
    co.add_argument("--ray-address", default=None, help="with --backend ray: the cluster to join (default: local Ray)")
    co.add_argument("--no-render", action="store_true", help="LIBERO: store sim states only, no frames")
    co.add_argument(
        "--libero-init",
        choices=["official", "sampled"],
        default="official",
        help="LIBERO: start from the official init states 0..n-1, or from n new starts LIBERO's placement "
        "samplers draw from --seed (training demos that keep the official states held out)",
    )
    co.add_argument(
        "--action-noise", type=float, default=0.0, metavar="SIGMA",
        help="LIBERO: execute the expert's action plus N(0, SIGMA^2) on its Δposition (held 8 steps; DART) "
        "while the demo keeps the expert's action, so it shows recoveries (default 0)",
    )  # fmt: skip
    co.set_defaults(fn=_cmd_collect)

    def build_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("file", help="demo .hdf5 or LeRobotDataset folder")
        p.add_argument(
            "--out", default=None, help="output .jsonl (default traces.jsonl beside the file, or inside the folder)"
        )
        p.add_argument(
            "--lerobot-mapping",
            default=None,
            help="LeRobotDataset: a known mapping (lerobot-libero, openpi-libero) or a .json of LeRobotMapping "
            "fields (default: detected)",
        )
        p.add_argument("--captioner", default=None, help="privileged (default) or vlm (needs --vlm-path)")
        p.add_argument("--vlm-path", default=None, help="local model folder of --captioner vlm (e.g. Qwen2.5-VL)")
        p.add_argument("--min-interval", type=int, default=None, help="UVD minimum stage length (frames)")
        p.add_argument(
            "--max-stages", type=int, default=None,
            help="at most this many stages per demo (UVD's keypoint_num; the earliest merge), e.g. the model's "
            "max_stages for demos collected with --action-noise",
        )  # fmt: skip
        p.add_argument("--camera", default=None, help="obs key of the frames (default third-person)")
        p.add_argument("--view-transform", default="none", choices=["none", "hflip", "vflip", "rot180"])
        p.set_defaults(fn=_cmd_traces_build)

    tr = sub.add_parser("traces", help="build or show pseudo-traces of a demo file")
    trs = tr.add_subparsers(dest="traces_command", required=True)
    build_args(trs.add_parser("build", help="UVD + captions + filters → traces.jsonl"))
    build_args(sub.add_parser("annotate", help="same as `traces build`"))
    sh = trs.add_parser("show", help="render one demo's trace storyboard PNG")
    sh.add_argument("file", help="demo .hdf5")
    sh.add_argument("--demo", required=True, help="demo id, e.g. demo_0")
    sh.add_argument("--out", required=True, help="PNG path")
    sh.add_argument("--traces", default=None, help="traces .jsonl (default traces.jsonl beside the file)")
    sh.set_defaults(fn=_cmd_traces_show)
    sc = trs.add_parser(
        "score", help="score a checkpoint's own traces against the scripted expert's (oracle) traces, without acting"
    )
    sc.add_argument("--checkpoint", required=True, help="policy folder (from_pretrained)")
    sc.add_argument("--policy", default="ivlr", help="policy short name or module:Class (default ivlr)")
    sc.add_argument("--policy-kwarg", action="append", metavar="KEY=VALUE", help="passed to the policy (repeatable)")
    sc.add_argument("--env", default=None, help="env id (default: the one the checkpoint was trained for)")
    sc.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="passed to gym.make (repeatable)")
    sc.add_argument("--episodes", type=int, default=5, help="episodes per task (the evaluation's, for --seed)")
    sc.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    sc.add_argument("--seed", type=int, default=0, help="base seed, as for `ivlr-gym eval`")
    sc.add_argument("--json", default=None, help="also write every episode's scores as JSON here")
    sc.add_argument("--no-progress", action="store_true")
    sc.set_defaults(fn=_cmd_traces_score)

    cv = sub.add_parser("convert", help="convert demos to another format, or merge demo files")
    cvs = cv.add_subparsers(dest="convert_command", required=True)
    lr = cvs.add_parser("lerobot", help="demo .hdf5 (LIBERO/ManiSkill layout) → LeRobotDataset v3.0 folder")
    lr.add_argument("demos", help="demo .hdf5 (or a LeRobotDataset folder, re-written as v3.0)")
    lr.add_argument("out", help="output folder")
    lr.add_argument("--fps", type=int, default=None, help="frames per second (default: the demos' own, else 20)")
    lr.add_argument(
        "--images", action="store_true", help="store cameras as PNG in the parquet (lossless) instead of mp4"
    )
    lr.add_argument(
        "--codec", default="libsvtav1", help="video encoder (default libsvtav1, LeRobot's; libx264 also works)"
    )
    lr.add_argument("--robot-type", default=None, help="info.json robot_type (e.g. panda)")
    lr.add_argument("--overwrite", action="store_true")
    lr.set_defaults(fn=_cmd_convert_lerobot)
    mg = cvs.add_parser(
        "merge", help="several demo files (e.g. collections of two --seed values) → one LIBERO-layout .hdf5"
    )
    mg.add_argument("demos", nargs="+", help="the demo files (two or more, one env)")
    mg.add_argument("--out", required=True, help="output .hdf5 (resumed if it exists)")
    mg.set_defaults(fn=_cmd_convert_merge)
    so = cvs.add_parser("showo2", help="released Show-o2 1.5B checkpoint → IVLR save_pretrained folder")
    so.add_argument("checkpoint", help="Show-o2 folder (config.json + pytorch_model.bin or safetensors)")
    so.add_argument("out", help="output folder (IVLRModel.from_pretrained reads it)")
    so.add_argument(
        "--llm",
        default=None,
        help="the Qwen2.5-1.5B(-Instruct) folder Show-o2 was built from (config + tokenizer; default: the "
        "checkpoint's llm_model_path if local)",
    )
    so.add_argument("--vae", required=True, help="Wan2.1 VAE as a diffusers AutoencoderKLWan folder")
    so.add_argument("--variant", default="full", help="full, text_only, vision_only or no_trace")
    so.add_argument("--semantic-heads", type=int, default=16, help="attention heads of the SigLIP path (so400m: 16)")
    so.set_defaults(fn=_cmd_convert_showo2)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ivlr-gym", description=__doc__)
    parser.add_argument(
        "--debug", action="store_true", help=f"show an error's traceback (anywhere on the line; or {DEBUG_ENV}=1)"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("list-envs", help="print every registered env id").set_defaults(fn=_cmd_list)

    ev = sub.add_parser("eval", help="evaluate a policy on a suite's protocol")
    ev.add_argument(
        "--env", default=None,
        help=f"env id (default: the one the checkpoint was trained for, else {DEFAULT_ENV})",
    )  # fmt: skip
    ev.add_argument(
        "--policy", default=None,
        help=f"{sorted(POLICIES)} or module:Class (default: ivlr with --checkpoint, else {DEFAULT_POLICY})",
    )  # fmt: skip
    ev.add_argument(
        "--checkpoint", action="append", default=None,
        help="policy folder for from_pretrained (e.g. --policy ivlr); repeat it to compare checkpoints",
    )  # fmt: skip
    ev.add_argument("--policy-kwarg", action="append", metavar="KEY=VALUE", help="passed to the policy (repeatable)")
    ev.add_argument("--episodes", type=int, default=None, help="trials per task (default: protocol)")
    ev.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", default=None, help="result folder (resumes when it exists)")
    ev.add_argument("--workers", type=int, default=1, help="simulator processes (Ray actors with --backend ray)")
    ev.add_argument(
        "--backend", choices=BACKENDS, default="local",
        help="local: this machine's processes; ray: Ray actors, one env each (pip install 'ivlr-gym[distributed]')",
    )  # fmt: skip
    ev.add_argument("--ray-address", default=None, help="with --backend ray: the cluster to join (default: local Ray)")
    ev.add_argument(
        "--policy-server", action="store_true",
        help="keep the policy here and serve the --workers env processes its decodes (one model for all)",
    )  # fmt: skip
    ev.add_argument("--shard", default=None, help="i/n: run every n-th episode from i")
    ev.add_argument("--video", action="store_true", help="write an mp4 per episode")
    ev.add_argument("--storyboard", action="store_true", help="write each episode's trace PNG")
    ev.add_argument(
        "--trace", default="self", choices=["self", "oracle", "self+oracle"],
        help="the trace the policy acts on: its own (default), the scripted expert's pseudo-trace of "
        "the same episode (oracle: a ceiling), or its own scored against the oracle one (self+oracle)",
    )  # fmt: skip
    ev.add_argument("--on-error", default="raise", choices=["raise", "record"])
    ev.add_argument("--json", default=None, help="also write the result as JSON here")
    ev.add_argument("--no-progress", action="store_true")
    ev.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE", help="passed to gym.make (repeatable)")
    ev.add_argument(
        "--stress", action="append", metavar="KIND[:K=V,...]",
        help="stress wrapper or trace control (repeatable): ee_perturbation, trace_mask, stale_trace, "
        "foreign_trace, e.g. trace_mask:rate=0.3,mode=visual, trace_mask:rate=1,mode=stages (the empty trace)",
    )  # fmt: skip
    ev.set_defaults(fn=_cmd_eval)

    mg = sub.add_parser("merge", help="merge shard result folders")
    mg.add_argument("folders", nargs="+")
    mg.add_argument("--out", required=True)
    mg.set_defaults(fn=_cmd_merge)

    rp = sub.add_parser(
        "replicates",
        help="one variant's training-seed evaluations as one number: each seed, mean, range, intervals",
        description="Each FOLDER is one training seed's `ivlr-gym eval --out` of the same evaluation (env, "
        "episodes, settings); prints every seed's rate, their mean [a bootstrap interval over seeds and "
        "episodes together] and range, and the pooled episodes [Wilson].",
    )
    rp.add_argument("folders", nargs="+", metavar="FOLDER")
    rp.add_argument("--seeds", default=None, help="the training seeds of the folders, in order, e.g. 0,1,2 or 0-2")
    rp.add_argument(
        "--episodes", type=int, default=None, help="count only each task's first N episodes (0 … N-1) of every folder"
    )
    rp.add_argument("--json", default=None, help="also write the summary as JSON here")
    rp.set_defaults(fn=_cmd_replicates)

    bn = sub.add_parser("bench", help="benchmarks that print side-by-side ratios")
    bn.add_argument(
        "what", choices=["env", "model", "collect", "train", "latency", "lerobot", "eval", "render", "serve", "ray"]
    )
    bn.add_argument(
        "--preset", default=None, help="latency: comma-separated presets (default tiny; showo2-1.5b is slow on a CPU)"
    )
    bn.add_argument(
        "--checkpoint",
        default=None,
        help="latency: time this checkpoint instead of a preset; eval, serve: the policy "
        "(default checkpoints/pushcube/full)",
    )
    bn.add_argument(
        "--env",
        action="append",
        default=None,
        help="eval: env id (repeatable; default PushCube and LIBERO-Long task 0)",
    )
    bn.add_argument("--eval-episodes", type=int, default=2, help="eval: episodes per env")
    bn.add_argument(
        "--step-budget", type=int, default=None, help="eval: steps per episode (default the suite's budget)"
    )
    bn.add_argument(
        "--demos", default=None,
        help="train/lerobot: demo file with traces.jsonl beside it (default demos/stackcube/stackcube_64.hdf5 "
        "for train, demos/pushcube/pushcube_64.hdf5 for lerobot)",
    )  # fmt: skip
    bn.add_argument("--pairs", type=int, default=6, help="train: timing pairs per ratio")
    bn.add_argument("--memory-demos", type=int, default=500, help="train: demos of the peak-memory run (0: skip it)")
    bn.add_argument("--steps", type=int, default=100, help="steps per timing block")
    bn.add_argument("--episodes", type=int, default=24, help="episodes for the parallel benchmark")
    bn.add_argument("--skip-libero", action="store_true")
    bn.add_argument("--skip-parallel", action="store_true")
    bn.set_defaults(fn=_cmd_bench)
    tn = sub.add_parser("train", help="train the IVLR model on demos + traces (one CPU or `accelerate launch`)")
    tn.add_argument("--config", default=None, help="YAML/JSON training config (default: the paper's recipe)")
    tn.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field, e.g. optim.lr=1e-4")
    tn.add_argument("--resume", action="store_true", help="continue from the out_dir's last checkpoint")
    tn.add_argument(
        "--seeds", default=None, metavar="0,1,2",
        help="train one run per seed into <out_dir>/seed<N>/, all on the same data and codec "
        "(data.codec_seed: the first seed unless set)",
    )  # fmt: skip
    tn.add_argument(
        "--parallel", type=int, default=1, metavar="K", help="with --seeds: K seeds at once, one process each"
    )
    tn.add_argument("--no-progress", action="store_true")
    tn.set_defaults(fn=_cmd_train)
    st = sub.add_parser("study", help="run a study file's steps in order (collect, annotate, train, evaluate)")
    sts = st.add_subparsers(dest="study_command", required=True)
    sr = sts.add_parser("run", help="run the steps (each resumable; a step whose `creates` exists is skipped)")
    sr.add_argument("file", help="study YAML, e.g. studies/libero_long_suite/study.yaml")
    sr.add_argument("--only", default=None, metavar="STEP,STEP", help="run only these steps")
    sr.add_argument("--dry-run", action="store_true", help="print the commands without running them")
    sr.set_defaults(fn=_cmd_study)
    sl = sts.add_parser("list", help="print the study's question and steps")
    sl.add_argument("file")
    sl.set_defaults(fn=_cmd_study)
    _add_data_commands(sub)
    return parser


def _cmd_study(args: argparse.Namespace) -> int:
    from ivlr_gym.study import Study

    study = Study.load(args.file)
    if args.study_command == "list":
        print(f"{study.study}: {study.question}".rstrip(": "))
        for step in study.steps:
            print(f"  {step.name}: {step.run}")
        return 0
    only = [s for s in args.only.split(",") if s] if args.only else None
    study.run(only, dry_run=args.dry_run)
    return 0


DEBUG_ENV = "IVLR_DEBUG"
"""Set to 1 (or pass ``--debug``) to see the traceback of an error instead of its one-line message."""


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; an error of the kinds :func:`user_error` names prints as one line on
    stderr and returns 1 (``--debug`` anywhere on the line, or ``IVLR_DEBUG=1``, re-raises it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")
    args = build_parser().parse_args([a for a in argv if a != "--debug"])
    try:
        return int(args.fn(args) or 0)
    except Exception as exc:
        if debug or not user_error(exc):
            raise
        print(f"ivlr-gym {args.command}: error: {error_message(exc)}", file=sys.stderr)
        print(f"(--debug or {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 1


def user_error(exc: BaseException) -> bool:
    """Errors that are about the input, not a bug: the package's own (:class:`IVLRError`), bad
    values and missing or unreadable files (ValueError, TypeError, KeyError, IndexError,
    OSError: JSON, numpy range and HDF5 errors among them) and pyarrow's (truncated parquet)."""
    from ivlr_gym.errors import IVLRError

    if isinstance(exc, (IVLRError, ValueError, TypeError, KeyError, IndexError, OSError)):
        return True
    return any(c.__module__.startswith("pyarrow") for c in type(exc).__mro__)


def error_message(exc: BaseException) -> str:
    from ivlr_gym.errors import IVLRError

    text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    text = text or repr(exc)
    return text if isinstance(exc, IVLRError) else f"{type(exc).__name__}: {text}"


def check_output(path: str | os.PathLike, flag: str, folder: bool = False) -> Path:
    """Create ``path`` (a folder) or its parent (a file) now and check it is writable, so a
    long run is not lost to a bad output path at its end."""
    path = Path(path)
    target = path if folder else path.parent
    if folder and path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path}: is a file, not a folder")
    if not folder and path.is_dir():
        raise ValueError(f"{flag} {path}: is a folder; give a file path")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot create {target} ({exc.strerror or exc})") from exc
    if not os.access(target, os.W_OK):
        raise ValueError(f"{flag} {path}: {target} is not writable")
    return path


if __name__ == "__main__":
    sys.exit(main())
