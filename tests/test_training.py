"""Training on real demos: the loss falls, resume is exact, schedules follow the config, a model
overfit on one trace regenerates it, and bad input stops with a message that names it.

CI-sized: 3 StackCube demos (64 px, both cameras) collected once per module; a codec fitted
for a few steps (its quality does not matter here, only that the pipeline is real)."""

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from ivlr_gym.data.annotate.pseudotrace import build_traces, load_traces
from ivlr_gym.data.collect.collect import collect_maniskill
from ivlr_gym.model.ivlr import IVLRModel, LossWeights, TraceSample
from ivlr_gym.model.persistence import CheckpointError
from ivlr_gym.training import checkpoint as ckpt
from ivlr_gym.training.config import OptimConfig, TrainConfig, apply_overrides
from ivlr_gym.training.data import DataError, convert_frames, load_episodes
from ivlr_gym.training.loop import TrainingError, train
from ivlr_gym.training.optim import lr_at, make_optimizer, set_lr

pytestmark = pytest.mark.maniskill

ENV = "IVLR-ManiSkill-StackCube-v0"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("train") / "stackcube.hdf5"
    report = collect_maniskill(ENV, 3, path, seed=11, image_size=64, wrist=True, progress=False)
    assert len(report.written) == 3, report.summary()
    build_traces(path)
    return path


def config(demos, out, **extra) -> TrainConfig:
    base = {
        "out_dir": str(out),
        "seed": 0,
        "batch_size": 3,
        "max_steps": 40,
        "log_every": 1,
        "save_every": 1000,
        "data": {"demos": str(demos), "queries_per_row": 4, "codec_fit_steps": 30, "codec_fit_frames": 300},
        "model": {"overrides": {"observation_keys": ["image", "wrist_image"], "max_stages": 4}},
        "optim": {"lr": 2e-3, "backbone_lr": 2e-3, "action_lr": 2e-3, "warmup_steps": 2, "min_lr": 1e-5},
    }
    cfg = TrainConfig.from_dict(base)
    return apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in extra.items()])


def metrics(out) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def fixed_batch_losses(cfg, model) -> dict[str, float]:
    """Losses of one fixed batch (the first epoch-0 row of every demo) — deterministic, unlike
    the training batches, whose noise hides a trend over a few dozen steps."""
    from ivlr_gym.training.loop import build_dataset

    episodes = load_episodes(cfg.data)
    data = build_dataset(cfg, model, episodes, progress=False)
    firsts = np.unique(data.episode_of, return_index=True)[1]
    batch = data.collate([data[int(i)] for i in firsts])
    model.eval()
    with torch.no_grad():
        return {k: float(v) for k, v in model(batch).items()}


def test_loss_falls_and_checkpoints_load(demos, tmp_path):
    from ivlr_gym.training.loop import build_model

    cfg = config(demos, tmp_path / "run", max_steps=60, **{"data.queries_per_row": 8, "data.reasoning_fraction": 1.0})
    result = train(cfg, progress=False)
    folder = ckpt.last_checkpoint(tmp_path / "run")
    assert result.step == 60 and folder.name == "000060"
    trained = IVLRModel.from_pretrained(folder / ckpt.MODEL_DIR)
    assert trained.config.observation_keys == ("image", "wrist_image")
    before = fixed_batch_losses(cfg, build_model(cfg, load_episodes(cfg.data), progress=False)[0])
    after = fixed_batch_losses(cfg, trained)
    # the action loss falls slowest (its targets differ at every step; 0.91x measured in CI)
    for key, factor in (("text", 0.5), ("flow", 0.9), ("action", 0.95)):
        assert after[key] < factor * before[key], (key, before[key], after[key])
    actions = np.concatenate([e.actions for e in load_episodes(cfg.data)])
    np.testing.assert_allclose(trained.action_head.mean.numpy(), actions.mean(0), atol=1e-5)  # stats from the data


