"""Stress wrappers on real ManiSkill episodes: each does exactly what it says, per-episode
seeded, and an evaluation with a stress never resumes into a folder of another one."""

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym
from ivlr_gym.contract import decode_text
from ivlr_gym.model.tokenizer import MASK_TOKEN
from ivlr_gym.trace import Stage, Trace
from wrappers import EEPerturbation, ForeignTrace, StaleTrace, StressSpec, TraceMask, find_trace_wrapper

pytestmark = pytest.mark.maniskill

HOLD = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)


class Plan:
    """Three captioned stages, keyframes from the first frame (what a generator would see)."""

    def generate_trace(self, obs):
        words = ["move the gripper to the cube", "push the cube forward", "stop inside the target region"]
        return Trace([Stage(c, keyframe=np.array(obs["image"])) for c in words], instruction="push")


@pytest.fixture(scope="module")
def env():
    e = gym.make("IVLR-ManiSkill-PushCube-v0", trace_generator=Plan(), image_size=64)
    yield e
    e.close()


def test_ee_perturbation_moves_the_hand_once_at_its_step(env):
    wrapped = EEPerturbation(env, distance=0.02, last_fraction=0.1, seed=3)
    obs, info = wrapped.reset(seed=5)
    report = info["stress"]["ee_perturbation"]
    assert 1 <= report["step"] <= 10 and np.isclose(np.linalg.norm(report["delta"]), 0.02)
    assert report["delta"][2] >= 0  # never into the table
    prev = obs["state"][:3]
    for t in range(1, 13):
        obs, *_, info = wrapped.step(HOLD)
        jump = np.linalg.norm(obs["state"][:3] - prev)
        prev = obs["state"][:3]
        if t == report["step"]:
            achieved = info["stress"]["ee_perturbation"]["achieved"]
            assert info["stress"]["ee_perturbation"]["applied"]
            assert abs(jump - 0.02) < 0.004 and np.allclose(achieved, report["delta"], atol=0.004)
        else:
            assert jump < 0.003, (t, jump)  # holding still
    again = EEPerturbation(env, distance=0.02, last_fraction=0.1, seed=3).reset(seed=5)[1]["stress"]["ee_perturbation"]
    other = EEPerturbation(env, distance=0.02, last_fraction=0.1, seed=3).reset(seed=6)[1]["stress"]["ee_perturbation"]
    assert again == report and other["delta"] != report["delta"]


@pytest.mark.parametrize("mode", ["text", "visual"])
def test_trace_mask_masks_the_exact_fraction_and_keeps_the_stages(env, mode):
    wrapped = TraceMask(env, rate=0.3 if mode == "text" else 0.34, mode=mode, seed=1)
    obs, info = wrapped.reset(seed=2)
    original, masked = info["trace_unmasked"], info["trace"]
    assert len(masked) == len(original) == 3
    assert find_trace_wrapper(wrapped).trace is masked
    seen = Trace.from_obs(obs)
    if mode == "text":
        words = [s.caption.split() for s in original.stages]
        out = [s.caption.split() for s in masked.stages]
        n = sum(map(len, words))
        flags = [m == MASK_TOKEN for stage in out for m in stage]
        assert sum(flags) == round(0.3 * n) == info["stress"]["trace_mask"]["masked_words"]
        for a, b in zip(words, out):  # same length and order; unmasked words unchanged
            assert len(a) == len(b) and all(y in (x, MASK_TOKEN) for x, y in zip(a, b))
        assert [s.caption for s in seen.stages] == [s.caption for s in masked.stages]
        assert all(s.keyframe is not None for s in masked.stages)
    else:
        assert [s.caption for s in masked.stages] == [s.caption for s in original.stages]
        assert sum(s.keyframe is None for s in masked.stages) == 1 == info["stress"]["trace_mask"]["masked_keyframes"]
        assert obs["trace_keyframe_mask"][:3].sum() == 2 and obs["trace_stage_mask"][:3].all()
    obs, *_ = wrapped.step(HOLD)  # later observations carry the masked trace too
    assert [s.caption for s in Trace.from_obs(obs).stages] == [s.caption for s in masked.stages]


def test_masked_words_reach_the_model_as_the_mask_token():
    from ivlr_gym.model.tokenizer import build_word_tokenizer

    tok = build_word_tokenizer(["push the cube forward"])
    ids = tok(f"push {MASK_TOKEN} cube forward")["input_ids"]
    assert tok.convert_tokens_to_ids(MASK_TOKEN) in ids and tok.unk_token_id not in ids


def test_stale_trace_moves_one_object_to_a_free_spot_and_keeps_the_trace(env):
    plain_obs, plain_info = env.reset(seed=4)
    wrapped = StaleTrace(env, seed=0)
    obs, info = wrapped.reset(seed=4)
    report = info["stress"]["stale_trace"]
    assert report["applied"] and report["object"] == "cube"
    assert 0.06 - 1e-4 <= report["shift"] <= 0.12 + 1e-4
    base = env.unwrapped
    now = base.movable_objects()["cube"]
    assert np.allclose(now, report["to"], atol=1e-4) and abs(now[2] - report["from"][2]) < 1e-4
    # free, on the spawn square
    assert np.linalg.norm(now[:2] - obs["state"][:2]) >= 0.05 and np.all(np.abs(now[:2]) <= 0.1)
    # the trace is the one generated from the unmoved scene, the live frame shows the move
    assert [s.caption for s in info["trace"].stages] == [s.caption for s in plain_info["trace"].stages]
    assert np.array_equal(obs["trace_keyframes"], plain_obs["trace_keyframes"])
    assert np.array_equal(obs["state"], plain_obs["state"])
    assert np.abs(obs["image"].astype(int) - plain_obs["image"]).mean() > 0.2
    for _ in range(5):  # it stays where it was put
        wrapped.step(HOLD)
    assert np.linalg.norm(base.movable_objects()["cube"] - now) < 0.003


