"""Studies as data: a study file lists named steps (collect, annotate, train, evaluate), each one
command line, and ``ivlr-gym study run FILE`` runs them in order, so a study reruns from a fresh
clone with one command. Every step is one of the project's resumable commands, so rerunning a
study after a kill continues where it stopped; a step with ``creates`` is skipped once that path
exists.

A study file (YAML)::

    study: libero_long_suite
    vars: {demos: demos/libero_long_suite/libero10_64.hdf5, runs: runs/libero_long_suite}
    steps:
      - name: traces
        run: ivlr-gym traces build {demos} --max-stages 8
        creates: demos/libero_long_suite/traces.jsonl
      - name: train-full
        run: ivlr-gym train --config studies/libero_long_suite/train.yaml --set out_dir={runs}/full --resume

``{name}`` is replaced by ``vars[name]``; a leading ``ivlr-gym`` runs this interpreter's CLI.
Each step's output goes to ``<logs>/<step>.log`` (``logs`` default ``runs/studies/<study>``).
"""

from __future__ import annotations

import difflib
import shlex
import subprocess
import sys
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

from ivlr_gym.errors import IVLRError, check_kwargs


class StudyError(IVLRError, ValueError):
    """A study file that cannot be run as written, or a step that failed."""


@dataclass(frozen=True)
class Step:
    name: str
    run: str
    """One command line; ``{var}`` is filled from the study's ``vars``."""
    creates: str | None = None
    """A path the step makes; when it exists the step is skipped."""


@dataclass(frozen=True)
class Study:
    study: str
    steps: tuple[Step, ...]
    vars: dict[str, str] = field(default_factory=dict)
    logs: str | None = None
    question: str = ""

    @classmethod
    def load(cls, path: str | Path) -> "Study":
        import yaml

        path = Path(path)
        if not path.is_file():
            raise StudyError(f"study file {path} does not exist")
        try:
            raw = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise StudyError(f"{path} is not valid YAML: {exc}") from None
        where = str(path)
        _known(raw, cls, where)
        if not raw.get("steps"):
            raise StudyError(f"{where}: no steps")
        steps = []
        for i, item in enumerate(raw["steps"]):
            _known(item, Step, f"{where} step {i}")
            steps.append(Step(**{k: str(v) if v is not None else None for k, v in item.items()}))
        names = [s.name for s in steps]
        if len(set(names)) != len(names):
            raise StudyError(f"{where}: step names repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")
        study = cls(
            study=str(raw["study"]),
            steps=tuple(steps),
            vars={str(k): str(v) for k, v in (raw.get("vars") or {}).items()},
            logs=raw.get("logs"),
            question=str(raw.get("question", "")),
        )
        for step in study.steps:
            study.command(step)  # unknown {vars} fail now, not hours in
        return study

    def command(self, step: Step) -> list[str]:
        try:
            argv = shlex.split(step.run.format_map(self.vars))
        except KeyError as exc:
            raise StudyError(f"step {step.name!r} uses {{{exc.args[0]}}}, which vars does not define") from None
        if argv and argv[0] == "ivlr-gym":
            argv = [sys.executable, "-m", "ivlr_gym.cli", *argv[1:]]
        return argv

    def select(self, only: list[str] | None) -> list[Step]:
        if not only:
            return list(self.steps)
        names = [s.name for s in self.steps]
        unknown = [n for n in only if n not in names]
        if unknown:
            close = difflib.get_close_matches(unknown[0], names, n=1)
            raise StudyError(
                f"no step {unknown[0]!r}" + (f"; did you mean {close[0]!r}?" if close else f"; steps: {names}")
            )
        return [s for s in self.steps if s.name in only]

    def run(self, only: list[str] | None = None, dry_run: bool = False, echo: Any = print) -> list[str]:
        """Run the selected steps in order; returns the names of those that ran (or would)."""
        logs = Path(self.logs or f"runs/studies/{self.study}")
        ran = []
        for step in self.select(only):
            creates = step.creates.format_map(self.vars) if step.creates else None
            if creates and Path(creates).exists():
                echo(f"[study {self.study}] {step.name}: {creates} exists, skipped")
                continue
            argv = self.command(step)
            echo(f"[study {self.study}] {step.name}: {shlex.join(argv)}")
            ran.append(step.name)
            if dry_run:
                continue
            logs.mkdir(parents=True, exist_ok=True)
            log = logs / f"{step.name}.log"
            with open(log, "a") as out:
                code = subprocess.call(argv, stdout=out, stderr=subprocess.STDOUT)
            if code != 0:
                tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-5:])
                raise StudyError(f"step {step.name!r} exited with {code}; its log is {log}:\n{tail}")
        return ran


def _known(raw: Any, cls: type, where: str) -> None:
    """``raw`` is a mapping of ``cls``'s fields (unknown ones named with the nearest known one) that
    holds every field without a default."""
    if not isinstance(raw, dict):
        raise StudyError(f"{where}: expected a mapping, got {type(raw).__name__}")
    try:
        check_kwargs(cls, raw, where)
    except ValueError as exc:
        raise StudyError(str(exc)) from None
    required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
    missing = [name for name in required if name not in raw]
    if missing:
        raise StudyError(f"{where}: missing {missing[0]!r}")