def test_every_variant_gets_the_same_fitted_codec(demos, tmp_path):
    """The frozen codec is part of the data, not of the variant: full and no_trace must see the
    same latents, although their other modules draw different numbers of random values."""
    from ivlr_gym.training.loop import build_model

    episodes = load_episodes(config(demos, tmp_path).data)
    codecs = []
    for variant in ("full", "no_trace"):
        cfg = config(demos, tmp_path / variant, **{"model.variant": variant, "data.cache_dir": str(tmp_path / "cache")})
        codecs.append(build_model(cfg, episodes, progress=False)[0].codec.state_dict())
    assert len(list((tmp_path / "cache").glob("codec-*.safetensors"))) == 1  # fitted once
    assert all(torch.equal(codecs[0][k], codecs[1][k]) for k in codecs[0])


def test_init_may_switch_the_gripper_to_a_choice_but_nothing_else(demos, tmp_path):
    """A fine-tune from ``model.init`` may turn the gripper into a two-way choice (same weights,
    read as a logit); any other change of the model config is refused, naming the field."""
    from ivlr_gym.training.loop import build_model

    cfg = config(demos, tmp_path / "base")
    episodes = load_episodes(cfg.data)
    base = build_model(cfg, episodes, progress=False)[0]
    base.save_pretrained(tmp_path / "base_model")
    overrides = {"observation_keys": ["image", "wrist_image"], "max_stages": 4}
    switched = config(
        demos,
        tmp_path / "ft",
        **{"model.init": str(tmp_path / "base_model"), "model.overrides": {**overrides, "binary_action_dims": [6]}},
    )
    model = build_model(switched, episodes, progress=False)[0]
    assert model.config.binary_action_dims == (6,) and model.action_head.binary.tolist() == [False] * 6 + [True]
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), base.state_dict().values()))
    other = config(
        demos,
        tmp_path / "bad",
        **{"model.init": str(tmp_path / "base_model"), "model.overrides": {**overrides, "chunk_size": 4}},
    )
    with pytest.raises(CheckpointError, match="has another config.*chunk_size"):
        build_model(other, episodes, progress=False)


def test_a_no_trace_checkpoint_warm_starts_a_gated_full_fine_tune(demos, tmp_path):
    """``model.init`` of a no_trace checkpoint with ``variant: full, trace_read: gated``: the old
    weights as saved, every caption word known to the tokenizer, a fresh reader whose output
    layers grow from 0 in training; a trace checkpoint cannot become another variant."""
    from ivlr_gym.training.loop import build_model

    overrides = {"observation_keys": ["image", "wrist_image"], "max_stages": 4}
    base_cfg = config(demos, tmp_path / "base", **{"model.variant": "no_trace"})
    episodes = load_episodes(base_cfg.data)
    base = build_model(base_cfg, episodes, progress=False)[0]
    base.save_pretrained(tmp_path / "no_trace")
    gated = {"model.init": str(tmp_path / "no_trace"), "model.overrides": {**overrides, "trace_read": "gated"}}
    cfg = config(demos, tmp_path / "gated", max_steps=4, **gated)
    model, info = build_model(cfg, episodes, progress=False)
    assert info["warm_start"]["from"] == {"variant": "no_trace", "trace_read": "prefix"}
    assert model.config.gated_trace and model.trace_reader.output_norms == (0.0, 0.0)
    unk = model.tokenizer.unk_token_id
    assert all(unk not in model.tokens(c) for e in episodes for c in e.captions)
    saved = base.state_dict()
    for key, value in model.state_dict().items():
        if key in saved:  # grown vocabularies keep their old rows
            old = saved[key]
            assert torch.equal(value[: old.shape[0]] if old.dim() else value, old), key
    train(cfg, progress=False)
    assert metrics(tmp_path / "gated")[-1]["reader/attention"] > 0
    base_cfg.model.variant = "full"
    build_model(base_cfg, episodes, progress=False)[0].save_pretrained(tmp_path / "full")
    other = config(
        demos, tmp_path / "bad", **{**gated, "model.init": str(tmp_path / "full"), "model.variant": "text_only"}
    )
    with pytest.raises(CheckpointError, match="only a no_trace model"):
        build_model(other, episodes, progress=False)


