"""The paper's experiment grid (§4): policies × envs × settings, each cell one
``ivlr_gym.evaluate`` run, and the tables and chart built from the cells.

Rows are IVLR checkpoints (their variant names the row: Table 3 is the rows of the four
variants) and reference policies — the privileged scripted experts as upper bound where one
exists, random as lower bound, any ``module:Class`` with ``predict`` or ``act``. Settings are
the base protocol and the stress tests (:mod:`wrappers.stress`). Each cell has its own folder,
named by a digest of everything that defines it (policy, checkpoint, env, stress and all their
parameters, seed), so rerunning the grid resumes finished cells and a changed parameter starts
a new evaluation instead of mixing with an old one. Every number is reported with its episode
count and 95 % Wilson interval.

Training-seed replicates (rows with the same ``group``: the ``seed<N>/`` runs of
``ivlr-gym train --seeds``) are reported as one row: every seed's rate, their mean and range,
a 95 % interval over seeds and episodes together (``replicate_summary`` of
:mod:`ivlr_gym.evaluation.replicates`: a two-stage bootstrap, stratified by task) and the
Wilson interval over the pooled episodes beside it.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ivlr_gym.evaluation.replicates import replicate_text, summary_from_counts, task_counts
from ivlr_gym.evaluation.results import EvalResult, wilson_interval

TRACE_VARIANTS = ("full", "text_only", "vision_only", "no_trace")
"""Table 3's rows, in the paper's order."""


@dataclass(frozen=True)
class Setting:
    """A column of Table 4: a name and the stress wrappers applied (none: the base protocol)."""

    name: str
    stress: tuple[str, ...] = ()
    needs_trace: bool = False
    """Meaningless for a policy that reads no trace (its cell is left empty)."""
    trace_source: str = "self"
    """The trace the policy acts on (:attr:`ivlr_gym.EvalConfig.trace_source`): its own, or the
    scripted expert's pseudo-trace of the same episode (``oracle``: the ceiling of a perfect planner)."""


ORACLE_SETTING = Setting("oracle_trace", needs_trace=True, trace_source="oracle")
"""The base protocol acting on the oracle trace: beside each trace variant's base cell in Table 3."""

DEFAULT_SETTINGS = (
    Setting("base"),
    Setting("ee_perturbation_2cm", ("ee_perturbation:distance=0.02",)),
    Setting("trace_mask_text_30", ("trace_mask:rate=0.3,mode=text",), needs_trace=True),
    Setting("trace_mask_visual_30", ("trace_mask:rate=0.3,mode=visual",), needs_trace=True),
    Setting("stale_trace", ("stale_trace",)),
    ORACLE_SETTING,
)
"""The paper's stress tests (2 cm end-effector perturbation, 30 % trace masking in text and in
visual mode), the stale trace beyond it, and the oracle-trace ceiling."""

CONTROL_SETTINGS = (
    Setting("foreign_trace", ("foreign_trace",), needs_trace=True),
    Setting("keyframes_removed", ("trace_mask:rate=1,mode=visual",), needs_trace=True),
    Setting("empty_trace", ("trace_mask:rate=1,mode=stages",), needs_trace=True),
)
"""The trace's parts at evaluation, beside Table 3: the trace made for another task's episode
(a gain that survives it is not the trace's content), every keyframe removed (captions kept),
and the empty trace."""

SETTINGS = {s.name: s for s in DEFAULT_SETTINGS + CONTROL_SETTINGS}
"""Every named setting ``compare_baselines.py --settings`` accepts."""


@dataclass(frozen=True)
class Row:
    """A policy of the grid: ``policy`` is a short name or ``module:Class``."""

    name: str
    policy: str
    checkpoint: str | None = None
    kwargs: tuple[tuple[str, Any], ...] = ()
    kind: str = "reference"
    """``ivlr`` (a trained checkpoint) or ``reference`` (experts, random, external)."""
    group: str | None = None
    """Training-seed replicates: the name of the row group this row is one seed of (the tables
    show the group as one row). Not part of the evaluation identity."""
    train_seed: int | None = None
    """The training seed of a replicate."""

    def build(self) -> Any:
        from ivlr_gym.cli import load_policy

        return load_policy(self.policy, self.checkpoint, dict(self.kwargs))


