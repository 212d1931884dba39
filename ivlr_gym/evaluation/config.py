"""``EvalConfig``: every option of :func:`ivlr_gym.evaluate`, validated in one place.

``evaluate(policy, env, episodes=5, workers=2)`` builds one from its keywords;
``evaluate(policy, env, config=cfg, seed=3)`` takes a prepared one, the keywords beside it
overriding its fields (as :func:`dataclasses.replace` would).
"""

from __future__ import annotations

import dataclasses
import difflib
import numbers
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from ivlr_gym.distributed import check_backend
from ivlr_gym.entry_points import STRESS_PARSER, load_entry_point

if TYPE_CHECKING:
    import gymnasium as gym


@runtime_checkable
class StressTest(Protocol):
    """What ``evaluate`` needs of a stress test (:class:`wrappers.stress.StressSpec` is one):
    picklable, so worker processes rebuild it, and describable, so a stressed run never
    resumes into another run's folder."""

    def wrap(self, env: "gym.Env") -> "gym.Env":
        """The env wrapped in the stress wrapper (outside the trace wrapper)."""
        ...

    def describe(self) -> dict[str, Any]:
        """Kind and every parameter, defaults included (part of the evaluation identity)."""
        ...


ON_ERROR = ("raise", "record")
TRACE_SOURCES = ("self", "oracle", "self+oracle")
"""``EvalConfig.trace_source`` values (see the field's docstring)."""


