"""``evaluate(policy, env)``: a suite's protocol, one JSON line per episode, resumable, parallel.

Episodes are identified by ``(task_id, episode)``; the seed derives from them and the base
seed, so a rerun (or another shard, or a worker process) reproduces the same episode.
"""

from __future__ import annotations

import collections
import contextlib
import inspect
import json
import multiprocessing as mp
import os
import queue as queue_mod
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterable

import gymnasium as gym

from ivlr_gym.envs.base import EpisodeSpec, SuiteEnv, episode_seed
from ivlr_gym.evaluation.config import EvalConfig
from ivlr_gym.evaluation.episode import (
    EpisodePool,
    EvaluationError,
    build_worker_env,
    describe_exception,
    failed_record,
    fatal_worker_error,
    policy_name,
    prepare_env,
    run_episode,
)
from ivlr_gym.evaluation.oracle import (
    check_oracle_support,
    oracle_identity,
    release_oracle,
)
from ivlr_gym.evaluation.policy_server import PolicyServer, served_stand_in
from ivlr_gym.evaluation.results import EPISODES_FILE, EpisodeRecord, EvalResult, identity_differences, read_records
from ivlr_gym.jsonl import append_jsonl
from ivlr_gym.trace import find_trace_hook
from ivlr_gym.writer_lock import writer_lock

DEFAULT_EPISODES = {"LIBERO": 50, "Simpler": 24}
"""Trials per task of each suite's official protocol (ManiSkill: 50, like LIBERO)."""


def episode_specs(suite_env: SuiteEnv, episodes: int, tasks: Iterable[int] | None, seed: int) -> list[EpisodeSpec]:
    known = suite_env.task_ids()
    task_ids = list(tasks) if tasks is not None else known
    unknown = [t for t in task_ids if t not in known]
    if unknown:
        raise ValueError(f"tasks {unknown} are not tasks of {suite_env.suite}; its task ids: {known}")
    return [EpisodeSpec(t, e, episode_seed(seed, t, e)) for t in task_ids for e in range(episodes)]


def default_episodes(suite_env: SuiteEnv) -> int:
    for prefix, n in DEFAULT_EPISODES.items():
        if suite_env.suite.startswith(prefix):
            return n
    return 50


def _env_id(env: gym.Env) -> str:
    return env.spec.id if env.spec is not None else type(env.unwrapped).__name__


class _Writer:
    """Appends records to ``episodes.jsonl`` and flushes each line to disk at once; before the
    first record it pins the folder (writes ``identity`` as ``config.json`` when there is none
    yet), so an evaluation that fails before its first episode leaves the folder free."""

    def __init__(self, out_dir: str | None, identity: dict[str, Any] | None = None):
        self.path = Path(out_dir) / EPISODES_FILE if out_dir else None
        self.identity = identity

    def write(self, record: EpisodeRecord) -> None:
        if self.path is None:
            return
        if self.identity is not None:
            pin_folder(self.path.parent, self.identity)
            self.identity = None
        append_jsonl(self.path, json.loads(record.to_json()))


def evaluation_identity(env: gym.Env, env_id: str, policy: Any, config: EvalConfig) -> dict[str, Any]:
    """What must match for two runs to share an out_dir: env id and its plain make kwargs,
    policy name and checkpoint (when the policy has one), the config's base seed and every
    stress wrapper with all its parameters, the env's success rule when it is not ``first``, and
    ManiSkill's ``low_poly_housing`` when on (its third-person frames differ in a few pixels).
    The other config fields (episodes, tasks, shard, workers...) choose which episodes run, not
    what an episode is. Field names and values are those of every ``config.json`` written so far."""
    kwargs = {}
    if env.spec is not None:
        for k, v in env.spec.kwargs.items():
            if k not in ("kind", "key"):
                kwargs[k] = describe_value(v)
    identity = {
        "env_id": env_id,
        "env_kwargs": kwargs,
        "policy": policy_name(policy),
        "checkpoint": getattr(policy, "checkpoint", None),
        "seed": config.seed,
        "stress": [s.describe() for s in config.stress],
    }
    settings = policy_settings(policy)
    if settings:  # evaluations before the field existed all ran policies with their defaults
        identity["policy_settings"] = settings
    if getattr(env.unwrapped, "low_poly_housing", False):  # evaluations before it all drew the full mesh
        identity["low_poly_housing"] = True
    rule = getattr(env.unwrapped, "success_rule", "first")
    if rule != "first":  # evaluations before the rule existed all ended at the first success
        identity["success_rule"] = rule
    if config.trace_source != "self":  # evaluations before the field existed all acted on their own trace
        identity["trace_source"] = config.trace_source
        identity["oracle"] = oracle_identity(env, config.trace_source)
    return identity


