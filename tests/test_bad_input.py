"""Bad inputs and faults, table-driven: each case must raise its error type with a message that
names the field or file, and leave every file already written byte-identical (hashes before and
after). Then the faults that used to lose data: a torn last line, merges of mixed or missing
shards, checkpoints that do not say what model they are, metrics after a resume.

Fast by design: the fake suite env of conftest.py, tiny HDF5/parquet files, no simulator.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

import ivlr_gym
from ivlr_gym.data.io.demo import Demo, DemoFormatError, write_demos
from ivlr_gym.envs.base import SuiteEnv
from ivlr_gym.errors import IVLRError, TraceFormatError
from ivlr_gym.evaluation import EvalConfig, merge_results, read_records
from ivlr_gym.model.persistence import CheckpointError

from conftest import FakeSuiteEnv
from policy_helpers import CountingPolicy

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "pushcube"


# ---- helpers --------------------------------------------------------------------------------
def hashes(root: Path) -> dict[str, str]:
    """Every file's digest, but for the empty lock file a writer took (ivlr_gym.writer_lock)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not (p.name.endswith(".lock") and p.stat().st_size == 0)
    }


def run_fake(out: Path | None, policy: Any = None, env: Any = None, **options: Any):
    episodes = options.pop("episodes", 2)
    return ivlr_gym.evaluate(policy or CountingPolicy(), env or FakeSuiteEnv(tasks=1), episodes=episodes,
                             out_dir=out, progress=False, **options)  # fmt: skip


def demo(i: int, size: int = 8, wrist: bool = True, env_id: str = "IVLR-ManiSkill-PushCube-v0", **meta: Any) -> Demo:
    t = 4
    obs = {"agentview_rgb": np.zeros((t, size, size, 3), np.uint8), "ee_states": np.zeros((t, 6), np.float32)}
    if wrist:
        obs["eye_in_hand_rgb"] = np.zeros((t, size, size, 3), np.uint8)
    return Demo(demo_id=f"demo_{i}", actions=np.zeros((t, 7), np.float32), obs=obs, instruction="push the cube",
                env_id=env_id, metadata=dict(meta))  # fmt: skip


def checkpoint_without(tmp: Path, dotted: str) -> Path:
    """A copy of a shipped checkpoint's config.json (weights stubbed) without one field."""
    folder = tmp / "ckpt"
    folder.mkdir()
    meta = json.loads((SHIPPED / "no_trace" / "config.json").read_text())
    node = meta
    *parents, last = dotted.split(".")
    for p in parents:
        node = node[p]
    del node[last]
    (folder / "config.json").write_text(json.dumps(meta))
    for name in ("model.safetensors", "tokenizer.json"):
        (folder / name).write_bytes(b"stub")
    return folder


def shard(tmp: Path, name: str, seed: int = 0, shard: str = "0/2") -> Path:
    out = tmp / name
    run_fake(out, seed=seed, shard=shard, episodes=4)
    return out


# ---- the table --------------------------------------------------------------------------------
# (id, setup(tmp) -> call, error type, regex the message must match)
def _yaml(text: str) -> Callable[[Path], Callable[[], Any]]:
    def setup(tmp: Path):
        from ivlr_gym.training.config import TrainConfig

        (tmp / "train.yaml").write_text(text)
        return lambda: TrainConfig.from_file(tmp / "train.yaml")

    return setup


def _override(*items: str):
    def setup(tmp: Path):
        from ivlr_gym.training.config import TrainConfig, apply_overrides

        return lambda: apply_overrides(TrainConfig(), list(items))

    return setup


def _eval_config(**options: Any):
    return lambda tmp: lambda: EvalConfig(**options)


def _evaluate_into_other(tmp: Path):
    run_fake(tmp / "out", seed=0)
    return lambda: run_fake(tmp / "out", seed=1)


def _evaluate_with_other_policy_settings(tmp: Path):
    run_fake(tmp / "out", policy=CountingPolicy(seed=0))
    return lambda: run_fake(tmp / "out", policy=CountingPolicy(seed=7))


def _evaluate_into_unidentified(tmp: Path):
    run_fake(tmp / "out")
    (tmp / "out" / "config.json").unlink()
    return lambda: run_fake(tmp / "out")