def test_aux_targets_are_object_offsets_from_the_hand_and_train_a_head_a_fine_tune_adds(demos, tmp_path):
    """``data.aux_targets``: each query carries the named objects' positions minus the hand's at
    its own step (normalised); a ``model.init`` fine-tune gains the head fresh, the other
    weights as saved; the head's loss falls; a key the demos lack is named."""
    from ivlr_gym.data.io.demo import read_demos
    from ivlr_gym.training.loop import build_dataset, build_model

    keys = ["objects/cubeA/pos", "objects/cubeB/pos"]
    base_cfg = config(demos, tmp_path / "base")
    base = build_model(base_cfg, load_episodes(base_cfg.data), progress=False)[0]
    base.save_pretrained(tmp_path / "base_model")
    cfg = config(demos, tmp_path / "aux", **{"data.aux_targets": keys, "model.init": str(tmp_path / "base_model")})
    episodes = load_episodes(cfg.data)
    model = build_model(cfg, episodes, progress=False)[0]
    assert model.config.aux_dim == 6 and model.aux_head is not None and base.aux_head is None
    saved = base.state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in model.state_dict().items() if not k.startswith("aux_head."))

    data = build_dataset(cfg, model, episodes, progress=False)
    demo = read_demos(demos, ids=[episodes[0].demo_id])[0]
    plan = data.plan(0)
    batch = data.collate([(data.row(plan), data.sample_id(plan))])
    assert plan.episode == 0 and batch.aux_targets.shape == (len(plan.steps), 6)
    for j, t in enumerate(plan.steps):
        hand = demo.privileged["tcp_pos"][t]
        want = np.concatenate([demo.privileged[k][t] - hand for k in keys])
        np.testing.assert_allclose(batch.aux_targets[j].numpy() * data.aux_std + data.aux_mean, want, atol=1e-5)

    model.eval()
    with torch.no_grad():
        before = float(model(batch)["aux"])
    train(cfg, progress=False)
    trained = IVLRModel.from_pretrained(ckpt.last_checkpoint(tmp_path / "aux") / ckpt.MODEL_DIR)
    trained.eval()
    with torch.no_grad():
        after = float(trained(batch)["aux"])
    assert trained.config.aux_dim == 6 and after < 0.7 * before, (before, after)
    assert "aux" in metrics(tmp_path / "aux")[-1]
    with pytest.raises(DataError, match=r"no privileged \['objects/cubeC/pos'\]"):
        load_episodes(config(demos, tmp_path, **{"data.aux_targets": ["objects/cubeC/pos"]}).data)


def test_resume_continues_the_same_run(demos, tmp_path):
    """Interrupted after step 3 (mid-epoch), then resumed."""
    run = dict(max_steps=6, save_every=4, batch_size=2)
    whole = train(config(demos, tmp_path / "whole", **run), progress=False)
    cut = tmp_path / "cut"
    train(config(demos, cut, **run), progress=False, until=3)
    with pytest.raises(TrainingError, match="already holds checkpoints"):
        train(config(demos, cut, **run), progress=False)
    resumed = train(config(demos, cut, **run), resume=True, progress=False)
    assert whole.step == resumed.step == 6
    a = IVLRModel.from_pretrained(ckpt.last_checkpoint(tmp_path / "whole") / ckpt.MODEL_DIR).state_dict()
    b = IVLRModel.from_pretrained(ckpt.last_checkpoint(cut) / ckpt.MODEL_DIR).state_dict()
    assert max(float((a[k].float() - b[k].float()).abs().max()) for k in a) <= 1e-6
    losses = {r["step"]: r["total"] for r in metrics(tmp_path / "whole")}
    for r in metrics(cut):  # the resumed run continues the same loss curve
        assert r["total"] == pytest.approx(losses[r["step"]], abs=1e-5)
    with pytest.raises(CheckpointError, match="model: checkpoint"):
        train(config(demos, cut, max_steps=8, **{"model.variant": "no_trace"}), resume=True, progress=False)
    with pytest.warns(UserWarning, match="batch size 3"):
        train(config(demos, cut, max_steps=7, batch_size=3), resume=True, progress=False)