def describe_value(v: Any) -> Any:
    """A JSON-able stand-in for a make kwarg: plain values as they are, an object (a trace
    generator) by its class and, when it has one, its checkpoint — so an evaluation with another
    generator never resumes into this one's folder."""
    if isinstance(v, (str, int, float, bool, type(None))):
        return v
    if isinstance(v, (list, tuple)):
        return [describe_value(x) for x in v]
    if isinstance(v, dict):
        return {str(k): describe_value(x) for k, x in v.items()}
    cls = type(v)
    out = {"class": f"{cls.__module__}.{cls.__qualname__}"}
    for attr in ("name", "checkpoint"):
        if isinstance(getattr(v, attr, None), str):
            out[attr] = getattr(v, attr)
    return out


def policy_settings(policy: Any) -> dict[str, Any]:
    """The policy's own settings that are not its class's defaults (part of the evaluation
    identity): ``policy.settings()`` when it has one, else every constructor argument with a
    default whose value the policy holds under the same name (``temperature``,
    ``n_action_steps``, ``seed``...) and that differs from that default."""
    own = getattr(policy, "settings", None)
    if callable(own):
        return describe_value(dict(own()))
    try:
        params = list(inspect.signature(type(policy).__init__).parameters.values())[1:]
    except (TypeError, ValueError):
        return {}
    out = {}
    for p in params:
        variadic = p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        if p.default is inspect.Parameter.empty or variadic or not hasattr(policy, p.name):
            continue
        value = getattr(policy, p.name)
        plain = isinstance(value, (str, int, float, bool, type(None), list, tuple, dict))
        if plain and describe_value(value) != describe_value(p.default):
            out[p.name] = describe_value(value)
    return out


CONFIG_FILE = "config.json"
"""The evaluation identity of a result folder (:func:`evaluation_identity`)."""


def _check_config(out_dir: Path, config: dict[str, Any]) -> bool:
    """Refuse ``out_dir`` if it holds another evaluation, or episodes without an identity;
    True when it is already pinned to this one (its ``config.json`` matches)."""
    path = out_dir / CONFIG_FILE
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"{path} is not JSON ({exc}); it is the folder's evaluation identity: use a new out_dir"
            ) from exc
        clash = identity_differences(old, config)
        if clash:
            raise ValueError(
                f"{out_dir} holds results of another evaluation (differs in {clash}); "
                "use a new out_dir or delete the old one"
            )
        return True
    if read_records(out_dir):
        raise ValueError(
            f"{out_dir} holds episode records but no {CONFIG_FILE}, so which evaluation they belong to "
            "cannot be checked (a merge written before merges recorded it?); use a new out_dir"
        )
    return False


def pin_folder(out_dir: Path, identity: dict[str, Any]) -> None:
    """Write ``identity`` as the folder's ``config.json`` unless it has one (atomically)."""
    path = Path(out_dir) / CONFIG_FILE
    if path.exists():
        return
    tmp = path.with_name(CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(identity, indent=2))
    os.replace(tmp, path)


def check_run(env: gym.Env, policy: Any, config: EvalConfig, first: EpisodeSpec) -> None:
    """Fail now, before anything is written to ``out_dir``, on what would fail only in the first
    episode: every stress wrapper is built (its parameters checked) and a bare env never reset
    is reset once on the first episode (its make kwargs reach the simulator there)."""
    for spec in config.stress:
        spec.wrap(env)
    base = env.unwrapped
    if getattr(base, "episode", None) is None:
        base.reset(seed=first.seed, options={"task_id": first.task_id, "episode": first.episode})
    if config.video:
        try:
            import imageio.v2  # noqa: F401
        except ImportError as exc:
            raise ValueError(f"video=True needs imageio (pip install imageio imageio-ffmpeg): {exc}") from exc


