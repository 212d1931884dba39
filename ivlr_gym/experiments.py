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
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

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


DEFAULT_SETTINGS = (
    Setting("base"),
    Setting("ee_perturbation_2cm", ("ee_perturbation:distance=0.02",)),
    Setting("trace_mask_text_30", ("trace_mask:rate=0.3,mode=text",), needs_trace=True),
    Setting("trace_mask_visual_30", ("trace_mask:rate=0.3,mode=visual",), needs_trace=True),
    Setting("stale_trace", ("stale_trace",)),
)
"""The paper's stress tests (2 cm end-effector perturbation, 30 % trace masking in text and in
visual mode) and the stale trace beyond it."""


@dataclass(frozen=True)
class Row:
    """A policy of the grid: ``policy`` is a short name or ``module:Class``."""

    name: str
    policy: str
    checkpoint: str | None = None
    kwargs: tuple[tuple[str, Any], ...] = ()
    kind: str = "reference"
    """``ivlr`` (a trained checkpoint) or ``reference`` (experts, random, external)."""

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
    return None


def cell_folder(root: Path, row: Row, env_id: str, setting: Setting, seed: int, env_kwargs: dict) -> Path:
    """``root/<env>/<row>/<setting>-<digest>``: the digest covers every parameter of the cell."""
    from wrappers.stress import StressSpec

    key = {
        "row": asdict(row),
        "env": env_id,
        "env_kwargs": env_kwargs,
        "stress": [StressSpec.parse(s).describe() for s in setting.stress],
        "seed": seed,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return root / _slug(env_id) / _slug(row.name) / f"{setting.name}-{digest}"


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
) -> list[Cell]:
    """Evaluate every (row, env, setting) cell through :func:`ivlr_gym.evaluate` (resumable)."""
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
                reads_trace = hasattr(policy, "generate_trace")
                variant = getattr(getattr(getattr(policy, "model", None), "config", None), "variant", None)
                for setting in settings:
                    if setting.needs_trace and not reads_trace:
                        continue
                    folder = cell_folder(root, row, env_id, setting, seed, kwargs)
                    log(f"[compare] {row.name} · {env_id} · {setting.name} → {folder}")
                    result = ivlr_gym.evaluate(
                        policy, env, episodes=episodes, seed=seed, out_dir=folder, workers=workers,
                        shard=shard, stress=list(setting.stress), progress=progress, on_error="record",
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
        folder=str(folder), variant=variant, stress_report=applied,
    )  # fmt: skip


# ---- tables -------------------------------------------------------------------------------
def _short(env_id: str) -> str:
    return env_id.removeprefix("IVLR-").removesuffix("-v0")


def _lookup(cells: Sequence[Cell]) -> dict[tuple[str, str, str], Cell]:
    return {(c.row, c.env_id, c.setting): c for c in cells}


