"""Oracle-trace evaluation (the scripted expert's pseudo-trace of the same episode) and trace
fidelity (a generated trace scored against it)."""

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym
from ivlr_gym.evaluation import EpisodeRecord, EvalConfig, EvalResult
from ivlr_gym.evaluation.fidelity import caption_words, episode_specificity, score_trace
from ivlr_gym.trace import Stage, Trace

ROOT = Path(__file__).resolve().parents[1]
ENV, CKPT = "IVLR-ManiSkill-PushCube-v0", ROOT / "checkpoints" / "pushcube" / "full"


# ---- fidelity (pure) ----------------------------------------------------------------------
def _trace(n: int = 3, seed: int = 0) -> Trace:
    rng = np.random.default_rng(seed)
    captions = ["move the gripper to the cube", "push the cube to the target region", "lift the red cube"]
    return Trace([Stage(captions[i], rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)) for i in range(n)])


def _flat(images: np.ndarray) -> np.ndarray:
    return images.reshape(len(images), -1).astype(np.float64) / 255.0


def test_a_trace_scored_against_itself_is_perfect():
    t = _trace()
    f = score_trace(t, t, encode=_flat)
    assert f.caption_accuracy == 1.0 and f.self_stages == f.oracle_stages == 3
    assert f.keyframes_compared == 3 and math.isinf(f.keyframe_psnr) and f.keyframe_pixel_mae == 0.0
    assert f.keyframe_latent_mse == 0.0
    assert all(math.isinf(s.psnr) and s.pixel_mse == 0.0 and s.latent_mse == 0.0 for s in f.stages)


def test_a_shuffled_or_shorter_trace_scores_worse():
    t = _trace()
    shuffled = Trace(list(reversed(t.stages)))
    f = score_trace(shuffled, t, encode=_flat)
    assert f.caption_accuracy < 1.0
    assert math.isfinite(f.keyframe_psnr) and f.keyframe_pixel_mae > 0 and f.keyframe_latent_mse > 0
    assert math.isinf(f.stages[1].psnr)  # the middle stage stays in place
    short = score_trace(Trace(t.stages[:1]), t)
    words = [len(caption_words(s.caption)) for s in t.stages]
    assert short.caption_accuracy == pytest.approx(words[0] / sum(words))  # missing stages count as wrong
    assert short.keyframes_compared == 1 and short.stages[2].psnr is None and short.keyframe_latent_mse is None


def test_episode_specificity_tells_episode_keyframes_from_an_average_one():
    oracles = [_trace(2, seed) for seed in range(4)]
    exact = episode_specificity(oracles, oracles, encode=_flat)  # a planner that draws each episode
    assert exact.own_latent_mse == 0.0 and math.isinf(exact.own_psnr)
    assert exact.others_latent_mse == pytest.approx(exact.spread_latent_mse) and exact.spread_latent_mse > 0
    mean_image = [np.mean([t.stages[i].keyframe for t in oracles], axis=0).astype(np.uint8) for i in range(2)]
    average = [Trace([Stage(s.caption, mean_image[i]) for i, s in enumerate(t.stages)]) for t in oracles]
    blind = episode_specificity(average, oracles, encode=_flat)  # the same keyframes for every episode
    assert blind.own_latent_mse == pytest.approx(blind.others_latent_mse)  # exactly, for one shared image
    assert blind.own_latent_mse > 0 and "Episode specificity over 4 episodes" in blind.sentence()
    with pytest.raises(ValueError, match="two or more"):
        episode_specificity(oracles[:1], oracles[:1])


def test_fidelity_table_and_oracle_row_name():
    t = _trace()
    fid = score_trace(Trace(t.stages[:2]), t).to_dict()
    recs = [
        EpisodeRecord(ENV, "ManiSkill-PushCube", 0, "PushCube", e, e, success=bool(e), length=10,
                      trace_source="oracle", oracle_expert_success=e == 0, fidelity=fid)
        for e in range(2)
    ]  # fmt: skip
    table = EvalResult(recs, "IVLR-full").table()
    assert "| IVLR-full (oracle trace) |" in table and "Trace fidelity" in table
    (row,) = [line for line in table.splitlines() if line.startswith("| IVLR-full (oracle trace) | 2 |")]
    assert row.startswith("| IVLR-full (oracle trace) | 2 | 2.00 | 3.00 |")  # episodes, self stages, oracle stages
    assert row.endswith("| 50.0 |")  # the expert solved one of the two episodes it traced


