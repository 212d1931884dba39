"""Issue 19's small snags: `traces show` names the ids there are on a miss; storyboard text keeps
its spaces."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ivlr_gym.errors import TraceFormatError
from ivlr_gym.trace import Stage, Trace

ROOT = Path(__file__).resolve().parents[1]


def _lines(tmp_path: Path, ids: list[str]) -> Path:
    path = tmp_path / "traces.jsonl"
    stage = {
        "stage_id": 0,
        "caption": "grasp the bowl",
        "objects": [],
        "gripper_action": "close",
        "spatial_relation": "",
        "keyframe_index": 0,
    }
    path.write_text("".join(json.dumps({"demo_id": i, "stages": [stage]}) + "\n" for i in ids))
    return path


def test_load_traces_miss_lists_the_ids_and_a_close_match(tmp_path):
    from ivlr_gym.data.annotate.pseudotrace import load_traces

    jsonl = _lines(tmp_path, [f"task0_init{i}" for i in range(3)])
    close = r"did you mean 'task0_init1'\? its 3 demo ids: task0_init0, task0_init1"
    with pytest.raises(TraceFormatError, match=close):
        load_traces(jsonl, tmp_path / "unused.hdf5", ids=["task0_init1x"])
    with pytest.raises(TraceFormatError, match=r"its 3 demo ids: task0_init0, task0_init1, task0_init2$"):
        load_traces(jsonl, tmp_path / "unused.hdf5", ids=["demo_0"])


def test_traces_show_cli_miss_names_the_ids(tmp_path, capsys):
    from ivlr_gym.cli import main

    demos = ROOT / "demos" / "pushcube" / "pushcube_64.hdf5"
    if not (demos.parent / "traces.jsonl").exists():
        pytest.skip("the shipped PushCube demos are not here")
    assert main(["traces", "show", str(demos), "--demo", "task0_init0", "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert "no trace for demo(s) ['task0_init0']" in err and "demo ids: demo_0" in err


def _largest_blank_run(image: np.ndarray, rows: slice) -> int:
    ink = (image[rows].min(axis=2) < 128).any(axis=0)
    cols = np.flatnonzero(ink)
    gaps = np.diff(cols) - 1
    return int(gaps.max()) if len(gaps) else 0


def test_storyboard_title_keeps_its_spaces():
    title_rows = slice(0, 20)
    spaced = Trace([Stage("x", keyframe=np.zeros((8, 8, 3), np.uint8))], instruction="alphabet soup").storyboard()
    joined = Trace([Stage("x", keyframe=np.zeros((8, 8, 3), np.uint8))], instruction="alphabetsoup").storyboard()
    assert _largest_blank_run(spaced, title_rows) >= 4  # a visible gap between the words
    assert _largest_blank_run(spaced, title_rows) > _largest_blank_run(joined, title_rows)