@dataclass
class Cell:
    row: str
    kind: str
    env_id: str
    setting: str
    successes: int
    episodes: int
    low: float
    high: float
    grasp: float | None
    mean_length: float | None
    folder: str
    variant: str | None = None
    stress_report: dict[str, int] = field(default_factory=dict)
    """How many episodes each stress was actually applied in (a stale trace may find no spot)."""
    group: str | None = None
    """The replicate group of the row (see :attr:`Row.group`)."""
    train_seed: int | None = None
    task_counts: dict[str, list[int]] = field(default_factory=dict)
    """``"<suite>/<task id>"`` → ``[successes, episodes]``: the strata of the replicate bootstrap."""

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0

    def text(self) -> str:
        """``"62.0 [48.2–74.1] n=50"``: rate, 95 % interval, episodes (percent)."""
        return f"{100 * self.rate:.1f} [{100 * self.low:.1f}–{100 * self.high:.1f}] n={self.episodes}"


def expert_for(env_id: str) -> str | None:
    """The privileged scripted expert of a suite (None where the project has none)."""
    if env_id.startswith("IVLR-ManiSkill-"):
        return "maniskill-expert"
    if env_id.startswith("IVLR-Libero"):
        return "libero-expert"
    if env_id.startswith("IVLR-SimplerWidowX-"):
        return "simpler-expert"
    return None


CELL_FILE = "cell.json"
"""Each cell folder's parameters without the row's display name (:func:`find_cell_folder`)."""


def _cell_key(row: Row, env_id: str, setting: Setting, seed: int, env_kwargs: dict, named: bool = True) -> dict:
    from wrappers.stress import StressSpec

    drop = ("group", "train_seed") if named else ("group", "train_seed", "name")
    key = {
        "row": {k: v for k, v in asdict(row).items() if k not in drop},
        "env": env_id,
        "env_kwargs": env_kwargs,
        "stress": [StressSpec.parse(s).describe() for s in setting.stress],
        "seed": seed,
    }
    if setting.trace_source != "self":  # older cells keep their folders
        key["trace_source"] = setting.trace_source
    return json.loads(json.dumps(key, sort_keys=True, default=str))


def cell_folder(root: Path, row: Row, env_id: str, setting: Setting, seed: int, env_kwargs: dict) -> Path:
    """``root/<env>/<row>/<setting>-<digest>``: the digest covers every parameter of the cell."""
    key = _cell_key(row, env_id, setting, seed, env_kwargs)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    return root / _slug(env_id) / _slug(row.name) / f"{setting.name}-{digest}"


def find_cell_folder(root: Path, row: Row, env_id: str, setting: Setting, seed: int, env_kwargs: dict) -> Path:
    """The folder a cell resumes in: its own (:func:`cell_folder`) if it exists, else one that
    ran the same parameters under another row name — a replicate row's name depends on the
    other checkpoints of the grid (``IVLR-full seed0`` alone, ``IVLR-full [runs/x] seed0``
    beside another full group), so a larger grid would otherwise evaluate finished cells again.
    Folders are matched by their :data:`CELL_FILE`, which :func:`run_grid` writes."""
    own = cell_folder(root, row, env_id, setting, seed, env_kwargs)
    if own.is_dir():
        return own
    key = _cell_key(row, env_id, setting, seed, env_kwargs, named=False)
    for path in sorted(root.glob(f"{_slug(env_id)}/*/{setting.name}-*/{CELL_FILE}")):
        try:
            if json.loads(path.read_text()) == key:
                return path.parent
        except (OSError, json.JSONDecodeError):
            continue  # an unreadable marker only means that folder is not reused
    return own


