"""The checkpoints the repository ships load, act in the real env through ivlr_gym.evaluate,
and are what the README's main job evaluates."""

from pathlib import Path

import numpy as np
import pytest

import ivlr_gym
from policies import IVLRPolicy

pytestmark = pytest.mark.maniskill

ROOT = Path(__file__).resolve().parents[1]
ENV = "IVLR-ManiSkill-PushCube-v0"
VARIANTS = ("full", "no_trace", "text_only", "vision_only")  # Table 3's four rows (the earlier recipe)
SHIPPED = {v: ROOT / "checkpoints" / "pushcube" / v for v in VARIANTS}
MAIN_JOB = {v: ROOT / "checkpoints" / "pushcube_selfkf" / v for v in ("full", "no_trace")}  # what scripts/run.sh runs
FOLDERS = {f"{p.parent.name}/{v}": (v, p) for folders in (SHIPPED, MAIN_JOB) for v, p in folders.items()}


def test_main_job_evaluates_the_pair_that_ships():
    script = (ROOT / "scripts" / "run.sh").read_text()
    assert "SHIPPED=checkpoints/pushcube_selfkf" in script and "--trace oracle" in script


@pytest.mark.parametrize("name", sorted(FOLDERS))
def test_shipped_checkpoint_loads_and_acts(name, tmp_path):
    variant, folder = FOLDERS[name]
    size = sum(f.stat().st_size for f in folder.iterdir())
    assert size <= 25 * 2**20, f"{folder} is {size / 2**20:.1f} MB"
    policy = IVLRPolicy.from_pretrained(folder, variant=variant)
    hint = policy.model.env_hint
    assert hint["id"] == ENV and hint["kwargs"]["image_size"] == 64
    result = ivlr_gym.evaluate(policy, hint["id"], episodes=1, seed=7, env_kwargs=hint["kwargs"],
                               out_dir=tmp_path / variant, storyboard=True, progress=False)  # fmt: skip
    (record,) = result.records
    assert record.error is None and 0 < record.length <= 100  # ManiSkill's PushCube budget
    if variant != "no_trace":  # the trace it generated at reset is in the storyboard
        assert record.storyboard and (tmp_path / variant / record.storyboard).is_file()
        assert record.trace_seconds is not None and record.trace_seconds > 0
    assert np.isfinite(policy.model.action_head.mean.numpy()).all()


def test_cli_evaluates_both_shipped_checkpoints_side_by_side(tmp_path, capsys):
    """What `bash scripts/run.sh` runs, on one episode each: the env comes from the checkpoint,
    and --checkpoint alone means --policy ivlr."""
    from ivlr_gym.cli import main

    args = ["eval", "--episodes", "1", "--no-progress", "--out", str(tmp_path)]
    for folder in MAIN_JOB.values():
        args += ["--checkpoint", str(folder)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| IVLR-full | " in out and "| IVLR-no_trace | " in out and "95 % CI" in out
    assert (tmp_path / "IVLR-full" / "episodes.jsonl").is_file()
    assert (tmp_path / "IVLR-no_trace" / "episodes.jsonl").is_file()


def test_shipped_policy_runs_in_worker_processes():
    """A trained policy (torch tensors) reaches spawned evaluation workers intact."""
    folder = SHIPPED["full"]
    policy = IVLRPolicy.from_pretrained(folder)
    hint = policy.model.env_hint
    result = ivlr_gym.evaluate(policy, hint["id"], episodes=2, seed=3, workers=2, env_kwargs=hint["kwargs"],
                               progress=False, on_error="record")  # fmt: skip
    assert [r.error for r in result.records] == [None, None] and all(r.length > 0 for r in result.records)
