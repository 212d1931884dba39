"""Training-seed replicates and honest checkpoint selection: seeds differ in weights and share data
and codec; the replicate summary's numbers on hand-made results; the tables show a replicate group
as one row; ``eval.select`` is validated and decides what a run folder loads."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ivlr_gym import experiments as ex
from ivlr_gym.cli import main as cli
from ivlr_gym.data.io.demo import Demo, write_demos
from ivlr_gym.evaluation import replicates as rep
from ivlr_gym.evaluation.results import EpisodeRecord, EvalResult, wilson_interval
from ivlr_gym.model.ivlr import IVLRModel
from ivlr_gym.model.persistence import CheckpointError
from ivlr_gym.training import checkpoint as ckpt
from ivlr_gym.training.config import TrainConfig, apply_overrides
from ivlr_gym.training.data import module_digest
from ivlr_gym.training.replicates import parse_seeds, replicate_configs, train_replicates

ENV = "IVLR-ManiSkill-PushCube-v0"


# ---- replicates ------------------------------------------------------------------------------
def _demo(i: int, t: int = 16, size: int = 64) -> Demo:
    rng = np.random.default_rng(i)
    return Demo(
        f"demo_{i}", rng.uniform(-1, 1, (t, 7)).astype(np.float32), instruction="put the bowl on the plate",
        obs={"agentview_rgb": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
             "eye_in_hand_rgb": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
             "ee_states": rng.normal(size=(t, 6)), "gripper_states": rng.normal(size=(t, 2)),
             "joint_states": rng.normal(size=(t, 7))},
        env_id="IVLR-LiberoLong-v0",
    )  # fmt: skip


def _config(demos: Path, out: Path, **extra) -> TrainConfig:
    """A run that takes seconds: 3 synthetic LIBERO-layout demos (the replicate logic does not
    depend on what the frames show; tests/test_training.py trains on real ones), no_trace (no
    traces needed), a codec fitted for 3 steps."""
    cfg = TrainConfig.from_dict({
        "out_dir": str(out), "batch_size": 2, "max_steps": 2, "log_every": 1, "save_every": 1000,
        "data": {"demos": str(demos), "queries_per_row": 2, "codec_fit_steps": 3, "codec_fit_frames": 48,
                 "codec_fit_batch": 8, "cache_dir": str(out.parent / "cache")},
        "model": {"variant": "no_trace", "overrides": {"observation_keys": ["image", "wrist_image"]}},
        "optim": {"lr": 2e-3, "backbone_lr": 2e-3, "action_lr": 2e-3, "warmup_steps": 1, "min_lr": 1e-5},
    })  # fmt: skip
    return apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in extra.items()])


def test_seeds_differ_in_weights_and_share_data_and_codec(tmp_path):
    demos, root, cache = tmp_path / "demos.hdf5", tmp_path / "no_trace", tmp_path / "cache"
    write_demos(demos, [_demo(i) for i in range(3)])
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(_config(demos, root).to_dict()))
    assert cli(["train", "--config", str(path), "--seeds", "0,1", "--no-progress"]) == 0

    models = [IVLRModel.from_pretrained(ckpt.resolve_model_dir(root / f"seed{s}")) for s in (0, 1)]
    a, b = (m.state_dict() for m in models)
    trained = [k for k in a if not k.startswith("codec.")]
    assert any(not torch.equal(a[k], b[k]) for k in trained)  # different seeds, different weights
    assert module_digest(models[0].codec) == module_digest(models[1].codec)  # the same codec
    setups = [json.loads((root / f"seed{s}" / "setup.json").read_text()) for s in (0, 1)]
    assert setups[0]["episodes"] == setups[1]["episodes"] == 3
    codecs = [s["codec"] for s in setups]
    assert "final_loss" in codecs[0] and "final_loss" not in codecs[1]  # fitted by seed 0, a cache hit for seed 1
    assert codecs[0]["cached"] == codecs[1]["cached"]
    assert len(list(cache.glob("codec-*.safetensors"))) == 1
    for camera in ("image", "wrist_image"):  # one latent cache per camera, read by both seeds
        assert len([p for p in cache.glob(f"latents-{camera}-*") if not p.name.endswith(".partial")]) == 1
    saved = [json.loads((root / f"seed{s}" / "train_config.json").read_text()) for s in (0, 1)]
    assert [c["seed"] for c in saved] == [0, 1] and [c["data"]["codec_seed"] for c in saved] == [0, 0]
    assert ckpt.resolve_model_dir(root / "seed0") == root / "seed0" / ckpt.CHECKPOINTS / ckpt.LAST / ckpt.MODEL_DIR
    with pytest.raises(CheckpointError, match="seed0, seed1"):
        ckpt.resolve_model_dir(root)

    # resumable per seed: seed 1 continues, seed 2 starts (on the folder's codec), seed 0 is kept
    results = train_replicates(
        _config(demos, root, max_steps=3), [1, 2], resume=True, progress=False, log=lambda s: None
    )
    assert [r.step for r in results] == [3, 3]
    assert ckpt.last_checkpoint(root / "seed0").name == "000002"
    assert json.loads((root / "replicates.json").read_text()) == {
        "seeds": [0, 1, 2], "codec_seed": 0, "runs": {"0": "seed0", "1": "seed1", "2": "seed2"}}  # fmt: skip
    seed2 = json.loads((root / "seed2" / "setup.json").read_text())["codec"]
    assert seed2["cached"] == codecs[0]["cached"] and "final_loss" not in seed2
    with pytest.raises(ValueError, match="data.codec_seed=0"):
        train_replicates(_config(demos, root, **{"data.codec_seed": 5}), [3], progress=False, log=lambda s: None)
    assert ex.expand_checkpoints([root]) == [(str(root / f"seed{s}"), str(root), s) for s in (0, 1, 2)]
    assert ex.expand_checkpoints([root / "seed1", demos]) == [
        (str(root / "seed1"), str(root), 1),
        (str(demos), None, None),
    ]


def test_replicate_configs_share_one_codec_seed():
    cfg = TrainConfig(out_dir="runs/x")
    assert [c.data.codec_seed for c in replicate_configs(cfg, [3, 4])] == [3, 3]  # the first seed
    given = apply_overrides(cfg, ["data.codec_seed=7"])
    assert [(c.seed, c.data.codec_seed, c.out_dir) for c in replicate_configs(given, [3, 4])] == [
        (3, 7, "runs/x/seed3"), (4, 7, "runs/x/seed4")]  # fmt: skip
    assert parse_seeds("0, 2-4") == [0, 2, 3, 4]
    with pytest.raises(ValueError, match="repeats"):
        parse_seeds("1,1")
    with pytest.raises(SystemExit, match="--seeds"):
        cli(["train", "--set", "data.demos=x.hdf5", "--parallel", "2"])


# ---- the replicate summary -------------------------------------------------------------------
def _result(successes: int, n: int, task: int = 0) -> EvalResult:
    return EvalResult([EpisodeRecord("E", "S", task, "t", i, i, i < successes, 10) for i in range(n)])


def test_replicate_summary_on_known_numbers():
    few = rep.replicate_summary([_result(2, 10), _result(4, 10), _result(6, 10)], seeds=[0, 1, 2])
    assert few["rates"] == [0.2, 0.4, 0.6] and few["seeds"] == [0, 1, 2]
    assert few["mean"] == pytest.approx(0.4) and (few["min"], few["max"]) == (0.2, 0.6)
    lo, hi = few["interval"]
    assert lo < few["mean"] < hi and 0.0 <= lo and hi <= 1.0
    pooled = few["pooled"]
    assert (pooled["successes"], pooled["episodes"]) == (12, 30)
    assert (pooled["low"], pooled["high"]) == pytest.approx(wilson_interval(12, 30))

    many = rep.replicate_summary([_result(20, 100), _result(40, 100), _result(60, 100)])
    assert many["mean"] == pytest.approx(0.4)
    assert many["interval"][0] < 0.4 < many["interval"][1]
    assert many["interval"][1] - many["interval"][0] < hi - lo  # more episodes: narrower
    # seeds that agree still leave the episodes' noise (a runs-only bootstrap would give width 0)
    same = rep.replicate_summary([_result(4, 10)] * 3)
    assert same["interval"][0] < 0.4 < same["interval"][1]
    assert rep.replicate_summary([_result(4, 10)] * 3) == same  # seeded: reproducible
    never = rep.replicate_summary([_result(0, 10)] * 3)  # 0/n seeds: the interval still has room above 0
    assert never["interval"][0] == 0.0 and 0.05 < never["interval"][1] < 0.2  # Wilson, 0/30 pooled: 11 %

    # tasks are strata: a seed's rate is the mean of its task rates
    two_tasks = [EvalResult(_result(1, 4, 0).records + _result(3, 4, 1).records)] * 2
    assert rep.replicate_summary(two_tasks)["rates"] == [0.5, 0.5]
    with pytest.raises(ValueError, match="2 seeds for 3"):
        rep.replicate_summary([_result(1, 2)] * 3, seeds=[0, 1])


def _eval_folder(root: Path, name: str, successes: int, n: int, **identity) -> Path:
    """An ``ivlr-gym eval --out`` folder as evaluate() writes it: config.json + episodes.jsonl."""
    folder = root / name
    folder.mkdir()
    base = {"env_id": "E", "policy": "IVLR-full", "checkpoint": f"ckpt/{name}", "seed": 0, "stress": []}
    (folder / "config.json").write_text(json.dumps({**base, **identity}))
    (folder / "episodes.jsonl").write_text("".join(r.to_json() + "\n" for r in _result(successes, n).records))
    return folder


def test_replicates_of_eval_folders_and_what_they_refuse(tmp_path, capsys):
    folders = [_eval_folder(tmp_path, f"s{i}", k, 10) for i, k in enumerate((2, 4, 6))]
    summary = rep.folder_replicates(folders, seeds=[0, 1, 2])
    assert summary == {**rep.replicate_summary([_result(2, 10), _result(4, 10), _result(6, 10)], [0, 1, 2]),
                       "folders": [str(f) for f in folders], "policy": "IVLR-full", "first_episodes": None}  # fmt: skip

    assert cli(["replicates", *map(str, folders), "--seeds", "0,1,2", "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "seed 1: 4/10 = 40.0 %" in out and "IVLR-full: 40.0 [" in out and "pooled 12/30" in out
    assert json.loads((tmp_path / "r.json").read_text())["rates"] == [0.2, 0.4, 0.6]

    other_settings = _eval_folder(tmp_path, "n4", 3, 10, policy_settings={"n_action_steps": 4})
    with pytest.raises(ValueError, match="not replicates of one evaluation.*policy_settings"):
        rep.folder_replicates([folders[0], other_settings])
    fewer = _eval_folder(tmp_path, "short", 3, 8)
    with pytest.raises(ValueError, match="8 episodes .* 10.*resumes"):
        rep.folder_replicates([folders[0], fewer])
    assert rep.folder_replicates([folders[0], fewer], episodes=8)["successes"] == [2, 3]  # the first 8 of each
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        rep.folder_replicates(folders, episodes=0)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        rep.folder_replicates([folders[0], tmp_path / "missing"])
    with pytest.raises(ValueError, match="two or more"):
        rep.folder_replicates([folders[0]])
    with pytest.raises(ValueError, match="2 seeds for 3 folders"):
        rep.folder_replicates(folders, seeds=[0, 1])
    assert cli(["replicates", *map(str, folders), "--seeds", "a,b,c"]) == 1
    assert "comma-separated integers" in capsys.readouterr().err


def test_tables_show_a_replicate_group_as_one_row(tmp_path):
    def cell(row, k, n, setting="base", group=None, seed=None, variant="full"):
        lo, hi = wilson_interval(k, n)
        return ex.Cell(row, "ivlr", "IVLR-X-v0", setting, k, n, lo, hi, None, None, "f", variant,
                       group=group, train_seed=seed, task_counts={"S/0": [k, n]})  # fmt: skip

    cells = [
        cell("IVLR-full seed0", 2, 10, group="IVLR-full", seed=0),
        cell("IVLR-full seed1", 4, 10, group="IVLR-full", seed=1),
        cell("IVLR-full seed0", 1, 10, "stale", group="IVLR-full", seed=0),
        cell("IVLR-full seed1", 1, 10, "stale", group="IVLR-full", seed=1),
        cell("IVLR-no_trace", 5, 10, variant="no_trace"),
    ]
    summary = ex.cells_summary(cells[:2])
    ablation = ex.ablation_table(cells)
    assert f"| IVLR-full (2 seeds) | text + keyframes | {ex.replicate_text(summary)} n=2×10 |" in ablation
    assert "seeds 20.0 / 40.0 (20.0–40.0) · pooled 6/20" in ablation and "| IVLR-no_trace | none | 50.0 [" in ablation
    assert ex.REPLICATE_NOTE in ablation
    stress = ex.stress_table(cells, "IVLR-X-v0")
    assert "(Δ -20.0)" in stress  # the seeds' mean: 30 % → 10 %
    ex.write_json(cells, tmp_path / "results.json")
    saved = json.loads((tmp_path / "results.json").read_text())
    groups = [r for r in saved if r.get("kind") == "replicate"]
    assert [(g["row"], g["setting"], g["rates"]) for g in groups] == [("IVLR-full", "base", [0.2, 0.4]),
                                                                      ("IVLR-full", "stale", [0.1, 0.1])]  # fmt: skip
    assert sum(r.get("kind") == "ivlr" for r in saved) == 5
    ex.bar_chart(cells, tmp_path / "chart.png")
    assert (tmp_path / "chart.png").stat().st_size > 5000
    # the grouping key is no part of a cell's evaluation identity
    row = ex.Row("IVLR-full seed0", "ivlr", "runs/x/seed0", kind="ivlr")
    grouped = ex.Row("IVLR-full seed0", "ivlr", "runs/x/seed0", kind="ivlr", group="IVLR-full", train_seed=0)
    from ivlr_gym.experiments import cell_folder

    setting = ex.Setting("base")
    assert cell_folder(tmp_path, row, "E", setting, 0, {}) == cell_folder(tmp_path, grouped, "E", setting, 0, {})


def test_a_cell_resumes_in_the_folder_it_ran_in_under_another_row_name(tmp_path):
    """A replicate row's name depends on the grid's other checkpoints; its finished cells do not."""
    import hashlib

    from ivlr_gym.experiments import _mark_cell, cell_folder, find_cell_folder

    setting, kw = ex.Setting("base"), {"image_size": 64}
    alone = ex.Row("IVLR-full seed0", "ivlr", "runs/x/seed0", kind="ivlr")
    beside = ex.Row("IVLR-full [runs/x] seed0", "ivlr", "runs/x/seed0", kind="ivlr")
    other = ex.Row("IVLR-full [runs/y] seed0", "ivlr", "runs/y/seed0", kind="ivlr")
    key = {"row": {"name": alone.name, "policy": "ivlr", "checkpoint": "runs/x/seed0", "kwargs": [], "kind": "ivlr"},
           "env": "E", "env_kwargs": kw, "stress": [], "seed": 0}  # fmt: skip
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    assert cell_folder(tmp_path, alone, "E", setting, 0, kw).name == f"base-{digest}"  # old folders keep their names
    first = find_cell_folder(tmp_path, alone, "E", setting, 0, kw)
    assert first == cell_folder(tmp_path, alone, "E", setting, 0, kw) and not first.exists()
    _mark_cell(first, alone, "E", setting, 0, kw)
    assert find_cell_folder(tmp_path, beside, "E", setting, 0, kw) == first
    assert find_cell_folder(tmp_path, other, "E", setting, 0, kw) != first  # another checkpoint: another cell
    assert find_cell_folder(tmp_path, beside, "E", setting, 1, kw) != first  # other episodes: another cell
    assert find_cell_folder(tmp_path, beside, "E", ex.Setting("stale_trace", ("stale_trace",)), 0, kw) != first


# ---- honest selection ------------------------------------------------------------------------
def test_select_best_needs_30_validation_episodes_on_other_seeds():
    best = {"eval": {"select": "best", "env": ENV, "episodes": 10, "seed": 1000}}
    with pytest.raises(ValueError, match=r"eval\.episodes=10.*eval\.episodes>=30"):
        TrainConfig.from_dict(best)
    with pytest.raises(ValueError, match=r"eval\.seed=0"):
        TrainConfig.from_dict({"eval": {**best["eval"], "episodes": 30, "seed": 0}})
    with pytest.raises(ValueError, match=r"eval\.select='best' needs a validation env"):
        TrainConfig.from_dict({"eval": {"select": "best", "episodes": 30}})
    with pytest.raises(ValueError, match=r"eval\.select='first'"):
        TrainConfig.from_dict({"eval": {"select": "first"}})
    assert TrainConfig.from_dict({"eval": {**best["eval"], "episodes": 30}}).eval.select == "best"
    assert TrainConfig().eval.select == "last"
    for name in ("pushcube", "stackcube"):  # the shipped recipes ship their last checkpoint
        assert TrainConfig.from_file(f"configs/{name}_tiny.yaml").eval.select == "last"


@pytest.mark.parametrize(
    "select, has_best, expected",
    [
        ("last", True, "last"),
        ("best", True, "best"),
        ("best", False, "last"),
        (None, True, "best"),
        (None, False, "last"),
    ],
)
def test_run_folder_loads_what_its_select_names(tmp_path, select, has_best, expected):
    model_dirs = {"last": tmp_path / "checkpoints" / "000010" / ckpt.MODEL_DIR, "best": tmp_path / ckpt.BEST}
    for name, folder in model_dirs.items():
        if name == "best" and not has_best:
            continue
        folder.mkdir(parents=True)
        (folder / "config.json").write_text("{}")
        (folder / "model.safetensors").write_bytes(b"")
    (tmp_path / "checkpoints" / ckpt.LAST).symlink_to("000010")
    eval_section = {"episodes": 30} if select is None else {"episodes": 30, "select": select}  # None: an old run
    (tmp_path / "train_config.json").write_text(json.dumps({"seed": 0, "eval": eval_section}))
    want = tmp_path / ckpt.BEST if expected == "best" else tmp_path / "checkpoints" / ckpt.LAST / ckpt.MODEL_DIR
    assert ckpt.resolve_model_dir(tmp_path) == want


@pytest.mark.parametrize("select", ["last", "best"])
def test_training_evaluations_log_their_seeds_and_keep_best_only_when_selected(tmp_path, monkeypatch, select):
    """The loop's evaluator (the env and the episodes stubbed: what matters is the bookkeeping)."""
    from ivlr_gym.training import loop

    rates = iter([0.3, 0.5, 0.4])

    def fake_evaluate(policy, env, episodes, seed, progress):
        k = round(next(rates) * episodes)
        return EvalResult([EpisodeRecord(ENV, "S", 0, "t", i, 10_000 + seed + i, i < k, 5) for i in range(episodes)])

    class Model:
        def eval(self): ...
        def train(self): ...
        def save_pretrained(self, folder):
            Path(folder).mkdir(parents=True)
            (Path(folder) / "config.json").write_text("{}")

    class Accelerator:
        def log(self, values, step): ...

    monkeypatch.setattr(loop, "evaluate", fake_evaluate)
    monkeypatch.setattr(loop, "make", lambda env_id, **kw: type("Env", (), {"close": lambda self: None})())
    monkeypatch.setattr(loop, "load_entry_point", lambda spec: lambda model, **kw: object())
    cfg = TrainConfig.from_dict(
        {"out_dir": str(tmp_path), "eval": {"env": ENV, "episodes": 30, "seed": 1000, "select": select}}
    )
    evaluator, best = loop._Evaluator(cfg), None
    for step in (10, 20, 30):
        best = evaluator.run(Model(), step, best, Accelerator())
    evaluator.close()
    logged = [json.loads(line) for line in (tmp_path / "eval.jsonl").read_text().splitlines()]
    assert [r["success"] for r in logged] == [0.3, 0.5, 0.4]
    assert all(
        r["seed"] == 1000 and r["seeds"] == list(range(11_000, 11_030)) and r["select"] == select for r in logged
    )
    if select == "last":
        assert best is None and not (tmp_path / ckpt.BEST).exists()
    else:
        assert best["step"] == 20
        assert json.loads((tmp_path / ckpt.BEST / "best.json").read_text())["seeds"] == logged[1]["seeds"]


def test_two_seeds_of_a_variant_evaluated_together_get_a_folder_each():
    """``ivlr-gym eval --checkpoint runs/full/seed0 --checkpoint runs/full/seed1 --out D``: both
    policies are ``IVLR-full``; their records go to D/IVLR-full-seed0 and D/IVLR-full-seed1, not
    into one folder."""
    from types import SimpleNamespace

    from ivlr_gym.cli import _policy_folders

    full, other = SimpleNamespace(name="IVLR-full"), SimpleNamespace(name="IVLR-no_trace")
    assert _policy_folders([full, full, other], ["r/full/seed0", "r/full/seed1", "r/nt/seed0"]) == [
        "IVLR-full-seed0", "IVLR-full-seed1", "IVLR-no_trace"]  # fmt: skip
    assert _policy_folders([full, full], ["a/seed0", "b/seed0"]) == ["IVLR-full-seed0-0", "IVLR-full-seed0-1"]
    assert _policy_folders([full, other], None) == ["IVLR-full", "IVLR-no_trace"]