def evaluate(policy: Any, env: gym.Env | str, *, config: EvalConfig | None = None, **options: Any) -> EvalResult:
    """Evaluate ``policy`` on ``env`` (an IVLR env or its id) with the suite's protocol.

    Options are the fields of :class:`~ivlr_gym.evaluation.config.EvalConfig`, given as
    keywords or as ``config=``; keywords beside a config override its fields.

    Args:
        episodes: trials per task (default: the suite's protocol, 50 for LIBERO, 24 SimplerEnv).
        tasks: task ids to run (default: every task the env covers).
        seed: base seed; each episode's seed derives from (seed, task_id, episode).
        out_dir: folder for ``episodes.jsonl`` (+ videos/storyboards); an existing one resumes.
        video, storyboard: write an mp4 / the trace storyboard per episode into ``out_dir``.
        workers: simulator processes (>1 rebuilds the env from ``env.spec`` in each).
        shard: ``"i/n"`` runs every n-th episode starting at i (merge with ``merge_results``).
        progress: show a progress bar.
        on_error: ``"raise"`` or ``"record"`` (exceptions become failed episodes).
        env_kwargs: ``gym.make`` kwargs when ``env`` is an id.
        stress: stress tests (:class:`wrappers.stress.StressSpec`, its text form such as
            ``"trace_mask:rate=0.3,mode=visual"``, or a list of them) applied to every episode.
        episode_timeout: seconds an episode may take; a stuck one (a hung simulator step) is
            killed with its worker and recorded failed, and the run goes on. Setting it runs the
            episodes in worker processes (one when ``workers`` is 1): in-process they cannot be
            interrupted.
        trace_source: ``"self"`` (the policy acts on the trace it generates), ``"oracle"`` (on
            the scripted expert's pseudo-trace of the same episode, a ceiling; its own trace is
            scored against it in each record's ``fidelity``) or ``"self+oracle"`` (on its own,
            scored against the oracle trace). See :mod:`ivlr_gym.evaluation.oracle`.
    Returns:
        An :class:`EvalResult` over every episode of this evaluation (resumed ones included).

    Example:
        >>> from ivlr_gym.evaluation import EvalConfig
        >>> cfg = EvalConfig(episodes=2, shard="0/2")
        >>> cfg.shard
        (0, 2)
        >>> # evaluate(policy, "IVLR-ManiSkill-PickCube-v0", config=cfg, seed=3)
    """
    cfg = EvalConfig.build(config, **options)
    if isinstance(env, str):
        from ivlr_gym.registration import make

        env = make(env, **cfg.env_kwargs)
    elif cfg.env_kwargs:
        raise ValueError(
            f"env_kwargs {sorted(cfg.env_kwargs)} only apply when env is an id; pass them to gym.make instead"
        )
    base = env.unwrapped
    if not isinstance(base, SuiteEnv):
        raise TypeError(f"evaluate() needs an ivlr-gym env, got {type(base).__name__}")
    if cfg.trace_source != "self":
        check_oracle_support(env, cfg.trace_source)
    env_id = _env_id(env)
    with contextlib.ExitStack() as stack:  # the folder's writer lock, for the whole run
        return _evaluate(env, base, env_id, policy, cfg, stack)


def _evaluate(
    env: gym.Env, base: SuiteEnv, env_id: str, policy: Any, cfg: EvalConfig, stack: contextlib.ExitStack
) -> EvalResult:
    n_episodes = cfg.episodes if cfg.episodes is not None else default_episodes(base)
    specs = episode_specs(base, n_episodes, cfg.tasks, cfg.seed)
    if cfg.shard is not None:
        specs = specs[cfg.shard[0] :: cfg.shard[1]]
    done: dict[tuple, EpisodeRecord] = {}
    identity = None
    if cfg.out_dir is not None:
        out = Path(cfg.out_dir)
        if out.exists() and not out.is_dir():
            raise ValueError(f"out_dir {out} is a file, not a folder")
        fresh = not out.exists()
        stack.enter_context(writer_lock(out, "evaluation"))  # before the identity is read
        try:
            identity = evaluation_identity(env, env_id, policy, cfg)
            if not fresh and _check_config(out, identity):
                identity = None  # pinned already
            elif specs:  # a fresh folder: what fails in the first episode must fail before it is written
                check_run(env, policy, cfg, specs[0])
        except BaseException:
            if fresh:  # refused before anything was written: leave no folder behind
                shutil.rmtree(out, ignore_errors=True)
            raise
        if not os.access(out, os.W_OK):
            raise ValueError(f"out_dir {out} is not writable")
        # episodes that errored or whose worker died are run again; the newest record wins
        done = {r.key: r for r in read_records(out) if r.error is None}
    records: list[EpisodeRecord] = []
    todo: list[EpisodeSpec] = []
    for s in specs:
        rec = done.get((env_id, s.task_id, s.episode))
        if rec is not None:
            records.append(rec)
        else:
            todo.append(s)
    writer = _Writer(cfg.out_dir, identity)  # the folder is pinned with its first record

    from tqdm.auto import tqdm

    bar = tqdm(total=len(specs), initial=len(records), disable=not cfg.progress, desc=env_id)

    def finish(rec: EpisodeRecord) -> None:
        rec.trace_source = cfg.trace_source  # failed records too
        writer.write(rec)
        records.append(rec)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r.success for r in records) / len(records):.2f}")

    try:
        in_process = cfg.workers == 1 and cfg.episode_timeout is None and not cfg.policy_server
        if todo and in_process and cfg.backend == "local":
            _run_in_process(env, policy, todo, cfg, env_id, finish)
        elif todo:
            if env.spec is None:
                raise ValueError(
                    "worker processes (workers > 1 or episode_timeout) need an env made with gym.make: "
                    "they rebuild env.spec"
                )
            hook = find_trace_hook(env)
            rebind = hook is not None and hook.trace_generator is policy
            if cfg.backend == "ray":
                from ivlr_gym.evaluation.ray_pool import RayPool

                RayPool(env_id, env.spec, policy, rebind, todo, cfg, base, finish).run()
            else:
                WorkerPool(env_id, env.spec, policy, rebind, todo, cfg, base, finish).run()
    finally:
        bar.close()
    return EvalResult(records, policy_name(policy))