def _mark_cell(folder: Path, row: Row, env_id: str, setting: Setting, seed: int, env_kwargs: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / CELL_FILE).exists():
        key = _cell_key(row, env_id, setting, seed, env_kwargs, named=False)
        (folder / CELL_FILE).write_text(json.dumps(key, indent=1, sort_keys=True) + "\n")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def run_grid(
    rows: Sequence[Row],
    envs: Sequence[str],
    settings: Sequence[Setting] = DEFAULT_SETTINGS,
    episodes: int = 50,
    out_dir: str | Path = "runs/compare",
    seed: int = 0,
    workers: int = 1,
    shard: str | None = None,
    env_kwargs: dict[str, dict[str, Any]] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    setting_episodes: dict[str, int] | None = None,
) -> list[Cell]:
    """Evaluate every (row, env, setting) cell through :func:`ivlr_gym.evaluate` (resumable).

    ``setting_episodes`` gives some settings fewer (or more) episodes than ``episodes`` — e.g.
    the oracle-trace cells, where the scripted expert plays every episode first; a cell's
    first n episodes are the same episodes whatever n is."""
    import ivlr_gym
    from ivlr_gym.registration import make

    root = Path(out_dir)
    env_kwargs = env_kwargs or {}
    cells: list[Cell] = []
    for env_id in envs:
        kwargs = env_kwargs.get(env_id, {})
        env = make(env_id, **kwargs) if workers <= 1 else env_id  # one simulator for every cell
        try:
            for row in rows:
                policy = row.build()
                _warn_if_selected_on(policy, seed, log)
                config = getattr(getattr(policy, "model", None), "config", None)
                variant = getattr(config, "variant", None)
                reads_trace = hasattr(policy, "generate_trace") and getattr(config, "uses_trace", True)
                for setting in settings:
                    if setting.needs_trace and not reads_trace:
                        continue
                    folder = find_cell_folder(root, row, env_id, setting, seed, kwargs)
                    _mark_cell(folder, row, env_id, setting, seed, kwargs)
                    log(f"[compare] {row.name} · {env_id} · {setting.name} → {folder}")
                    result = ivlr_gym.evaluate(
                        policy, env, episodes=(setting_episodes or {}).get(setting.name, episodes), seed=seed,
                        out_dir=folder, workers=workers,
                        shard=shard, stress=list(setting.stress), progress=progress, on_error="record",
                        trace_source=setting.trace_source,
                        env_kwargs=kwargs if isinstance(env, str) else None,
                    )  # fmt: skip
                    cells.append(summarise(result, row, env_id, setting, folder, variant))
        finally:
            if not isinstance(env, str):
                env.close()
    return cells


def summarise(result: EvalResult, row: Row, env_id: str, setting: Setting, folder: Path, variant: str | None) -> Cell:
    recs = result.records
    k, n = sum(r.success for r in recs), len(recs)
    lo, hi = wilson_interval(k, n)
    grasps = [r.grasp for r in recs if r.grasp is not None]
    lengths = [r.length for r in recs]
    applied: dict[str, int] = {}
    for r in recs:
        for kind, report in (r.extra.get("stress") or {}).items():
            applied[kind] = applied.get(kind, 0) + int(bool(report.get("applied", True)))
    return Cell(
        row=row.name, kind=row.kind, env_id=env_id, setting=setting.name, successes=k, episodes=n, low=lo, high=hi,
        grasp=sum(grasps) / len(grasps) if grasps else None, mean_length=sum(lengths) / n if n else None,
        folder=str(folder), variant=variant, stress_report=applied, group=row.group, train_seed=row.train_seed,
        task_counts={f"{t[0]}/{t[1]}": list(c) for t, c in task_counts(recs).items()},
    )  # fmt: skip


def _warn_if_selected_on(policy: Any, seed: int, log: Callable[[str], None]) -> None:
    """Say so when a checkpoint was picked (``best/``) on episodes of this evaluation's base seed."""
    folder = getattr(policy, "checkpoint", None)
    info = Path(folder) / "best.json" if folder else None
    if info is None or not info.is_file():
        return
    picked = json.loads(info.read_text())
    if picked.get("seed") == seed:
        log(f"[compare] warning: {folder} was selected on validation episodes of base seed {seed}, the seed of this "
            "evaluation: its rates are biased upward; evaluate with another --seed")  # fmt: skip


# ---- training-seed replicates -------------------------------------------------------------


def cells_summary(cells: Sequence[Cell]) -> dict[str, Any]:
    """:func:`summary_from_counts` of one replicate group's cells (one env and setting)."""
    counts = [c.task_counts or {"all": (c.successes, c.episodes)} for c in cells]
    return summary_from_counts(counts, [c.train_seed for c in cells])


def expand_checkpoints(paths: Sequence[str | Path]) -> list[tuple[str, str | None, int | None]]:
    """``--checkpoint`` arguments → ``(checkpoint, group, training seed)``: a replicate folder
    (``seed<N>/`` runs inside, as ``ivlr-gym train --seeds`` writes) becomes one entry per seed,
    grouped by the folder; a ``.../seed<N>`` run given by itself joins the group of its parent;
    anything else stands alone (group None)."""
    from ivlr_gym.training.replicates import SEED_DIR, replicate_runs

    out: list[tuple[str, str | None, int | None]] = []
    for path in paths:
        path = Path(path)
        runs = replicate_runs(path) if not (path / "config.json").is_file() else []
        if runs:
            out += [(str(run), str(path), seed) for seed, run in runs]
        elif m := SEED_DIR.match(path.name):
            out.append((str(path), str(path.parent), int(m.group(1))))
        else:
            out.append((str(path), None, None))
    return out


# ---- tables -------------------------------------------------------------------------------
def _short(env_id: str) -> str:
    return env_id.removeprefix("IVLR-").removesuffix("-v0")