def test_bad_trace_source_and_a_suite_without_expert_are_refused():
    from conftest import FakeSuiteEnv
    from policy_helpers import CountingPolicy

    with pytest.raises(ValueError, match="Did you mean 'oracle'"):
        EvalConfig(trace_source="orcale")
    with pytest.raises(ValueError, match="needs a scripted expert.*trace_source='self'"):
        ivlr_gym.evaluate(CountingPolicy(), FakeSuiteEnv(), episodes=1, trace_source="oracle", progress=False)


# ---- a real PushCube episode ----------------------------------------------------------------
@pytest.mark.maniskill
def test_oracle_trace_is_the_experts_rollout_of_the_same_episode(tmp_path):
    from ivlr_gym.data.annotate.captioners import make_captioner
    from ivlr_gym.data.annotate.pseudotrace import trace_from_line, trace_line
    from ivlr_gym.data.collect.collect import rollout
    from policies import IVLRPolicy
    from policies.maniskill_expert import ManiSkillExpert

    class Recording(IVLRPolicy):
        """Keeps the trace it found in obs at its first action: the one it acted on."""

        def act(self, obs):
            if self.seen is None:
                self.seen = Trace.from_obs(obs)
            return super().act(obs)

        def reset(self, seed=None):
            self.seen = None
            super().reset(seed=seed)

    policy = Recording.from_pretrained(CKPT)
    env = gym.make(ENV, image_size=64, success_rule="first")
    try:
        # a self-trace folder must not resume as an oracle-trace evaluation
        ivlr_gym.evaluate(policy, env, episodes=1, out_dir=tmp_path / "self", progress=False)
        with pytest.raises(ValueError, match="trace_source"):
            ivlr_gym.evaluate(policy, env, episodes=1, out_dir=tmp_path / "self", trace_source="oracle", progress=False)

        out = tmp_path / "oracle"
        result = ivlr_gym.evaluate(
            policy, env, episodes=1, out_dir=out, trace_source="oracle", storyboard=True, progress=False
        )
        (rec,) = result.records
        assert rec.error is None and rec.trace_source == "oracle"
        assert "IVLR-full (oracle trace)" in result.table()

        # the expert on its own, on that seed, through the collectors' rollout and `traces build`'s code
        expert = ManiSkillExpert()
        expert.bind(env)
        try:
            demo, ok = rollout(env, expert, rec.seed)
        finally:
            expert.close()
        demo.env_id = ENV
        want = trace_from_line(trace_line(demo, make_captioner(None)), demo)
    finally:
        env.close()
    assert rec.oracle_expert_success == ok
    seen = policy.seen
    assert len(want) >= 1 and [s.caption for s in seen.stages] == [s.caption for s in want.stages]
    for got, ref in zip(seen.stages, want.stages):
        assert got.keyframe.shape == (64, 64, 3) and np.array_equal(got.keyframe, ref.keyframe)
    fid = rec.fidelity  # its own trace, generated from o_0 and scored, never acted on
    assert fid["oracle_stages"] == len(want) and fid["self_stages"] >= 0
    assert 0.0 <= fid["caption_accuracy"] <= 1.0
    if fid["keyframes_compared"]:
        assert fid["keyframe_latent_mse"] is not None and fid["keyframe_psnr"] > 0
    assert (out / rec.storyboard).is_file()


@pytest.mark.maniskill
def test_traces_score_reports_each_episode_and_the_episode_specificity(tmp_path):
    """`ivlr-gym traces score` on two real episodes: one fidelity row per episode, then the
    own-episode against other-episode keyframe error, also in the JSON."""
    import json

    from ivlr_gym.cli import main

    out = tmp_path / "scores.json"
    args = ["traces", "score", "--checkpoint", str(CKPT), "--env-kwarg", "image_size=64", "--episodes", "2"]
    assert main([*args, "--no-progress", "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert [e["episode"] for e in saved["episodes"]] == [0, 1]
    spec = saved["specificity"]
    assert spec["episodes"] == 2 and spec["own_latent_mse"] > 0 and spec["spread_latent_mse"] > 0