def _stress_out_of_range(tmp: Path):
    (tmp / "keep.txt").write_text("x")
    return lambda: run_fake(tmp / "out", stress="trace_mask:rate=2")


class BadKwargEnv(FakeSuiteEnv):
    """A make kwarg that only the simulator rejects, at the first reset (as ManiSkill does)."""

    def __init__(self, **backend_kwargs: Any):
        super().__init__(tasks=1)
        self.backend_kwargs = backend_kwargs

    def _reset_backend(self, episode):
        if self.backend_kwargs:
            raise TypeError(f"backend got unexpected keyword argument(s) {sorted(self.backend_kwargs)}")
        super()._reset_backend(episode)


def _late_env_kwarg(tmp: Path):
    (tmp / "keep.txt").write_text("x")
    return lambda: run_fake(tmp / "out", env=BadKwargEnv(wirst=False), on_error="record")


def _merge_missing(tmp: Path):
    a = shard(tmp, "a")
    return lambda: merge_results([a, tmp / "b_typo"], tmp / "merged")


def _merge_mixed(tmp: Path):
    a, b = shard(tmp, "a", seed=0), shard(tmp, "b", seed=1, shard="1/2")
    return lambda: merge_results([a, b], tmp / "merged")


def _merge_unidentified(tmp: Path):
    a, b = shard(tmp, "a"), shard(tmp, "b", shard="1/2")
    (b / "config.json").unlink()
    return lambda: merge_results([a, b], tmp / "merged")


def _merge_into_other(tmp: Path):
    a, b = shard(tmp, "a"), shard(tmp, "b", shard="1/2")
    other = shard(tmp, "other", seed=5)
    return lambda: merge_results([a, b], other)


def _checkpoint(dotted: str):
    def setup(tmp: Path):
        from ivlr_gym.model.ivlr import IVLRModel

        folder = checkpoint_without(tmp, dotted)
        return lambda: IVLRModel.from_pretrained(folder)

    return setup


def _demo_append(**kwargs: Any):
    def setup(tmp: Path):
        write_demos(tmp / "d.hdf5", [demo(0), demo(1)])
        return lambda: write_demos(tmp / "d.hdf5", [demo(2, **kwargs)])

    return setup


def _collect_other_size(tmp: Path):
    from ivlr_gym.data.collect.collect import collect_maniskill

    write_demos(tmp / "d.hdf5", [demo(0, size=8, image_size=64, wrist=True, base_seed=0)])
    return lambda: collect_maniskill("IVLR-ManiSkill-PushCube-v0", 3, tmp / "d.hdf5", image_size=128, progress=False)


def _traces_without_stages(tmp: Path):
    from ivlr_gym.data.annotate.pseudotrace import read_trace_lines

    (tmp / "traces.jsonl").write_text(json.dumps({"demo_id": "demo_0"}) + "\n")
    return lambda: read_trace_lines(tmp / "traces.jsonl")


def _trace_line(demo_id: str, source: str) -> str:
    return json.dumps({"demo_id": demo_id, "instruction": "push the cube", "source": source, "stages": []}) + "\n"


def _traces_with_a_demo_twice(tmp: Path):
    from ivlr_gym.data.annotate.pseudotrace import read_trace_lines

    (tmp / "traces.jsonl").write_text(_trace_line("demo_0", "d.hdf5") + _trace_line("demo_0", "d.hdf5"))
    return lambda: read_trace_lines(tmp / "traces.jsonl")


def _traces_of_another_demo_file(tmp: Path):
    """Two demo files in one folder: the traces beside them are B's, and A is read or built."""
    from ivlr_gym.training.config import DataConfig
    from ivlr_gym.training.data import load_episodes

    d = demo(0)
    d.obs["gripper_states"] = np.zeros((4, 2), np.float32)
    write_demos(tmp / "a.hdf5", [d])
    (tmp / "traces.jsonl").write_text(_trace_line("demo_0", "b.hdf5"))
    return lambda: load_episodes(DataConfig(demos=str(tmp / "a.hdf5")))