def _run_in_process(
    env: gym.Env,
    policy: Any,
    todo: list[EpisodeSpec],
    cfg: EvalConfig,
    env_id: str,
    finish: Callable[[EpisodeRecord], None],
) -> None:
    base = env.unwrapped
    env = prepare_env(env, policy, cfg.stress, cfg.trace_source)
    try:
        for spec in todo:
            try:
                rec = run_episode(env, policy, spec, cfg, env_id)
            except Exception as exc:
                if cfg.on_error == "raise":
                    raise
                rec = failed_record(env_id, base.suite, base.task_names, spec, describe_exception(exc))
            finish(rec)
    finally:
        release_oracle(env)  # the expert's env is ours; the evaluated env is the caller's


# ---- worker processes ----------------------------------------------------------------------
DIE_AFTER_REPORT_ENV = "IVLR_EVAL_TEST_DIE_AFTER_REPORT"
"""Tests only: a worker exits right after reporting the episode with this index."""


def _worker_main(
    env_id: str, payload: bytes, rebind: bool, tasks: Any, results: Any, server: tuple | None = None
) -> None:
    """One simulator per process (:func:`build_worker_env`), running the episodes sent on
    ``tasks``; with ``server`` (a policy server's channel) its policy is a ``ServedPolicy``."""
    try:
        env, policy, config = build_worker_env(payload, rebind)
        if server is not None:
            policy.connect(*server)
    except Exception as exc:  # the same failure would repeat in every worker: stop the run
        results.put(("fatal", (describe_exception(exc), traceback.format_exc())))
        return
    while True:
        spec = tasks.get()
        if spec is None:
            break
        results.put(("begin", (asdict(spec),)))
        try:
            rec = run_episode(env, policy, spec, config, env_id)
            results.put(("ok", (asdict(spec), asdict(rec))))
        except Exception as exc:
            results.put(("error", (asdict(spec), describe_exception(exc), traceback.format_exc())))
        if os.environ.get(DIE_AFTER_REPORT_ENV) == str(spec.episode):  # test hook: die right after reporting
            results.close()
            results.join_thread()
            os._exit(3)
    env.close()


@dataclass
class _Slot:
    proc: Any
    tasks: Any
    spec: EpisodeSpec | None = None
    """The episode this worker holds (sent, not yet reported)."""
    since: float | None = None
    """When the worker began running it (its ``begin`` message), for the episode timeout."""
    token: int | None = None
    """Its channel to the policy server, if one serves the policy."""