def _ordered(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


def suites_table(cells: Sequence[Cell], setting: str = "base") -> str:
    """Table 1: one row per policy, one column per env (success % [95 % CI] n=episodes)."""
    at = _lookup(cells)
    rows, envs = _ordered([c.row for c in cells]), _ordered([c.env_id for c in cells])
    lines = ["| Method | " + " | ".join(_short(e) for e in envs) + " |", "|---" * (len(envs) + 1) + "|"]
    for row in rows:
        lines.append(f"| {row} | " + " | ".join(at[(row, e, setting)].text() if (row, e, setting) in at else "–" for e in envs) + " |")
    return "\n".join(lines)


def ablation_table(cells: Sequence[Cell], setting: str = "base") -> str:
    """Table 3: the IVLR trace variants side by side (rows in the paper's order)."""
    ivlr = [c for c in cells if c.kind == "ivlr" and c.setting == setting]
    order = {v: i for i, v in enumerate(TRACE_VARIANTS)}
    variant_of = {c.row: c.variant for c in ivlr}
    rows = sorted(_ordered([c.row for c in ivlr]), key=lambda r: order.get(variant_of[r] or "", 99))
    envs = _ordered([c.env_id for c in ivlr])
    at = _lookup(ivlr)
    lines = ["| Variant | Trace | " + " | ".join(_short(e) for e in envs) + " |", "|---|---" + "|---" * len(envs) + "|"]
    for row in rows:
        variant = variant_of[row]
        trace = {"full": "text + keyframes", "text_only": "text", "vision_only": "keyframes", "no_trace": "none"}.get(variant or "", "?")
        lines.append(f"| {row} | {trace} | " + " | ".join(at[(row, e, setting)].text() if (row, e, setting) in at else "–" for e in envs) + " |")
    missing = [v for v in TRACE_VARIANTS if v not in {c.variant for c in ivlr}]
    if missing:
        lines.append("")
        lines.append(f"Variants without a checkpoint here: {', '.join(missing)}.")
    return "\n".join(lines)


def stress_table(cells: Sequence[Cell], env_id: str) -> str:
    """Table 4 for one env: policies × settings, each stressed cell with its drop from base in
    percentage points (– where a setting does not apply to the policy)."""
    at = _lookup([c for c in cells if c.env_id == env_id])
    rows = _ordered([c.row for c in cells if c.env_id == env_id])
    settings = _ordered([c.setting for c in cells if c.env_id == env_id])
    lines = ["| Method | " + " | ".join(settings) + " |", "|---" * (len(settings) + 1) + "|"]
    for row in rows:
        base = at.get((row, env_id, "base"))
        out = []
        for s in settings:
            c = at.get((row, env_id, s))
            if c is None:
                out.append("–")
            elif s == "base" or base is None:
                out.append(c.text())
            else:
                out.append(f"{c.text()} (Δ {100 * (c.rate - base.rate):+.1f})")
        lines.append(f"| {row} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def report(cells: Sequence[Cell]) -> str:
    """All tables as one markdown document."""
    parts = ["### Main results (base protocol; success % [95 % Wilson CI] n=episodes)", "", suites_table(cells), ""]
    parts += ["### Ablation: trace modality", "", ablation_table(cells), ""]
    for env_id in _ordered([c.env_id for c in cells]):
        parts += [f"### Stress tests: {_short(env_id)} (Δ = change from base, percentage points)", "", stress_table(cells, env_id), ""]
    return "\n".join(parts)


def write_json(cells: Sequence[Cell], path: str | Path) -> None:
    Path(path).write_text(json.dumps([{**asdict(c), "rate": c.rate} for c in cells], indent=2))


def bar_chart(cells: Sequence[Cell], path: str | Path, env_id: str | None = None) -> None:
    """Grouped bars: settings on the x axis, one bar per policy, Wilson 95 % error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    env_id = env_id or cells[0].env_id
    mine = [c for c in cells if c.env_id == env_id]
    rows, settings = _ordered([c.row for c in mine]), _ordered([c.setting for c in mine])
    at = _lookup(mine)
    width = 0.8 / max(len(rows), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(settings)) + 2.0, 4.0))
    x = np.arange(len(settings))
    for i, row in enumerate(rows):
        rates, err, pos = [], [[], []], []
        for j, s in enumerate(settings):
            c = at.get((row, env_id, s))
            if c is None:
                continue
            pos.append(x[j] + (i - (len(rows) - 1) / 2) * width)
            rates.append(100 * c.rate)
            err[0].append(100 * max(c.rate - c.low, 0.0))  # never below 0 (float round-off at 0 % and 100 %)
            err[1].append(100 * max(c.high - c.rate, 0.0))
        ax.bar(pos, rates, width, yerr=err, capsize=3, label=row)
    n = sorted({c.episodes for c in mine})
    ax.set_xticks(x, settings, rotation=15)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{_short(env_id)}: success with 95 % Wilson intervals (n = {'/'.join(map(str, n))} per bar)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: bars reach 100 %
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