def _traces_build_over_another_files(tmp: Path):
    from ivlr_gym.data.annotate.pseudotrace import build_traces

    write_demos(tmp / "a.hdf5", [demo(0)])
    (tmp / "traces.jsonl").write_text(_trace_line("demo_0", "b.hdf5"))
    return lambda: build_traces(tmp / "a.hdf5")


def _truncated_parquet(tmp: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ivlr_gym.data.io.lerobot import _pq

    path = tmp / "file-000.parquet"
    pq.write_table(pa.table({"episode_index": list(range(100))}), path)
    path.write_bytes(path.read_bytes()[:-20])
    return lambda: _pq().read_table(path)


CASES = [
    ("yaml-number-not-a-number", _yaml("optim:\n  lr: fast\n"), ValueError, r"optim\.lr='fast': expected a number"),
    ("yaml-int-not-integral", _yaml("max_steps: '6.5'\n"), ValueError, r"max_steps='6\.5': expected an integer"),
    ("yaml-out-of-range", _yaml("max_steps: 0\n"), ValueError, r"max_steps=0: must be >= 1"),
    ("yaml-negative-lr", _yaml("optim:\n  lr: -1e-4\n"), ValueError, r"optim\.lr=-0\.0001: must be >= 0"),
    ("yaml-bool", _yaml("deterministic: maybe\n"), ValueError, r"deterministic='maybe': expected true or false"),
    ("yaml-tuple-length", _yaml("optim:\n  betas: [0.9]\n"), ValueError, r"optim\.betas=\[0\.9\]"),
    ("yaml-unknown-field", _yaml("optim:\n  lrr: 1e-4\n"), ValueError, r"optim\.lrr"),
    ("yaml-syntax", _yaml("optim: [\n"), ValueError, r"train\.yaml is not valid YAML"),
    ("override-not-a-number", _override("optim.lr=abc"), ValueError, r"optim\.lr='abc'"),
    (
        "override-policy-kwarg-typo",
        _override("eval.policy_kwargs.n_action_step=4"),
        ValueError,
        r"eval\.policy_kwargs: no setting 'n_action_step'\. Did you mean 'n_action_steps'",
    ),
    (
        "override-policy-kwarg-type",
        _override('eval.policy_kwargs.n_action_steps="4"'),
        ValueError,
        r"eval\.policy_kwargs: n_action_steps='4' \(str\) is not int \| None",
    ),
    (
        "override-env-kwarg-typo",
        _override("eval.env=IVLR-LiberoLong-v0", "eval.env_kwargs.image_sise=64"),
        ValueError,
        r"eval\.env_kwargs of IVLR-LiberoLong-v0: no setting 'image_sise'\. Did you mean 'image_size'",
    ),
    (
        "override-env-kwarg-type",
        _override("eval.env=IVLR-ManiSkill-PushCube-v0", "eval.env_kwargs.wrist=flase"),
        ValueError,
        r"eval\.env_kwargs of IVLR-ManiSkill-PushCube-v0: wrist='flase' \(str\) is not bool",
    ),
    (
        "override-unknown-env",
        _override("eval.env=IVLR-ManiSkill-PushCub-v0"),
        IVLRError,
        r"unknown env id 'IVLR-ManiSkill-PushCub-v0'\. Did you mean IVLR-ManiSkill-PushCube-v0",
    ),
    ("override-list-for-str", _override("model.variant=[1]"), ValueError, r"model\.variant=\[1\]: expected a string"),
    ("eval-negative-seed", _eval_config(seed=-1), ValueError, r"seed must be >= 0"),
    ("eval-negative-episodes", _eval_config(episodes=-2), ValueError, r"episodes must be >= 1"),
    ("eval-task-twice", _eval_config(tasks=[0, 3, 0]), ValueError, r"tasks \[0, 3, 0\] names a task twice"),
    (
        "eval-served-on-ray",
        _eval_config(policy_server=True, backend="ray"),
        ValueError,
        r"policy_server .* backend='local'",
    ),
    ("eval-bool-as-text", _eval_config(progress="no"), TypeError, r"EvalConfig\.progress must be bool, got 'no'"),
    (
        "eval-timeout-as-text",
        _eval_config(episode_timeout="5"),
        TypeError,
        r"EvalConfig\.episode_timeout must be float",
    ),
    ("eval-video-without-out", _eval_config(video=True), ValueError, r"video=True writes files into out_dir"),
    (
        "eval-env-kwargs-not-dict",
        _eval_config(env_kwargs=["wrist"]),
        TypeError,
        r"EvalConfig\.env_kwargs must be a dict",
    ),
    (
        "stress-misspelled-parameter",
        _eval_config(stress="trace_mask:rat=0.3"),
        ValueError,
        r"no parameter 'rat'\. Did you mean 'rate'",
    ),
    (
        "stress-parameter-type",
        _eval_config(stress="trace_mask:rate=high"),
        ValueError,
        r"rate='high': expected a float",
    ),
    ("stress-out-of-range-before-out", _stress_out_of_range, ValueError, r"rate must be in \[0, 1\]"),
    ("env-kwarg-failing-at-reset", _late_env_kwarg, TypeError, r"unexpected keyword argument.*wirst"),
    ("env-image-size-as-text", lambda tmp: lambda: SuiteEnv(["a"], None, "big", 10), ValueError, r"image_size='big'"),
    (
        "env-negative-budget",
        lambda tmp: lambda: FakeSuiteEnv(max_episode_steps=-5),
        ValueError,
        r"max_episode_steps=-5",
    ),
    (
        "make-kwarg-of-wrong-type",
        lambda tmp: lambda: ivlr_gym.make("IVLR-ManiSkill-PickCube-v0", wrist="flase"),
        ValueError,
        r"ManiSkillEnv: wrist='flase' \(str\) is not bool",
    ),
    (
        "unknown-task",
        lambda tmp: lambda: run_fake(tmp / "out", tasks=[7]),
        ValueError,
        r"tasks \[7\] are not tasks of Fake",
    ),
    ("out-of-another-evaluation", _evaluate_into_other, ValueError, r"another evaluation .*seed"),
    (
        "out-of-other-policy-settings",
        _evaluate_with_other_policy_settings,
        ValueError,
        r"another evaluation .*policy_settings",
    ),
    ("out-without-identity", _evaluate_into_unidentified, ValueError, r"episode records but no config\.json"),
    ("merge-missing-shard", _merge_missing, FileNotFoundError, r"b_typo: no such folder"),
    ("merge-mixed-identities", _merge_mixed, ValueError, r"different evaluations \(seed: 0 vs 1\)"),
    ("merge-shard-without-identity", _merge_unidentified, ValueError, r"merge shard .*b: it has no config\.json"),
    (
        "merge-into-another-evaluation",
        _merge_into_other,
        ValueError,
        r"merge into .*other: it holds another evaluation",
    ),
    ("checkpoint-without-variant", _checkpoint("ivlr.variant"), CheckpointError, r"config\.json has no ivlr\.variant"),
    (
        "checkpoint-without-observation-keys",
        _checkpoint("ivlr.observation_keys"),
        CheckpointError,
        r"no ivlr\.observation_keys",
    ),
    ("checkpoint-without-backbone", _checkpoint("backbone"), CheckpointError, r"config\.json has no backbone"),
    ("checkpoint-without-codec", _checkpoint("codec"), CheckpointError, r"config\.json has no codec"),
    (
        "demo-other-image-size",
        _demo_append(size=16),
        DemoFormatError,
        r"d\.hdf5 holds demos with cameras \[agentview_rgb 8x8x3.*\]; demo 'demo_2' has \[agentview_rgb 16x16x3",
    ),
    (
        "demo-other-camera-set",
        _demo_append(wrist=False),
        DemoFormatError,
        r"eye_in_hand_rgb 8x8x3\]; demo 'demo_2' has \[agentview_rgb 8x8x3\]",
    ),
    (
        "demo-other-env",
        _demo_append(env_id="IVLR-ManiSkill-StackCube-v0"),
        DemoFormatError,
        r"'IVLR-ManiSkill-PushCube-v0'; demo 'demo_2' is of 'IVLR-ManiSkill-StackCube-v0'",
    ),
    (
        "collect-other-image-size",
        _collect_other_size,
        DemoFormatError,
        r"d\.hdf5 holds demos collected with image_size=64.*image_size=128",
    ),
    (
        "traces-line-without-stages",
        _traces_without_stages,
        TraceFormatError,
        r"traces\.jsonl:1: field 'stages' is missing",
    ),
    ("traces-demo-twice", _traces_with_a_demo_twice, TraceFormatError, r"traces\.jsonl:2: demo 'demo_0' already"),
    ("traces-of-another-file", _traces_of_another_demo_file, TraceFormatError, r"holds the traces of b\.hdf5, not"),
    ("traces-build-over-another", _traces_build_over_another_files, TraceFormatError, r"would overwrite those"),
    ("truncated-parquet", _truncated_parquet, IVLRError, r"file-000\.parquet is not a readable parquet file"),
]


@pytest.mark.parametrize("setup, error, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_and_changes_nothing(tmp_path, setup, error, message):
    call = setup(tmp_path)
    before = hashes(tmp_path)
    with pytest.raises(error, match=message):
        call()
    assert hashes(tmp_path) == before


# ---- the CLI: one message, non-zero exit, traceback on request ----------------------------------
CLI_CASES = [
    (["merge", "{tmp}/nope", "--out", "{tmp}/m"], "nope: no such folder"),
    (["eval", "--policy", "random", "--env", "IVLR-ManiSkill-PickCube-v0", "--seed", "-1"], "seed must be >= 0"),
    (
        ["eval", "--policy", "random", "--env", "IVLR-ManiSkill-PickCube-v0", "--episodes", "-1"],
        "episodes must be >= 1",
    ),
    (
        ["eval", "--policy", "random", "--policy-kwarg", "sed=3"],
        "policy 'random': no setting 'sed'. Did you mean 'seed'",
    ),
    (["eval", "--policy", "random", "--json", "{tmp}/file.txt/r.json"], "--json {tmp}/file.txt/r.json: cannot create"),
    (["eval", "--policy", "random", "--out", "{tmp}/file.txt"], "--out {tmp}/file.txt: is a file, not a folder"),
    (["eval", "--policy", "random", "--tasks", "0;3"], "--tasks expects comma-separated task ids"),
    (["collect", "-n", "2", "--seed", "-3", "--out", "{tmp}/d.hdf5"], "--seed must be >= 0, got -3"),
    (
        ["collect", "--env", "IVLR-LiberoLong-v0", "-n", "2", "--exact-housing", "--out", "{tmp}/d.hdf5"],
        "--exact-housing is a ManiSkill option",
    ),
    (["train", "--set", "optim.lr=fast", "--set", "data.demos=x.hdf5"], "optim.lr='fast'"),
    # lists that mean sets: an item given twice, or an empty one, is an error
    (["eval", "--policy", "random", "--tasks", "0,3,0"], "--tasks '0,3,0' names a task twice"),
    (["train", "--set", "data.demos=x.hdf5", "--seeds", "0,,1"], "--seeds '0,,1' has an empty item"),
    (["train", "--set", "data.demos=x.hdf5", "--seeds", "0,1,0"], "--seeds '0,1,0' repeats a seed"),
    (["replicates", "{tmp}", "{tmp}/"], "is given twice; one evaluation folder per training seed"),
    (["eval", "--checkpoint", "{tmp}/c", "--checkpoint", "{tmp}/c"], "--checkpoint {tmp}/c is given twice"),
]


@pytest.mark.parametrize(
    "argv, message", CLI_CASES, ids=[" ".join(a[:2]) + f" #{i}" for i, (a, _) in enumerate(CLI_CASES)]
)
def test_cli_error_is_one_message_and_nonzero_exit(tmp_path, capsys, monkeypatch, argv, message):
    from ivlr_gym.cli import main

    monkeypatch.delenv("IVLR_DEBUG", raising=False)
    (tmp_path / "file.txt").write_text("x")
    argv = [a.format(tmp=tmp_path) for a in argv]
    before = hashes(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:  # the train command's own one-line refusals
        code, err = exc.code, str(exc.code)
    else:
        err = capsys.readouterr().err
    assert code not in (0, None)
    assert message.format(tmp=tmp_path) in err and "Traceback" not in err
    assert hashes(tmp_path) == before


def test_cli_debug_shows_the_traceback(tmp_path, monkeypatch):
    from ivlr_gym.cli import main

    argv = ["merge", str(tmp_path / "nope"), "--out", str(tmp_path / "m")]
    with pytest.raises(FileNotFoundError, match="no such folder"):
        main([*argv, "--debug"])
    monkeypatch.setenv("IVLR_DEBUG", "1")
    with pytest.raises(FileNotFoundError, match="no such folder"):
        main(argv)


# ---- faults that used to lose data ------------------------------------------------------------
def _lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]  # every line parses


@pytest.mark.parametrize("torn", [True, False], ids=["cut-mid-record", "cut-before-its-newline"])
def test_resume_after_a_torn_line_keeps_every_line_valid_and_each_episode_once(tmp_path, recwarn, torn):
    run_fake(tmp_path, episodes=2)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    fragment = lines[1][:40] if torn else lines[1]  # episode 1 killed mid-write
    (tmp_path / "episodes.jsonl").write_text(lines[0] + "\n" + fragment)
    rerun = CountingPolicy()
    run_fake(tmp_path, policy=rerun, episodes=3)
    assert rerun.resets == (2 if torn else 1)  # a complete record only lacked its newline: kept
    assert any("unreadable episode record" in str(w.message) for w in recwarn) == torn
    records = _lines(tmp_path / "episodes.jsonl")
    assert sorted(r["episode"] for r in records) == [0, 1, 2]
    again = CountingPolicy()
    run_fake(tmp_path, policy=again, episodes=3)  # nothing left to run, nothing warned
    assert again.resets == 0 and len(read_records(tmp_path)) == 3


def test_folder_is_pinned_only_once_an_episode_is_recorded(tmp_path):
    class FailsAtReset(CountingPolicy):
        def reset(self, seed=None):
            raise RuntimeError("typo in the policy's setup")

    with pytest.raises(RuntimeError, match="typo"):
        run_fake(tmp_path / "out", policy=FailsAtReset())
    assert not (tmp_path / "out" / "config.json").exists()
    run_fake(tmp_path / "out", seed=3)  # the corrected command is not "another evaluation"
    assert json.loads((tmp_path / "out" / "config.json").read_text())["seed"] == 3


def test_policy_settings_join_the_identity_and_defaults_keep_old_folders(tmp_path):
    run_fake(tmp_path / "a", policy=CountingPolicy(seed=7))
    assert json.loads((tmp_path / "a" / "config.json").read_text())["policy_settings"] == {"seed": 7}
    run_fake(tmp_path / "b")
    assert "policy_settings" not in json.loads((tmp_path / "b" / "config.json").read_text())


def test_merge_writes_the_identity_and_keeps_what_out_held(tmp_path):
    a, b = shard(tmp_path, "a"), shard(tmp_path, "b", shard="1/2")
    merged = merge_results([a], tmp_path / "m")
    assert json.loads((tmp_path / "m" / "config.json").read_text()) == json.loads((a / "config.json").read_text())
    assert len(merged.records) == 2 and merged.policy_name == "CountingPolicy"
    assert len(merge_results([b], tmp_path / "m").records) == 4  # merging into it adds, loses nothing
    with pytest.raises(ValueError, match="another evaluation"):  # eval --policy random --out MERGED
        run_fake(tmp_path / "m", policy=CountingPolicy(seed=1), episodes=4)


def test_shipped_checkpoints_still_say_what_model_they_are():
    from ivlr_gym.model.persistence import read_config

    for variant in ("full", "no_trace", "text_only", "vision_only"):
        _, config = read_config(SHIPPED / variant)
        assert config.variant == variant and "wrist_image" in config.observation_keys


def test_metrics_keep_one_line_per_step_after_a_kill_and_a_resume(tmp_path):
    from ivlr_gym.training.loop import _append_jsonl

    path = tmp_path / "metrics.jsonl"
    for step in (10, 20, 30):
        _append_jsonl(path, {"step": step, "loss": 1.0})
    with path.open("a") as fh:
        fh.write('{"step": 40, "lo')  # killed mid-write, during the save of step 40
    for step in (30, 40):  # resumed from the step-20 checkpoint: 30 and 40 are redone
        _append_jsonl(path, {"step": step, "loss": 0.5})
    records = _lines(path)
    assert [r["step"] for r in records] == [10, 20, 30, 40] and records[-1]["loss"] == 0.5


def test_yaml_numbers_are_numbers():
    from ivlr_gym.training.config import TrainConfig, apply_overrides, yaml_load

    assert yaml_load("lr: 5e-4\nsteps: 1e3\nname: e5") == {"lr": 5e-4, "steps": 1000.0, "name": "e5"}
    cfg = TrainConfig.from_dict({"optim": {"lr": "5e-4"}, "max_steps": "6", "save_every": 1e3})
    assert cfg.optim.lr == 5e-4 and cfg.max_steps == 6 and cfg.save_every == 1000 and isinstance(cfg.save_every, int)
    assert apply_overrides(cfg, ["optim.lr=1e-3", "eval.policy_kwargs.temperature=5e-1"]).eval.policy_kwargs == {
        "temperature": 0.5
    }


def test_a_copy_of_a_real_run_folder_is_untouched_by_refusals(tmp_path):
    """The same hashes check over a folder holding a real episode log and identity (a refused
    evaluation and a refused merge into it)."""
    out = shard(tmp_path, "run", shard="0/1")
    shutil.copytree(out, tmp_path / "copy")
    before = hashes(tmp_path)
    with pytest.raises(ValueError):
        run_fake(out, seed=9, episodes=4)
    with pytest.raises(ValueError):
        merge_results([shard(tmp_path / "x", "s", seed=9)], out)
    after = hashes(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("x/")} == before


@pytest.mark.maniskill
def test_a_misspelled_make_kwarg_fails_before_the_folder_is_pinned(tmp_path):
    """Real env: ManiSkill takes unknown make kwargs and rejects them only when it builds its
    scene, at the first reset."""
    out = tmp_path / "out"
    with pytest.raises(TypeError, match="wirst"):
        ivlr_gym.evaluate(CountingPolicy(), "IVLR-ManiSkill-PickCube-v0", env_kwargs={"wirst": False, "step_budget": 2},
                          episodes=1, out_dir=out, progress=False, on_error="record")  # fmt: skip
    assert not (out / "config.json").exists() and not (out / "episodes.jsonl").exists()
    result = ivlr_gym.evaluate(CountingPolicy(), "IVLR-ManiSkill-PickCube-v0",
                               env_kwargs={"wrist": False, "step_budget": 2},
                               episodes=1, out_dir=out, progress=False)  # fmt: skip
    assert len(result.records) == 1 and result.records[0].error is None


def test_a_record_glued_to_a_torn_one_by_an_older_version_is_recovered(tmp_path, recwarn):
    run_fake(tmp_path, episodes=2)
    first, second = (tmp_path / "episodes.jsonl").read_text().splitlines()
    (tmp_path / "episodes.jsonl").write_text(first + "\n" + second[:30] + second + "\n")
    rerun = CountingPolicy()
    run_fake(tmp_path, policy=rerun, episodes=2)
    assert rerun.resets == 0 and not [w for w in recwarn if "unreadable" in str(w.message)]


def test_ivlr_policy_kwargs_are_part_of_the_identity():
    from ivlr_gym.evaluation.runner import policy_settings
    from policies.ivlr import IVLRPolicy

    assert policy_settings(IVLRPolicy.from_pretrained(SHIPPED / "no_trace")) == {}
    tuned = IVLRPolicy.from_pretrained(SHIPPED / "no_trace", n_action_steps=4, temperature=0.5, keyframe_noise=0.5)
    assert policy_settings(tuned) == {"n_action_steps": 4, "temperature": 0.5, "keyframe_noise": 0.5}
    for bad in ({"keyframe_noise": -0.1}, {"keyframe_noise": float("nan")}, {"flow_steps": 0}, {"flow_steps": 2.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            IVLRPolicy.from_pretrained(SHIPPED / "no_trace", **bad)