def test_stress_runs_through_evaluate_and_never_resumes_another_run(tmp_path):
    from policies import RandomPolicy

    class Planner(RandomPolicy):
        def generate_trace(self, obs):
            return Plan().generate_trace(obs)

    out = tmp_path / "masked"
    spec = "trace_mask:rate=0.3,mode=visual"
    result = ivlr_gym.evaluate(Planner(), "IVLR-ManiSkill-PushCube-v0", episodes=1, out_dir=out, stress=spec,
                               env_kwargs={"image_size": 32}, progress=False)  # fmt: skip
    (record,) = result.records
    assert record.extra["stress"]["trace_mask"]["masked_keyframes"] == 1
    for other in (None, "trace_mask:rate=0.5,mode=visual", "trace_mask:rate=0.3,mode=text"):
        with pytest.raises(ValueError, match="stress"):
            ivlr_gym.evaluate(Planner(), "IVLR-ManiSkill-PushCube-v0", episodes=1, out_dir=out, stress=other,
                              env_kwargs={"image_size": 32}, progress=False)  # fmt: skip
    assert StressSpec.parse(spec).describe() == {"kind": "trace_mask", "rate": 0.3, "mode": "visual", "seed": 0}
    with pytest.raises(ValueError, match="unknown stress"):
        StressSpec.parse("jitter:rate=1")


@pytest.mark.libero
def test_stale_trace_on_libero_moves_a_movable_object_clear_of_the_rest():
    env = gym.make("IVLR-LiberoLong-v0", task_id=0, trace_generator=Plan(), image_size=64)
    try:
        options = {"task_id": 0, "episode": 0}
        plain_obs, _ = env.reset(seed=0, options=options)
        obs, info = StaleTrace(env, seed=0).reset(seed=0, options=options)
        report = info["stress"]["stale_trace"]
        layout = env.unwrapped.object_layout()
        now = layout.movable[report["object"]]
        assert report["applied"] and np.allclose(now, report["to"], atol=1e-4)
        others = [p for n, p in {**layout.movable, **layout.obstacles}.items() if n != report["object"]]
        assert min(np.linalg.norm(now[:2] - p[:2]) for p in others) >= 0.05
        assert np.array_equal(obs["trace_keyframes"], plain_obs["trace_keyframes"])
        assert np.abs(obs["image"].astype(int) - plain_obs["image"]).mean() > 0.2
    finally:
        env.close()


def test_trace_mask_stages_at_rate_one_leaves_the_empty_trace(env):
    obs, info = TraceMask(env, rate=1.0, mode="stages", seed=0).reset(seed=2)
    assert len(info["trace"]) == 0 and len(info["trace_unmasked"]) == 3
    assert info["stress"]["trace_mask"]["masked_stages"] == 3
    assert not obs["trace_stage_mask"].any() and not obs["trace_keyframe_mask"].any()
    one = TraceMask(env, rate=0.34, mode="stages", seed=0).reset(seed=2)[1]["trace"]
    kept = [s.caption for s in one.stages]
    assert len(kept) == 2 and kept == [c for c in [s.caption for s in Plan().generate_trace(obs).stages] if c in kept]


def test_foreign_trace_needs_another_trial_on_a_one_task_suite(env):
    with pytest.raises(ValueError, match="episode_offset"):
        ForeignTrace(env).reset(seed=2)
    with pytest.raises(ValueError, match="own trace"):
        ForeignTrace(env, task_offset=0, episode_offset=0)


class InstructionPlan:
    """One stage whose caption is the instruction the generator was shown."""

    def generate_trace(self, obs):
        text = decode_text(obs["instruction"])
        return Trace([Stage(text, keyframe=np.array(obs["image"]))], instruction=text)


@pytest.mark.libero
def test_foreign_trace_gives_each_episode_another_tasks_trace_on_its_own_start(tmp_path):
    """LIBERO-Long: the trace comes from task t + 1's first observation (its instruction, its
    scene), the episode itself starts exactly where a plain reset puts it, and the control runs
    through evaluate with its source in every record."""
    env = gym.make("IVLR-LiberoLong-v0", trace_generator=InstructionPlan(), image_size=32)
    try:
        base = env.unwrapped
        for task in (0, 9):
            options = {"task_id": task, "episode": 1}
            plain, _ = env.reset(seed=4, options=options)
            obs, info = ForeignTrace(env).reset(seed=4, options=options)
            report = info["stress"]["foreign_trace"]
            assert report["task_id"] == (task + 1) % 10 and report["episode"] == 1
            assert info["trace"].instruction == report["instruction"] != base.instruction == report["own_instruction"]
            assert info["trace_own"].instruction == base.instruction
            assert decode_text(obs["instruction"]) == base.instruction  # the policy still reads its own task
            assert base.episode.task_id == task
            np.testing.assert_array_equal(obs["state"], plain["state"])  # back at its own start
            np.testing.assert_array_equal(obs["image"], plain["image"])
            np.testing.assert_array_equal(base.observe()["state"], plain["state"])
    finally:
        env.close()

    from policies import RandomPolicy

    class Planner(RandomPolicy):
        def generate_trace(self, obs):
            return InstructionPlan().generate_trace(obs)

    result = ivlr_gym.evaluate(Planner(), "IVLR-LiberoLong-v0", episodes=1, tasks=[3], out_dir=tmp_path,
                               stress="foreign_trace", env_kwargs={"image_size": 32}, progress=False)  # fmt: skip
    (record,) = result.records
    source = record.extra["stress"]["foreign_trace"]
    assert source["task_id"] == 4 and source["instruction"] != source["own_instruction"]