class WorkerPool(EpisodePool):
    """Hands episodes to worker processes and keeps, per slot, which episode it holds and
    whether the worker began it — so every episode is recorded exactly once: by its worker's
    report, or as failed when the worker dies while running it or runs past
    ``config.episode_timeout`` (the worker is then killed). An episode whose worker died before
    beginning it never ran: it goes back to the queue (twice at most). A dead worker is replaced
    while episodes remain; results for episodes no slot holds any more are ignored."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # EpisodePool's arguments
        self.ctx = mp.get_context("spawn")
        self.server: PolicyServer | None = None
        super().__init__(*args, **kwargs)
        self.results = self.ctx.Queue()
        self.pending = list(reversed(self.todo))
        self.slots: dict[int, _Slot] = {}
        self.unstarted: collections.Counter = collections.Counter()
        """Per episode, how often a worker died holding it before beginning it."""

    def for_workers(self, env_spec: Any, policy: Any) -> tuple[Any, Any]:
        if not self.config.policy_server:
            return env_spec, policy
        self.server = PolicyServer(policy, self.ctx)  # the policy stays here; the workers get a stand-in
        stand_in = served_stand_in(policy)
        if self.rebind:  # the env's trace generator is the policy: the stand-in there too
            env_spec = replace(env_spec, kwargs={**env_spec.kwargs, "trace_generator": stand_in})
        return env_spec, stand_in

    # ---- slots ------------------------------------------------------------------------------
    def start(self, wid: int) -> None:
        tasks = self.ctx.Queue()
        channel = None
        if self.server is not None:
            if wid in self.slots and self.slots[wid].token is not None:
                self.server.retire(self.slots[wid].token)
            channel = self.server.channel()
        proc = self.ctx.Process(
            target=_worker_main,
            args=(self.env_id, self.payload, self.rebind, tasks, self.results, channel),
            daemon=True,
        )
        proc.start()
        self.slots[wid] = _Slot(proc, tasks, token=None if channel is None else channel[0])
        self.assign(wid)

    def assign(self, wid: int) -> None:
        """Give slot ``wid`` its next episode (None: stop) — or a fresh process if it died."""
        slot = self.slots[wid]
        if not slot.proc.is_alive():
            if self.pending:
                self.start(wid)
            return
        slot.spec = self.pending.pop() if self.pending else None
        slot.since = None
        slot.tasks.put(slot.spec)

    def holder(self, spec_dict: dict[str, Any]) -> int | None:
        for wid, slot in self.slots.items():
            if slot.spec is not None and asdict(slot.spec) == spec_dict:
                return wid
        return None

    def fail(self, wid: int, error: str) -> None:
        slot = self.slots[wid]
        self.record_failed(slot.spec, error)
        slot.spec = None

    # ---- messages -----------------------------------------------------------------------------
    def handle(self, kind: str, payload: Any) -> None:
        if kind == "fatal":
            raise fatal_worker_error(*payload)
        spec_dict = payload[0]
        wid = self.holder(spec_dict)
        if wid is None:  # already recorded (its worker was declared dead or timed out)
            return
        slot = self.slots[wid]
        if kind == "begin":
            slot.since = time.monotonic()
            return
        if kind == "ok":
            self.finish(EpisodeRecord.from_dict(payload[1]))
        elif self.config.on_error == "raise":
            raise EvaluationError(f"episode {spec_dict} failed in a worker:\n{payload[2]}")
        else:
            self.record_failed(EpisodeSpec(**spec_dict), payload[1])
        slot.spec = None
        self.assign(wid)

    def drain(self) -> None:
        while True:
            try:
                self.handle(*self.results.get_nowait())
            except queue_mod.Empty:
                return

    # ---- the loop -----------------------------------------------------------------------------
    def check_workers(self) -> None:
        """Record the episode of a worker that died holding it, or that ran past the timeout."""
        timeout = self.config.episode_timeout
        for wid, slot in list(self.slots.items()):
            if slot.spec is None:
                continue
            if not slot.proc.is_alive():
                time.sleep(0.1)  # let a result the worker sent before dying arrive
                self.drain()
                if slot is not self.slots[wid] or slot.spec is None:
                    continue
                if slot.since is None and self.unstarted[slot.spec] < 2:
                    # it died before beginning this episode (e.g. right after its last report):
                    # the episode never ran, so it goes back to the queue instead of failing
                    self.unstarted[slot.spec] += 1
                    self.pending.append(slot.spec)
                    slot.spec = None
                else:
                    self.fail(wid, f"worker process died (exit code {slot.proc.exitcode})")
                self.assign(wid)
            elif timeout is not None and slot.since is not None and time.monotonic() - slot.since > timeout:
                slot.proc.kill()
                slot.proc.join(timeout=10)
                self.drain()  # it may have finished just now
                if slot is self.slots[wid] and slot.spec is not None:
                    self.fail(wid, f"episode timed out after {timeout:g} s (worker killed)")
                    self.assign(wid)

    def run(self) -> None:
        for wid in range(self.workers):
            self.start(wid)
        try:
            while any(s.spec is not None for s in self.slots.values()):
                if self.server is not None:  # the policy's requests first: the workers wait on them
                    self.server.serve(timeout=0.05)
                    self.drain()
                else:
                    try:
                        self.handle(*self.results.get(timeout=0.5))
                    except queue_mod.Empty:
                        pass
                self.check_workers()
        finally:
            self.close()

    def close(self) -> None:
        for slot in self.slots.values():
            if slot.proc.is_alive():
                slot.tasks.put(None)
        for slot in self.slots.values():
            slot.proc.join(timeout=10)
            if slot.proc.is_alive():
                slot.proc.terminate()
