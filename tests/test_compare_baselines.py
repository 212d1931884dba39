"""examples/compare_baselines.py end to end on a real suite with the shipped checkpoint, and the
grid's resume rule: the same cell resumes, a changed stress parameter is a new evaluation."""

import importlib.util
import json
import re
from pathlib import Path

import pytest

from ivlr_gym import experiments as ex

pytestmark = pytest.mark.maniskill

ROOT = Path(__file__).resolve().parents[1]
ENV = "IVLR-ManiSkill-PushCube-v0"
CELL = re.compile(r"^\d+\.\d \[\d+\.\d–\d+\.\d\] n=\d+( \(Δ [+-]\d+\.\d\))?$")


def table_cells(text: str, title: str) -> list[list[str]]:
    """The body cells of the markdown table under ``title``."""
    block = text.split(title, 1)[1].split("\n", 1)[1].strip().split("\n\n")[0].splitlines()
    assert block[0].startswith("| ") and set(block[1]) <= set("|-")
    return [[c.strip() for c in line.strip("|").split("|")] for line in block[2:]]


def test_quick_run_prints_the_papers_tables(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("compare_baselines", ROOT / "examples/compare_baselines.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    full = ROOT / "checkpoints/pushcube/full"
    out = tmp_path / "cmp"
    settings = "base,trace_mask_visual_30,oracle_trace"
    args = ["--checkpoint", str(full), "--quick", "--settings", settings, "--out", str(out), "--no-progress"]
    assert script.main(args) == 0
    text = capsys.readouterr().out
    main = table_cells(text, "### Main results")
    assert [r[0] for r in main] == ["IVLR-full", "expert (maniskill-expert)", "random"]
    assert all(CELL.match(r[1]) and r[1].endswith("n=2") for r in main)
    ablation = table_cells(text, "### Ablation")
    assert ablation[0][:2] == ["IVLR-full", "text + keyframes"] and CELL.match(ablation[0][2])
    header = text.split("### Ablation", 1)[1].split("\n| ", 1)[1].split("\n", 1)[0]
    assert "(oracle trace)" in header and CELL.match(ablation[0][3])  # the ceiling beside the base cell
    stress = {r[0]: r[1:] for r in table_cells(text, "### Stress tests")}
    assert CELL.match(stress["IVLR-full"][1]) and "Δ" in stress["IVLR-full"][1]
    assert stress["random"][1] == "–"  # masking a trace nobody reads is not a result
    saved = json.loads((out / "results.json").read_text())
    assert {(c["row"], c["setting"]) for c in saved} >= {("IVLR-full", "trace_mask_visual_30"), ("random", "base")}
    masked = next(c for c in saved if c["setting"] == "trace_mask_visual_30")
    assert masked["stress_report"] == {"trace_mask": 2}
    assert (out / f"chart_{ENV}.png").stat().st_size > 5000


def test_same_cell_resumes_and_a_changed_parameter_starts_anew(tmp_path):
    rows = [ex.Row("random", "random")]
    kwargs = {ENV: {"image_size": 32}}
    a = ex.Setting("stale", ("stale_trace:min_shift=0.06",))
    b = ex.Setting("stale", ("stale_trace:min_shift=0.08",))
    (first,) = ex.run_grid(rows, [ENV], [a], 1, tmp_path, env_kwargs=kwargs, progress=False, log=lambda s: None)
    (again,) = ex.run_grid(rows, [ENV], [a], 1, tmp_path, env_kwargs=kwargs, progress=False, log=lambda s: None)
    (other,) = ex.run_grid(rows, [ENV], [b], 1, tmp_path, env_kwargs=kwargs, progress=False, log=lambda s: None)
    assert again.folder == first.folder and other.folder != first.folder
    lines = (Path(first.folder) / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1  # resumed: nothing re-run
    assert json.loads((Path(other.folder) / "config.json").read_text())["stress"][0]["min_shift"] == 0.08
    assert first.stress_report == other.stress_report == {"stale_trace": 1}