def test_self_keyframes_condition_action_rows_and_resume_exactly(demos, tmp_path):
    """With the switch on, action rows carry the model's own sampled keyframes (not the clean
    frames) once the bank is sampled, and a run cut between refreshes resumes bit-identically."""
    from ivlr_gym.training.loop import build_dataset, build_model
    from ivlr_gym.training.self_keyframes import SelfKeyframeBank

    switch = {
        "self_keyframes.fraction": 1.0,
        "self_keyframes.start": 2,
        "self_keyframes.every": 3,
        "self_keyframes.samples": 1,
        "data.reasoning_fraction": 0.0,
        "augment.context_mask": False,
    }
    run = dict(max_steps=6, save_every=4, batch_size=2, **switch)
    train(config(demos, tmp_path / "whole", **run), progress=False)
    log = [json.loads(line) for line in (tmp_path / "whole" / "self_keyframes.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 5] and all(np.isfinite(r["latent_mse"]) for r in log)
    cut = tmp_path / "cut"
    train(config(demos, cut, **run), progress=False, until=4)  # bank of step 2 saved at step 4
    assert SelfKeyframeBank.load(ckpt.last_checkpoint(cut) / ckpt.STATE_DIR).step == 2
    train(config(demos, cut, **run), resume=True, progress=False)
    a = IVLRModel.from_pretrained(ckpt.last_checkpoint(tmp_path / "whole") / ckpt.MODEL_DIR).state_dict()
    b = IVLRModel.from_pretrained(ckpt.last_checkpoint(cut) / ckpt.MODEL_DIR).state_dict()
    assert max(float((a[k].float() - b[k].float()).abs().max()) for k in a) <= 1e-6

    cfg = config(demos, tmp_path / "rows", **switch)
    episodes = load_episodes(cfg.data)
    model = IVLRModel.from_pretrained(ckpt.last_checkpoint(tmp_path / "whole") / ckpt.MODEL_DIR)
    data = build_dataset(cfg, model, episodes, progress=False)
    clean = data.clean_keyframes()
    assert not data.plan(0).self_keyframes  # an empty bank: the clean (or noised) frames
    data.bank = SelfKeyframeBank.load(ckpt.last_checkpoint(tmp_path / "whole") / ckpt.STATE_DIR)
    compared = 0
    for i in range(len(data)):
        plan = data.plan(i)
        assert plan.self_keyframes and not plan.reasoning
        sample = data.bank.tokens[plan.episode][0]
        for j, stage in enumerate(plan.stages):
            if sample[j] is not None:
                assert np.array_equal(np.asarray(stage.keyframe), sample[j])
                assert not np.allclose(np.asarray(stage.keyframe, np.float32), clean[plan.episode][j])
                compared += 1
    assert compared > 0
    off_config = config(demos, tmp_path / "off")
    off = build_dataset(off_config, build_model(off_config, episodes, False)[0], episodes, False)
    assert off.self_fraction == 0.0
    with pytest.raises(ValueError, match="self_keyframes.fraction"):
        config(demos, tmp_path / "bad", **{"self_keyframes.fraction": 1.5})


def test_learning_rates_follow_the_config(demos, tmp_path):
    cfg = OptimConfig(lr=3e-4, backbone_lr=1e-4, action_lr=1e-3, min_lr=1e-6, warmup_steps=10)
    from ivlr_gym.model.config import preset
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    model = IVLRModel(preset("tiny"), build_word_tokenizer(["pick the cube"]))
    opt = make_optimizer(model, cfg)
    names = {g["name"]: g for g in opt.param_groups}
    assert set(names) == {"backbone", "action", "other"}
    assert any(p is model.act_query for p in names["action"]["params"])
    assert any(p is model.flow_head.out.weight for p in names["other"]["params"])
    assert sum(len(g["params"]) for g in opt.param_groups) == len([p for p in model.parameters() if p.requires_grad])
    assert (opt.defaults["betas"], opt.defaults["eps"], opt.defaults["weight_decay"]) == ((0.9, 0.95), 1e-8, 1e-8)
    total = 110
    for step, expect in [(0, 0.1), (4, 0.5), (9, 1.0), (10, 1.0), (60, 0.5), (110, 0.0), (200, 0.0)]:
        lrs = set_lr(opt, step, cfg, total)
        for name, peak in (("backbone", 1e-4), ("action", 1e-3), ("other", 3e-4)):
            want = peak * expect if step < 10 else cfg.min_lr + (peak - cfg.min_lr) * expect
            assert lrs[name] == pytest.approx(want, rel=1e-9), (step, name)
            assert names[name]["lr"] == lrs[name]
    assert lr_at(10, 1.0, cfg, total) == pytest.approx(1.0) and lr_at(110, 1.0, cfg, total) == cfg.min_lr
    assert math.isclose(TrainConfig().optim.warmup_steps, 5000) and TrainConfig().optim.backbone_lr == 1e-5


def test_overfit_on_one_trace_regenerates_its_captions(demos):
    demo, trace = load_traces(demos.with_name("traces.jsonl"), demos, ids=["demo_0"])[0]
    frames = demo.frames()
    from ivlr_gym.model.config import preset
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    torch.manual_seed(0)
    captions = [s.caption for s in trace.stages]
    model = IVLRModel(preset("tiny", max_stages=5, flow_steps=4), build_word_tokenizer([demo.instruction, *captions]))
    sample = TraceSample(demo.instruction, frames[0], captions, [s.keyframe for s in trace.stages])
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(250):
        loss = model.compute_losses([sample], generator=gen)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
    model.eval()
    generated, _ = model.generate_trace(demo.instruction, frames[0], generator=torch.Generator().manual_seed(0))
    assert [s.caption for s in generated.stages] == captions


def test_bad_input_is_named(demos, tmp_path):
    lines = demos.with_name("traces.jsonl").read_text().splitlines()
    short = tmp_path / "short.jsonl"
    short.write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DataError, match=r"no trace for demo\(s\) \['demo_2'\]"):
        load_episodes(config(demos, tmp_path, **{"data.traces": str(short)}).data)
    with pytest.raises(ValueError, match="unknown field 'optim.learning_rate'"):
        apply_overrides(TrainConfig(), ["optim.learning_rate=1"])

    @dataclass
    class NaNAtStep3(LossWeights):
        calls = 0

        def total(self, losses):
            NaNAtStep3.calls += 1
            t = losses["text"] + losses["flow"] + losses["action"]
            return t * float("nan") if NaNAtStep3.calls == 4 else t

    cfg = config(demos, tmp_path / "nan", max_steps=10, save_every=2)
    cfg.loss = NaNAtStep3()
    with pytest.raises(TrainingError, match=r"non-finite loss at step 3 .* on samples \['demo_\d@"):
        train(cfg, progress=False)
    assert ckpt.last_checkpoint(tmp_path / "nan").name == "000002"  # the last good one is kept


def test_image_conventions_convert_both_ways():
    frames = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    assert np.array_equal(convert_frames(frames, "raw", "upright"), frames[:, ::-1])
    assert np.array_equal(convert_frames(frames, "raw", "openvla"), frames[:, ::-1, ::-1])
    assert np.array_equal(convert_frames(frames, "openvla", "upright"), frames[:, :, ::-1])
    for a in ("raw", "upright", "openvla"):
        for b in ("raw", "upright", "openvla"):
            assert np.array_equal(convert_frames(convert_frames(frames, a, b), b, a), frames)


def test_two_process_ddp_on_the_cpu_and_resume_on_one(demos, tmp_path):
    """The multi-process path (torchrun → accelerate's gloo DDP on a CPU-only machine): both
    ranks train, rank 0 writes; a run resumed with another world size warns and continues."""
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "ddp"
    overrides = [
        f"out_dir={out}", f"data.demos={demos}", "data.codec_fit_steps=30", "data.codec_fit_frames=300",
        "max_steps=3", "save_every=3", "log_every=1", "batch_size=2",
        "model.overrides.observation_keys=[image, wrist_image]",
    ]  # fmt: skip
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node", "2", "-m", "ivlr_gym.cli", "train", "--no-progress"]
    subprocess.run(cmd + [a for o in overrides for a in ("--set", o)], check=True, timeout=600)
    state = ckpt.read_state(ckpt.last_checkpoint(out))
    assert state["world_size"] == 2 and state["step"] == 3
    assert (ckpt.last_checkpoint(out) / ckpt.STATE_DIR / "random_states_1.pkl").is_file()
    assert [r["step"] for r in metrics(out)] == [1, 2, 3]  # only rank 0 logs
    cfg = apply_overrides(TrainConfig(), overrides + ["max_steps=4"])
    with pytest.warns(UserWarning, match="world size 1"):
        assert train(cfg, resume=True, progress=False).step == 4


def test_showo2_architecture_trains_through_the_loop(demos, tmp_path):
    """The Show-o2 parts (dual-path image embedding, sequence flow head) at small widths train
    through the same loop, data path and checkpoints as the tiny preset's."""
    showo2 = {
        "image_embedder": "dual_path", "flow_head_type": "sequence",
        "semantic": {"width": 32, "layers": 1, "heads": 2, "intermediate": 64, "positions": 16},
        "sequence_head": {"hidden": 64, "layers": 2, "heads": 4, "kv_heads": 2, "head_dim": 16, "intermediate": 128},
    }  # fmt: skip
    cfg = config(
        demos,
        tmp_path / "run",
        max_steps=3,
        **{f"model.overrides.{k}": v for k, v in showo2.items()},
        **{"data.reasoning_fraction": 1.0},
    )
    result = train(cfg, progress=False)
    assert result.step == 3
    logged = metrics(tmp_path / "run")
    assert len(logged) == 3 and all(np.isfinite(m["flow"]) and m["flow"] > 0 for m in logged)
    trained = IVLRModel.from_pretrained(ckpt.last_checkpoint(tmp_path / "run") / ckpt.MODEL_DIR)
    assert trained.config.flow_head_type == "sequence" and trained.image_embedder is not None


def test_held_out_demos_stay_out_of_training_and_get_validation_losses(demos, tmp_path):
    out = tmp_path / "val"
    cfg = config(demos, out, max_steps=20, save_every=10, **{"data.val_demos_per_task": 1})
    train(cfg, progress=False)
    episodes = sorted(load_episodes(cfg.data), key=lambda e: e.demo_id)
    setup = json.loads((out / "setup.json").read_text())
    assert setup["held_out"] == [episodes[-1].demo_id] and setup["episodes"] == 2
    trained = IVLRModel.from_pretrained(ckpt.last_checkpoint(out) / ckpt.MODEL_DIR)
    kept = np.concatenate([e.actions for e in episodes[:-1]])
    np.testing.assert_allclose(trained.action_head.mean.numpy(), kept.mean(0), atol=1e-5)  # stats without it
    val = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
    assert [v["step"] for v in val] == [10, 20]
    assert all(math.isfinite(v["action"]) and v["action"] > 0 for v in val)
    with pytest.raises(DataError, match="val_demos_per_task=3 leaves no training demo"):
        train(config(demos, tmp_path / "none", **{"data.val_demos_per_task": 3}), progress=False)