def _ordered(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


@dataclass
class _Entry:
    """A table row: one grid row, or a replicate group of them (one per training seed)."""

    label: str
    members: list[str]
    group: bool
    kind: str
    variant: str | None


def _entries(cells: Sequence[Cell]) -> list[_Entry]:
    out: dict[str, _Entry] = {}
    for c in cells:
        key = f"group:{c.group}" if c.group else f"row:{c.row}"
        if key not in out:
            out[key] = _Entry(c.group or c.row, [], bool(c.group), c.kind, c.variant)
        if c.row not in out[key].members:
            out[key].members.append(c.row)
    for e in out.values():
        if e.group:
            e.label = f"{e.label} ({len(e.members)} seed{'s' if len(e.members) > 1 else ''})"
    return list(out.values())


class _Table:
    """Cells looked up by (row, env, setting); an entry's text and rate at one (env, setting)."""

    def __init__(self, cells: Sequence[Cell]) -> None:
        self.at = {(c.row, c.env_id, c.setting): c for c in cells}

    def cells(self, entry: _Entry, env_id: str, setting: str) -> list[Cell]:
        return [self.at[(m, env_id, setting)] for m in entry.members if (m, env_id, setting) in self.at]

    def value(self, entry: _Entry, env_id: str, setting: str) -> tuple[str, float] | None:
        """``(text, rate)``: a cell's ``rate [Wilson] n=``, a group's :func:`replicate_text` and mean."""
        cs = self.cells(entry, env_id, setting)
        if not cs:
            return None
        if not entry.group:
            return cs[0].text(), cs[0].rate
        summary = cells_summary(cs)
        n = sorted({c.episodes for c in cs})
        return f"{replicate_text(summary)} n={len(cs)}×{'/'.join(map(str, n))}", summary["mean"]

    def text(self, entry: _Entry, env_id: str, setting: str) -> str:
        v = self.value(entry, env_id, setting)
        return v[0] if v else "–"


REPLICATE_NOTE = (
    "Rows marked (k seeds) are training-seed replicates: mean of the seeds' rates [95 % bootstrap interval over "
    "seeds and episodes] · each seed's rate (min–max) · all episodes pooled [95 % Wilson interval] n=seeds×episodes."
)


def _note(entries: Sequence[_Entry]) -> list[str]:
    return ["", REPLICATE_NOTE] if any(e.group for e in entries) else []


def suites_table(cells: Sequence[Cell], setting: str = "base") -> str:
    """Table 1: one row per policy (or replicate group), one column per env."""
    table, entries, envs = _Table(cells), _entries(cells), _ordered([c.env_id for c in cells])
    lines = ["| Method | " + " | ".join(_short(e) for e in envs) + " |", "|---" * (len(envs) + 1) + "|"]
    for entry in entries:
        lines.append(f"| {entry.label} | " + " | ".join(table.text(entry, e, setting) for e in envs) + " |")
    return "\n".join(lines + _note(entries))


TRACE_CONTENT = {"full": "text + keyframes", "text_only": "text", "vision_only": "keyframes", "no_trace": "none"}
"""What each variant's trace holds (Table 3's second column)."""


def ablation_table(cells: Sequence[Cell], setting: str = "base") -> str:
    """Table 3: the IVLR trace variants side by side (rows in the paper's order; replicate
    groups as one row each); where oracle-trace cells exist, each env's column gets its
    oracle-trace column beside it (the ceiling a perfect planner would give the same decoder)."""
    ivlr = [c for c in cells if c.kind == "ivlr" and c.setting in (setting, ORACLE_SETTING.name)]
    order = {v: i for i, v in enumerate(TRACE_VARIANTS)}
    entries = sorted(_entries(ivlr), key=lambda e: order.get(e.variant or "", 99))
    envs = _ordered([c.env_id for c in ivlr])
    columns = [(e, setting, _short(e)) for e in envs]
    if any(c.setting == ORACLE_SETTING.name for c in ivlr):
        oracle = ORACLE_SETTING.name
        columns = [col for e in envs for col in ((e, setting, _short(e)), (e, oracle, f"{_short(e)} (oracle trace)"))]
    table = _Table(ivlr)
    lines = [
        "| Variant | Trace | " + " | ".join(c[2] for c in columns) + " |",
        "|---|---" + "|---" * len(columns) + "|",
    ]
    for entry in entries:
        trace = TRACE_CONTENT.get(entry.variant or "", "?")
        cells_text = " | ".join(table.text(entry, e, s) for e, s, _ in columns)
        lines.append(f"| {entry.label} | {trace} | {cells_text} |")
    lines += _note(entries)
    missing = [v for v in TRACE_VARIANTS if v not in {c.variant for c in ivlr}]
    if missing:
        lines.append("")
        lines.append(f"Variants without a checkpoint here: {', '.join(missing)}.")
    return "\n".join(lines)


def stress_table(cells: Sequence[Cell], env_id: str) -> str:
    """Table 4 for one env: policies × settings, each stressed cell with its drop from base in
    percentage points (a replicate group: the drop of its seeds' mean; – where a setting does
    not apply to the policy)."""
    mine = [c for c in cells if c.env_id == env_id]
    table, entries, settings = _Table(mine), _entries(mine), _ordered([c.setting for c in mine])
    lines = ["| Method | " + " | ".join(settings) + " |", "|---" * (len(settings) + 1) + "|"]
    for entry in entries:
        base = table.value(entry, env_id, "base")
        out = []
        for s in settings:
            v = table.value(entry, env_id, s)
            if v is None:
                out.append("–")
            elif s == "base" or base is None:
                out.append(v[0])
            else:
                out.append(f"{v[0]} (Δ {100 * (v[1] - base[1]):+.1f})")
        lines.append(f"| {entry.label} | " + " | ".join(out) + " |")
    return "\n".join(lines + _note(entries))


def report(cells: Sequence[Cell]) -> str:
    """All tables as one markdown document."""
    parts = ["### Main results (base protocol; success % [95 % Wilson CI] n=episodes)", "", suites_table(cells), ""]
    parts += ["### Ablation: trace modality", "", ablation_table(cells), ""]
    for env_id in _ordered([c.env_id for c in cells]):
        title = f"### Stress tests: {_short(env_id)} (Δ = change from base, percentage points)"
        parts += [title, "", stress_table(cells, env_id), ""]
    return "\n".join(parts)


def replicate_summaries(cells: Sequence[Cell]) -> list[dict[str, Any]]:
    """Every replicate group at every (env, setting): its members and :func:`cells_summary`."""
    table, out = _Table(cells), []
    envs, settings = _ordered([c.env_id for c in cells]), _ordered([c.setting for c in cells])
    for entry in (e for e in _entries(cells) if e.group):
        for env_id in envs:
            for setting in settings:
                cs = table.cells(entry, env_id, setting)
                if cs:
                    out.append({"kind": "replicate", "row": cs[0].group, "variant": entry.variant, "env_id": env_id,
                                "setting": setting, "members": [c.row for c in cs], **cells_summary(cs)})  # fmt: skip
    return out


def write_json(cells: Sequence[Cell], path: str | Path) -> None:
    """A list: every cell (with its ``group`` and ``train_seed``), then one ``kind: replicate``
    entry per replicate group, env and setting (:func:`replicate_summaries`)."""
    records = [{**asdict(c), "rate": c.rate} for c in cells] + replicate_summaries(cells)
    Path(path).write_text(json.dumps(records, indent=2))


def bar_chart(cells: Sequence[Cell], path: str | Path, env_id: str | None = None) -> None:
    """Grouped bars: settings on the x axis, one bar per policy (Wilson 95 % error bars) or
    replicate group (its seeds' mean, bootstrap 95 % error bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    env_id = env_id or cells[0].env_id
    mine = [c for c in cells if c.env_id == env_id]
    entries, settings, table = _entries(mine), _ordered([c.setting for c in mine]), _Table(mine)
    width = 0.8 / max(len(entries), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(settings)) + 2.0, 4.0))
    x = np.arange(len(settings))
    for i, entry in enumerate(entries):
        rates, err, pos = [], [[], []], []
        for j, s in enumerate(settings):
            cs = table.cells(entry, env_id, s)
            if not cs:
                continue
            if entry.group:
                summary = cells_summary(cs)
                rate, (low, high) = summary["mean"], summary["interval"]
            else:
                rate, low, high = cs[0].rate, cs[0].low, cs[0].high
            pos.append(x[j] + (i - (len(entries) - 1) / 2) * width)
            rates.append(100 * rate)
            err[0].append(100 * max(rate - low, 0.0))  # never below 0 (float round-off at 0 % and 100 %)
            err[1].append(100 * max(high - rate, 0.0))
        ax.bar(pos, rates, width, yerr=err, capsize=3, label=entry.label)
    n = sorted({c.episodes for c in mine})
    ax.set_xticks(x, settings, rotation=15)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{_short(env_id)}: success with 95 % intervals (n = {'/'.join(map(str, n))} per evaluation)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: bars reach 100 %
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
