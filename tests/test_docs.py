"""Every example of README.md and docs/*.md is executed, so none can rot.

* ```python blocks run, each in a fresh namespace, in one subprocess per page (one simulator
  start-up per page instead of one per block), from the repository root, under a timeout;
* ```bash blocks: every ``ivlr-gym …`` command line (and ``-m ivlr_gym.cli …`` under torchrun /
  accelerate) must parse with the real CLI parser — subcommand and flags — without running;
  ``bash scripts/X`` and ``python examples/X`` must name files that exist;
* the README keeps the two commands of the contract and stays a page a user reads (≤ 15 KB);
* relative links between the pages point at files that exist.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


def blocks(page: Path, lang: str) -> list[tuple[int, str]]:
    """(first line number, code) of every fenced block of ``lang`` on ``page``."""
    text = page.read_text()
    return [(text[: m.start()].count("\n") + 2, m.group(2)) for m in FENCE.finditer(text) if m.group(1) == lang]


def command_lines(code: str) -> list[str]:
    """The command lines of a bash block: continuations joined, comments dropped."""
    joined = code.replace("\\\n", " ")
    lines = []
    for line in joined.splitlines():
        line = re.sub(r"(^|\s)#.*$", "", line).strip()
        if line:
            lines.append(line)
    return lines


RUNNER = r"""
import json, sys, time, traceback
for i, (where, code) in enumerate(json.load(sys.stdin)):
    t = time.perf_counter()
    try:
        exec(compile(code, where, "exec"), {"__name__": "__main__"})
    except BaseException:
        traceback.print_exc()
        print(f"DOCS-BLOCK-FAILED {where}", flush=True)
        sys.exit(1)
    print(f"DOCS-BLOCK-OK {where} {time.perf_counter() - t:.1f}s", flush=True)
"""

PY_PAGES = [p for p in PAGES if blocks(p, "python")]


@pytest.mark.timeout(420)
@pytest.mark.parametrize("page", PY_PAGES, ids=[p.name for p in PY_PAGES])
def test_python_blocks_run(page: Path) -> None:
    payload = [(f"{page.relative_to(ROOT)}:{line}", code) for line, code in blocks(page, "python")]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", RUNNER],
        input=json.dumps(payload),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, f"a python block of {page.name} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
    assert proc.stdout.count("DOCS-BLOCK-OK") == len(payload), proc.stdout


def _cli_argv(line: str) -> list[str] | None:
    words = shlex.split(line)
    if words and words[0] == "ivlr-gym":
        return words[1:]
    if "ivlr_gym.cli" in words:
        return words[words.index("ivlr_gym.cli") + 1 :]
    return None


def test_bash_blocks_parse() -> None:
    from ivlr_gym.cli import build_parser

    checked = 0
    problems = []
    for page in PAGES:
        for line_no, code in blocks(page, "bash"):
            for line in command_lines(code):
                where = f"{page.relative_to(ROOT)}:{line_no}: {line}"
                argv = _cli_argv(line)
                if argv is not None:
                    argv = [a for a in argv if a != "--debug"]
                    try:
                        args = build_parser().parse_args(argv)
                    except SystemExit as exc:
                        problems.append(f"{where} (argparse exit {exc.code})")
                        continue
                    if not hasattr(args, "fn"):
                        problems.append(f"{where} (no subcommand)")
                    checked += 1
                    continue
                words = shlex.split(line)
                for i, word in enumerate(words[:-1]):
                    if word in ("bash", "python") and words[i + 1].endswith((".sh", ".py")):
                        if not (ROOT / words[i + 1]).is_file():
                            problems.append(f"{where} (no file {words[i + 1]})")
    assert not problems, "\n".join(problems)
    assert checked >= 20, f"only {checked} ivlr-gym command lines found in the docs"


def test_readme_is_a_users_page() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) <= 15_000, len(readme.encode())
    lines = [ln for _, code in blocks(ROOT / "README.md", "bash") for ln in command_lines(code)]
    assert "bash scripts/run.sh" in lines and "bash scripts/test.sh" in lines
    for page in PAGES:
        assert "ivlr_paper.tex" not in page.read_text(), f"{page.name} cites the paper by a path outside the repository"


def test_relative_links_resolve() -> None:
    missing = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in target and not (page.parent / target).exists():
                missing.append(f"{page.name}: {target}")
    assert not missing, missing


def test_results_page_has_the_issue_18_placeholder() -> None:
    text = (ROOT / "docs" / "results.md").read_text()
    assert "## PushCube: closing the generated-keyframe gap (issue 18)" in text
