"""Episode records and the result tables built from them (JSON lines on disk, resumable)."""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable

EPISODES_FILE = "episodes.jsonl"


@dataclass
class EpisodeRecord:
    """One finished (or crashed) episode; one JSON line in ``episodes.jsonl``."""

    env_id: str
    suite: str
    task_id: int
    task_name: str
    episode: int
    seed: int
    success: bool
    """Under the env's ``success_rule`` (``ivlr_gym.envs.base.SUCCESS_RULES``)."""
    length: int
    grasp: bool | None = None
    success_once: bool | None = None
    """Some step succeeded (ManiSkill's ``success_once``)."""
    success_at_end: bool | None = None
    """The final step succeeded (ManiSkill's ``success_at_end``; SimplerEnv's official score)."""
    success_rule: str | None = None
    trace_seconds: float | None = None
    policy_ms_per_step: float | None = None
    wall_seconds: float = 0.0
    finished_at: float | None = None
    """Unix time the episode ended (throughput measurements, debugging shard timing)."""
    error: str | None = None
    video: str | None = None
    storyboard: str | None = None
    trace_source: str = "self"
    """The trace the policy acted on (``EvalConfig.trace_source``; records before it: ``self``)."""
    oracle_expert_success: bool | None = None
    """Whether the scripted expert solved the episode it made the oracle trace from (its trace is
    used either way); None without an oracle trace."""
    fidelity: dict[str, Any] | None = None
    """The self trace scored against the oracle trace (:class:`ivlr_gym.evaluation.fidelity.TraceFidelity`)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.env_id, self.task_id, self.episode)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EpisodeRecord":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def read_records(path: str | os.PathLike) -> list[EpisodeRecord]:
    """Read ``episodes.jsonl``; a torn last line (crash mid-write) is skipped with a warning."""
    path = Path(path)
    if path.is_dir():
        path = path / EPISODES_FILE
    if not path.exists():
        return []
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(EpisodeRecord.from_dict(json.loads(line)))
        except (json.JSONDecodeError, TypeError) as exc:
            glued = line.rfind('{"env_id"')  # a whole record appended to a torn one (versions before the tail repair)
            try:
                records.append(EpisodeRecord.from_dict(json.loads(line[glued:])))
                continue
            except (json.JSONDecodeError, TypeError):
                pass
            warnings.warn(f"{path}:{n}: unreadable episode record skipped ({exc}); it will be re-run")
    return records


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(vals) / len(vals) if vals else None


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _num(x: float | None, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def _rate(records: list["EpisodeRecord"], attr: str) -> float | None:
    """Mean of a boolean record field over the records that have it."""
    vals = [getattr(r, attr) for r in records if getattr(r, attr) is not None]
    return sum(vals) / len(vals) if vals else None


RULE_NOTES = {
    "first": "an episode ends at its first success",
    "end": "the whole budget runs and the final step is scored",
    "once": "the whole budget runs and any successful step counts",
}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sound at 0 and n successes, unlike the
    normal approximation)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def comparison_table(results: Iterable["EvalResult"]) -> str:
    """Markdown, one row per policy: successes / episodes, rate with its 95 % Wilson interval,
    grasp rate, mean episode length, trace-generation seconds, policy ms per step."""
    lines = [
        "| Policy | Success | Rate (%) | 95 % CI (%) | Rule | Grasp (%) | Mean length | Trace (s) | Policy (ms/step) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        k, n = sum(r.success for r in res.records), len(res.records)
        lo, hi = wilson_interval(k, n)
        lines.append(
            f"| {res.label} | {k}/{n} | {_pct(k / n if n else None)} | {100 * lo:.1f}–{100 * hi:.1f} "
            f"| {res.success_rule or '–'} | {_pct(_rate(res.records, 'grasp'))} "
            f"| {_num(_mean(r.length for r in res.records), '.1f')} "
            f"| {_num(_mean(r.trace_seconds for r in res.records), '.2f')} "
            f"| {_num(_mean(r.policy_ms_per_step for r in res.records), '.2f')} |"
        )
    return "\n".join(lines)


@dataclass
class EvalResult:
    """Per-task and per-suite success over a set of episode records."""

    records: list[EpisodeRecord]
    policy_name: str = "policy"

    def _by(self, key) -> dict[Any, list[EpisodeRecord]]:
        groups: dict[Any, list[EpisodeRecord]] = {}
        for r in sorted(self.records, key=lambda r: (r.suite, r.task_id, r.episode)):
            groups.setdefault(key(r), []).append(r)
        return groups

    def per_task(self) -> list[dict[str, Any]]:
        rows = []
        for (suite, task_id), recs in self._by(lambda r: (r.suite, r.task_id)).items():
            rows.append(
                {
                    "suite": suite,
                    "task_id": task_id,
                    "task_name": recs[0].task_name,
                    "episodes": len(recs),
                    "success": sum(r.success for r in recs) / len(recs),
                    "success_once": _rate(recs, "success_once"),
                    "success_at_end": _rate(recs, "success_at_end"),
                    "grasp": _rate(recs, "grasp"),
                    "mean_length": _mean(r.length for r in recs),
                    "trace_seconds": _mean(r.trace_seconds for r in recs),
                    "policy_ms_per_step": _mean(r.policy_ms_per_step for r in recs),
                    "errors": sum(r.error is not None for r in recs),
                }
            )
        return rows

    def per_suite(self) -> dict[str, dict[str, Any]]:
        """Suite → success (mean over its tasks' episodes), grasp, episode count."""
        out = {}
        for suite, recs in self._by(lambda r: r.suite).items():
            out[suite] = {
                "episodes": len(recs),
                "success": sum(r.success for r in recs) / len(recs),
                "grasp": _rate(recs, "grasp"),
                "errors": sum(r.error is not None for r in recs),
            }
        return out

    @property
    def trace_source(self) -> str:
        """The trace the records' policy acted on (``mixed`` if they differ)."""
        sources = {r.trace_source for r in self.records} or {"self"}
        return sources.pop() if len(sources) == 1 else "mixed"

    @property
    def label(self) -> str:
        """The policy's name, with the trace source when it is not its own trace."""
        source = self.trace_source
        return self.policy_name if source in ("self", "self+oracle") else f"{self.policy_name} ({source} trace)"

    def fidelity_table(self) -> str | None:
        """Markdown means of the episodes' trace fidelity (None when no episode has one)."""
        from ivlr_gym.evaluation.fidelity import fidelity_table

        fids = [r.fidelity for r in self.records if r.fidelity]
        if not fids:
            return None
        return fidelity_table([(self.label, fids, _rate(self.records, "oracle_expert_success"))])

    @property
    def success_rate(self) -> float:
        return sum(r.success for r in self.records) / max(len(self.records), 1)

    @property
    def success_rule(self) -> str | None:
        """The rule the records were scored by (``mixed`` if they differ)."""
        rules = {r.success_rule for r in self.records if r.success_rule is not None}
        return None if not rules else rules.pop() if len(rules) == 1 else "mixed"

    def table(self) -> str:
        """Markdown: a paper-style summary row (suites as columns), then the per-task table."""
        suites = self.per_suite()
        names = list(suites)
        head = "| Method | " + " | ".join(names) + (" | Average |" if len(names) > 1 else " |")
        sep = "|---" * (len(names) + 1 + (len(names) > 1)) + "|"
        vals = [_pct(suites[s]["success"]) for s in names]
        if len(names) > 1:
            vals.append(_pct(sum(suites[s]["success"] for s in names) / len(names)))
        lines = [head, sep, f"| {self.label} | " + " | ".join(vals) + " |", ""]
        rule = self.success_rule
        if rule is not None:
            lines += [f"Success rule: `{rule}` ({RULE_NOTES.get(rule, 'episodes scored by different rules')}).", ""]
        lines.append(
            "| Suite | Task | Episodes | Success (%) | Once (%) | At end (%) | Grasp (%) | Mean length | Trace (s) "
            "| Policy (ms/step) | Errors |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
        for row in self.per_task():
            lines.append(
                f"| {row['suite']} | {row['task_id']}: {row['task_name']} | {row['episodes']} "
                f"| {_pct(row['success'])} | {_pct(row['success_once'])} | {_pct(row['success_at_end'])} "
                f"| {_pct(row['grasp'])} | {_num(row['mean_length'], '.1f')} "
                f"| {_num(row['trace_seconds'], '.2f')} | {_num(row['policy_ms_per_step'], '.2f')} "
                f"| {row['errors']} |"
            )
        fidelity = self.fidelity_table()
        if fidelity is not None:
            lines += [
                "",
                "Trace fidelity (the self-generated trace scored against the expert's oracle trace of the "
                "same episode):",
                "",
                fidelity,
            ]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy_name,
            "success": self.success_rate,
            "success_rule": self.success_rule,
            "trace_source": self.trace_source,
            "suites": self.per_suite(),
            "tasks": self.per_task(),
            "episodes": [asdict(r) for r in self.records],
        }

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def load(cls, folder: str | os.PathLike, policy_name: str = "policy") -> "EvalResult":
        return cls(read_records(folder), policy_name)


def identity_differences(a: dict[str, Any], b: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Fields where two evaluation identities (``config.json``) differ: field → (a's, b's)."""
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def differences_text(diff: dict[str, tuple[Any, Any]]) -> str:
    """:func:`identity_differences` as ``"field: a's vs b's; …"`` for an error message."""
    return "; ".join(f"{k}: {a!r} vs {b!r}" for k, (a, b) in diff.items())


def read_identity(folder: Path, action: str) -> dict[str, Any]:
    """A result folder's ``config.json``; errors say ``cannot <action> <folder>: …``."""
    path = folder / "config.json"
    if not path.is_file():
        raise ValueError(
            f"cannot {action} {folder}: it has no config.json (the evaluation identity written by "
            "evaluate() or merge), so what its episodes are cannot be checked"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"cannot {action} {folder}: {path} is not JSON ({exc})") from exc


def _check_same_evaluation(folders: list[Path]) -> dict[str, Any]:
    """Shards merge only if each has a ``config.json`` (the evaluation identity) and they agree;
    returns that identity."""
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"cannot merge {folder}: no such folder (a mistyped shard?)")
        if not (folder / EPISODES_FILE).is_file():
            raise FileNotFoundError(
                f"cannot merge {folder}: it has no {EPISODES_FILE} (no episode of that shard finished?)"
            )
    configs = [(f, read_identity(f, "merge shard")) for f in folders]
    first, ref = configs[0]
    for folder, cfg in configs[1:]:
        diff = identity_differences(ref, cfg)
        if diff:
            raise ValueError(
                f"cannot merge {folder} into {first}: they are different evaluations ({differences_text(diff)})"
            )
    return ref


def merge_results(folders: Iterable[str | os.PathLike], out: str | os.PathLike | None = None) -> EvalResult:
    """Join the episode files of several shards: one record per episode key, a finished
    episode over an errored one, otherwise the later record (a rerun's).

    Every shard must exist and carry the same ``config.json``; ``out`` gets that identity too (so
    a later ``evaluate`` of another policy into it is refused). An ``out`` that already holds
    results must be the same evaluation; its records are merged in first (nothing is lost).

    Raises:
        FileNotFoundError: a shard folder (or its ``episodes.jsonl``) does not exist.
        ValueError: the shards (or ``out``) are different evaluations, or one has no identity.
    """
    folders = [Path(f) for f in folders]
    if not folders:
        raise ValueError("merge needs at least one shard folder")
    identity = _check_same_evaluation(folders)
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"cannot merge into {out}: it is a file, not a folder")
        if (out / EPISODES_FILE).is_file() or (out / "config.json").is_file():
            diff = identity_differences(read_identity(out, "merge into"), identity)
            if diff:
                detail = "; ".join(f"{k}: {b!r} vs {a!r}" for k, (a, b) in diff.items())
                raise ValueError(f"cannot merge into {out}: it holds another evaluation ({detail})")
            if out.resolve() not in {f.resolve() for f in folders}:
                folders = [out, *folders]
    seen: dict[tuple, EpisodeRecord] = {}
    for folder in folders:
        for rec in read_records(folder):
            old = seen.get(rec.key)
            if old is None or old.error is not None or rec.error is None:
                seen[rec.key] = rec
    result = EvalResult(list(seen.values()), identity.get("policy", "policy"))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for name, text in (
            ("config.json", json.dumps(identity, indent=2)),
            (EPISODES_FILE, "".join(rec.to_json() + "\n" for rec in sorted(result.records, key=lambda r: r.key))),
        ):
            tmp = out / (name + ".tmp")
            tmp.write_text(text)
            os.replace(tmp, out / name)
    return result