@dataclass(frozen=True)
class EvalConfig:
    """How :func:`ivlr_gym.evaluate` runs a suite's protocol. Values are normalised on
    construction (``shard="0/2"`` becomes ``(0, 2)``, stress text becomes specs), so a config
    can be stored, compared and handed to worker processes as it is."""

    episodes: int | None = None
    """Trials per task (None: the suite's protocol, 50 for LIBERO, 24 SimplerEnv)."""
    tasks: tuple[int, ...] | None = None
    """Task ids to run (None: every task the env covers)."""
    seed: int = 0
    """Base seed; each episode's seed derives from (seed, task_id, episode)."""
    out_dir: str | None = None
    """Folder for ``episodes.jsonl`` (+ videos/storyboards); an existing one resumes."""
    video: bool = False
    storyboard: bool = False
    workers: int = 1
    """Simulator processes (> 1 rebuilds the env from ``env.spec`` in each)."""
    shard: tuple[int, int] | None = None
    """``(i, n)`` (or ``"i/n"``): run every n-th episode starting at i (merge with ``merge_results``)."""
    progress: bool = True
    on_error: str = "raise"
    """``raise``: stop at the first exception (records so far are kept); ``record``: record
    it as a failed episode and go on. A worker process that dies is always recorded."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """``gym.make`` kwargs when ``env`` is given as an id."""
    stress: tuple[StressTest, ...] = ()
    """Stress tests applied outside the trace wrapper, in order: :class:`StressTest` objects,
    their text form (``"trace_mask:rate=0.3,mode=visual"``), or a list of them."""
    episode_timeout: float | None = None
    """Seconds one episode may take; a stuck one (a hung simulator step) is killed with its
    worker and recorded failed. Setting it runs the episodes in worker processes (one when
    ``workers`` is 1): in-process they cannot be interrupted."""
    trace_source: str = "self"
    """Which trace the policy acts on (:data:`TRACE_SOURCES`): ``self`` (its own, the default),
    ``oracle`` (the scripted expert's pseudo-trace of the same episode: a ceiling, see
    :mod:`ivlr_gym.evaluation.oracle`) or ``self+oracle`` (its own, with the oracle trace built
    beside it for trace fidelity and the storyboard)."""
    backend: str = "local"
    """Where the episodes run (:data:`ivlr_gym.distributed.BACKENDS`): ``local`` (this process, or ``workers``
    processes of this machine) or ``ray`` (``workers`` Ray actors, each holding one env, on a
    local Ray or the cluster at ``ray_address``). Records and folders are the same either way:
    a folder one backend began, the other resumes."""
    ray_address: str | None = None
    """With ``backend="ray"``: the cluster to join (``"auto"``, ``"ray://host:10001"``, ...);
    None joins ``RAY_ADDRESS`` when set, else starts a fresh local Ray for the evaluation and
    stops it afterwards."""

    policy_server: bool = False
    """Keep the policy in this process and let the ``workers`` env processes send it their decode
    requests (the trace at reset, a chunk every K steps), answered in batches: one model for all
    simulators, as a GPU wants it (:mod:`ivlr_gym.evaluation.policy_server`). The records are
    those of workers holding their own copy; local backend only."""

    def __post_init__(self) -> None:
        for name, value in self._normalised().items():
            object.__setattr__(self, name, value)  # frozen: normalised once, here

    def _normalised(self) -> dict[str, Any]:
        _check_field_types(self)
        if (self.video or self.storyboard) and not self.out_dir:
            which = "video" if self.video else "storyboard"
            raise ValueError(f"{which}=True writes files into out_dir, which is not set; give out_dir (--out DIR)")
        if self.on_error not in ON_ERROR:
            raise ValueError(f"on_error must be 'raise' or 'record', got {self.on_error!r}")
        if self.episode_timeout is not None and not self.episode_timeout > 0:
            raise ValueError(f"episode_timeout must be > 0 seconds, got {self.episode_timeout}")
        check_backend(self.backend, self.ray_address)
        if self.policy_server and self.backend != "local":
            raise ValueError("policy_server serves the env processes of this machine: use it with backend='local'")
        if self.trace_source not in TRACE_SOURCES:
            close = difflib.get_close_matches(str(self.trace_source), TRACE_SOURCES, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(
                f"trace_source must be one of {', '.join(map(repr, TRACE_SOURCES))}, got {self.trace_source!r}.{hint}"
            )
        episodes, tasks = self.episodes, self.tasks
        return {
            "episodes": None if episodes is None else _count("episodes", episodes, "trials per task, e.g. episodes=50"),
            "tasks": None if tasks is None else _task_ids(tasks),
            "seed": _natural("seed", self.seed, "an int base seed >= 0, e.g. seed=0"),
            "out_dir": os.fspath(self.out_dir) if self.out_dir else None,
            "workers": _count("workers", self.workers, "workers=1 runs in this process"),
            "shard": parse_shard(self.shard),
            "env_kwargs": dict(self.env_kwargs or {}),
            "stress": stress_tests(self.stress),
        }

    @classmethod
    def build(cls, config: "EvalConfig | None" = None, **options: Any) -> "EvalConfig":
        """``config`` with ``options`` (field names) overriding its fields; an unknown name is
        an error that lists the fields."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in options if k not in names]
        if unknown:
            close = difflib.get_close_matches(unknown[0], names, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise TypeError(f"unknown evaluate() option {unknown[0]!r}.{hint} EvalConfig fields: {', '.join(names)}")
        if config is None:
            return cls(**options)
        if not isinstance(config, cls):
            raise TypeError(f"config must be an EvalConfig, got {type(config).__name__}")
        return dataclasses.replace(config, **options) if options else config


def parse_shard(shard: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """``"i/n"`` → (i, n) with 0 <= i < n."""
    if shard is None:
        return None
    if isinstance(shard, str):
        try:
            i, n = (int(x) for x in shard.split("/"))
        except ValueError:
            raise ValueError(f"shard must look like 'i/n' (e.g. '0/4'), got {shard!r}") from None
    else:
        i, n = shard
    if not 0 <= i < n:
        raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
    return int(i), int(n)


def stress_tests(stress: Any) -> tuple[StressTest, ...]:
    """``None``, one stress test (or its text form) or a list of them → a tuple of tests; text
    is parsed by :data:`ivlr_gym.entry_points.STRESS_PARSER` (``wrappers.stress``)."""
    if stress is None:
        return ()
    items = [stress] if isinstance(stress, (str, StressTest)) else list(stress)
    out = []
    for item in items:
        if isinstance(item, str):
            item = load_entry_point(STRESS_PARSER)(item)
        if not isinstance(item, StressTest):
            raise TypeError(
                f"stress item {item!r} is neither a stress spec (wrap(env), describe()) nor its "
                "text form such as 'trace_mask:rate=0.3,mode=visual'"
            )
        out.append(item)
    return tuple(out)


def _task_ids(tasks: Any) -> tuple[int, ...]:
    fix = "a list of task ids, e.g. tasks=[0, 3]"
    if isinstance(tasks, (numbers.Integral, str)):
        raise TypeError(f"tasks must be {fix}, got {tasks!r}")
    ids = tuple(_integer("tasks", t, fix) for t in tasks)
    if len(set(ids)) != len(ids):
        raise ValueError(f"tasks {list(ids)} names a task twice ({fix}, each once)")
    return ids


def _integer(name: str, value: Any, fix: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int ({fix}), got {value!r}")
    return int(value)


def _natural(name: str, value: Any, fix: str) -> int:
    value = _integer(name, value, fix)
    if value < 0:
        raise ValueError(f"{name} must be >= 0 ({fix}), got {value}")
    return value


_PLAIN_TYPES = {"bool": (bool,), "str": (str,), "float": (numbers.Real,)}
"""Type checks of the fields whose hint is one of these (optionally ``| None``); the others
(counts, tasks, shard, stress) have their own normalisers above."""


def _check_field_types(config: "EvalConfig") -> None:
    """Every plain field holds its declared type: ``progress="no"`` or ``episode_timeout="5"``
    is an error naming the field, the value and the type, not a failure deep in the run."""
    for f in dataclasses.fields(config):
        hint = str(f.type).replace(" ", "")
        optional = hint.endswith("|None")
        allowed = _PLAIN_TYPES.get(hint[: -len("|None")] if optional else hint)
        value = getattr(config, f.name)
        if allowed is None or (optional and value is None) or f.name == "out_dir":  # out_dir: below
            continue
        if isinstance(value, bool) and bool not in allowed or not isinstance(value, allowed):
            kind = hint.replace("|", " or ")
            raise TypeError(f"EvalConfig.{f.name} must be {kind}, got {value!r} ({type(value).__name__})")
    if not isinstance(config.env_kwargs, (dict, type(None))):
        raise TypeError(f"EvalConfig.env_kwargs must be a dict of gym.make kwargs, got {config.env_kwargs!r}")
    if config.out_dir is not None and not isinstance(config.out_dir, (str, os.PathLike)):
        raise TypeError(f"EvalConfig.out_dir must be a folder path, got {config.out_dir!r}")


def _count(name: str, value: Any, fix: str) -> int:
    value = _integer(name, value, fix)
    if value < 1:
        raise ValueError(f"{name} must be >= 1 ({fix}), got {value}")
    return value
