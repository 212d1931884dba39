"""evaluate(): protocol accounting, resumable JSONL, shards/merge, workers, render requests."""

import json

import gymnasium as gym
import pytest

import ivlr_gym
from ivlr_gym.envs.base import episode_seed
from ivlr_gym.evaluation import EvalConfig, EvalResult, EvaluationError, merge_results, read_records

from policy_helpers import CountingPolicy, CrashOnEpisode, HangsOnEpisode, ImageChecker, RaisesPolicy

pytestmark = pytest.mark.maniskill
ENV = "IVLR-ManiSkill-PickCube-v0"
FAST = {"wrist": False, "step_budget": 12}


@pytest.fixture(scope="module")
def pick_env():
    env = gym.make(ENV, **FAST)
    yield env
    env.close()


def test_records_seeds_and_table(pick_env, tmp_path):
    result = ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=3, out_dir=tmp_path, progress=False, seed=4)
    assert [r.episode for r in result.records] == [0, 1, 2]
    assert [r.seed for r in result.records] == [episode_seed(4, 0, e) for e in range(3)]
    assert all(r.length == 12 and not r.success and r.grasp is not None for r in result.records)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["env_id"] == ENV
    table = result.table()
    assert "| CountingPolicy | 0.0 |" in table and "Success rule: `once`" in table  # ManiSkill's protocol
    assert (
        "| ManiSkill-PickCube | 0: PickCube | 3 | 0.0 | 0.0 | 0.0 | 0.0 | 12.0 |" in table
    )  # success, once, at end, grasp
    assert json.loads(result.to_json())["suites"]["ManiSkill-PickCube"]["episodes"] == 3
    import torch  # outcomes of a torch policy can depend on it (float sums): every record says it

    assert all(r.extra["torch_threads"] == torch.get_num_threads() for r in result.records)


def test_resume_runs_only_missing_episodes(pick_env, tmp_path):
    first = CountingPolicy()
    ivlr_gym.evaluate(first, pick_env, episodes=2, out_dir=tmp_path, progress=False)
    with open(tmp_path / "episodes.jsonl", "a") as fh:
        fh.write('{"env_id": "IVLR-Man')  # a torn line from a crash mid-write
    second = CountingPolicy()
    with pytest.warns(UserWarning, match="unreadable episode record"):
        result = ivlr_gym.evaluate(second, pick_env, episodes=4, out_dir=tmp_path, progress=False)
    assert first.resets == 2 and second.resets == 2
    assert sorted(r.episode for r in result.records) == [0, 1, 2, 3]


def test_out_dir_of_other_evaluation_is_refused(pick_env, tmp_path):
    ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=1, out_dir=tmp_path, progress=False, seed=0)
    with pytest.raises(ValueError, match="another evaluation"):
        ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=1, out_dir=tmp_path, progress=False, seed=1)


def test_rerun_reproduces_table(pick_env):
    a = ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=2, progress=False)
    b = ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=2, progress=False)
    assert [(r.seed, r.success, r.length) for r in a.records] == [(r.seed, r.success, r.length) for r in b.records]


def test_shards_merge_to_the_full_run(pick_env, tmp_path):
    for i in range(2):
        ivlr_gym.evaluate(
            CountingPolicy(), pick_env, episodes=3, out_dir=tmp_path / f"s{i}", shard=f"{i}/2", progress=False
        )
    assert [r.episode for r in read_records(tmp_path / "s0")] == [0, 2]
    merged = merge_results([tmp_path / "s0", tmp_path / "s1"], tmp_path / "all")
    assert sorted(r.episode for r in merged.records) == [0, 1, 2]
    assert len(EvalResult.load(tmp_path / "all").records) == 3
    with pytest.raises(ValueError, match="i/n"):
        ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=1, shard="2", progress=False)
    ivlr_gym.evaluate(
        CountingPolicy(), pick_env, episodes=3, out_dir=tmp_path / "s9", shard="1/2", seed=5, progress=False
    )
    with pytest.raises(ValueError, match=r"different evaluations \(seed: 0 vs 5\)"):
        merge_results([tmp_path / "s0", tmp_path / "s9"])


def test_another_trace_generator_is_another_evaluation(tmp_path):
    """Objects among the make kwargs (a trace generator) count in the evaluation identity."""
    from conftest import ListTraceGenerator

    class OtherGenerator(ListTraceGenerator):
        pass

    kwargs = dict(FAST, step_budget=2)
    with gym.make(ENV, trace_generator=ListTraceGenerator(1), **kwargs) as env:
        ivlr_gym.evaluate(CountingPolicy(), env, episodes=1, out_dir=tmp_path, progress=False)
        ivlr_gym.evaluate(CountingPolicy(), env, episodes=1, out_dir=tmp_path, progress=False)  # same: resumes
    with gym.make(ENV, trace_generator=OtherGenerator(1), **kwargs) as env:
        with pytest.raises(ValueError, match="trace_generator.*OtherGenerator"):
            ivlr_gym.evaluate(CountingPolicy(), env, episodes=1, out_dir=tmp_path, progress=False)


def test_policy_exception_raises_or_is_recorded(pick_env, tmp_path):
    with pytest.raises(RuntimeError, match="policy bug"):
        ivlr_gym.evaluate(RaisesPolicy(), pick_env, episodes=1, progress=False)
    result = ivlr_gym.evaluate(RaisesPolicy(), pick_env, episodes=2, progress=False, on_error="record")
    assert all(not r.success and "policy bug" in r.error for r in result.records)


def test_images_rendered_only_on_decode_steps(pick_env):
    policy = ImageChecker()
    ivlr_gym.evaluate(policy, pick_env, episodes=1, progress=False)
    assert len(policy.saw) == 3 and all(policy.saw)  # 12 steps / chunks of 4, each saw a fresh image


def test_worker_crash_is_a_failed_episode_not_a_lost_run(tmp_path):
    crash_seed = episode_seed(0, 0, 1)
    result = ivlr_gym.evaluate(
        CrashOnEpisode(crash_seed), ENV, episodes=4, workers=2, out_dir=tmp_path, progress=False, env_kwargs=FAST
    )
    by_episode = {r.episode: r for r in result.records}
    assert sorted(by_episode) == [0, 1, 2, 3]
    assert "worker process died (exit code 3)" in by_episode[1].error
    assert all(by_episode[e].error is None and by_episode[e].length == 12 for e in (0, 2, 3))
    assert len(read_records(tmp_path)) == 4


def test_a_worker_dying_right_after_its_report_costs_no_episode(tmp_path, monkeypatch):
    """Its report counts, and the next episode goes to a fresh worker instead of the dead one."""
    from ivlr_gym.evaluation.runner import DIE_AFTER_REPORT_ENV

    monkeypatch.setenv(DIE_AFTER_REPORT_ENV, "0")
    result = ivlr_gym.evaluate(
        CountingPolicy(), ENV, episodes=4, workers=2, out_dir=tmp_path, progress=False, env_kwargs=FAST
    )
    assert sorted(r.episode for r in result.records) == [0, 1, 2, 3]
    assert all(r.error is None and r.length == 12 for r in result.records), [r.error for r in result.records]
    assert len(read_records(tmp_path)) == 4


def test_a_hung_episode_times_out_and_the_run_goes_on(tmp_path):
    result = ivlr_gym.evaluate(HangsOnEpisode(episode_seed(0, 0, 1)), ENV, episodes=3, out_dir=tmp_path,
                               episode_timeout=45, progress=False, env_kwargs=FAST)  # fmt: skip
    by_episode = {r.episode: r for r in result.records}
    assert sorted(by_episode) == [0, 1, 2]
    assert "episode timed out after 45 s (worker killed)" in by_episode[1].error
    assert by_episode[0].error is None and by_episode[2].error is None and by_episode[2].length == 12


def test_worker_exception_raises_with_traceback():
    with pytest.raises(EvaluationError, match="policy bug"):
        ivlr_gym.evaluate(RaisesPolicy(), ENV, episodes=2, workers=2, progress=False, env_kwargs=FAST)


def test_video_and_storyboard_files(tmp_path):
    from conftest import ListTraceGenerator

    env = gym.make(ENV, trace_generator=ListTraceGenerator(2), **FAST)
    try:
        result = ivlr_gym.evaluate(
            CountingPolicy(), env, episodes=1, out_dir=tmp_path, video=True, storyboard=True, progress=False
        )
    finally:
        env.close()
    rec = result.records[0]
    assert (tmp_path / rec.video).stat().st_size > 1000
    assert (tmp_path / rec.storyboard).exists() and rec.trace_seconds is not None


def test_cli_eval_prints_table(tmp_path, capsys):
    from ivlr_gym.cli import main

    args = [
        "eval",
        "--env",
        ENV,
        "--policy",
        "random",
        "--episodes",
        "1",
        "--no-progress",
        "--out",
        str(tmp_path),
        "--env-kwarg",
        "wrist=false",
        "--env-kwarg",
        "step_budget=5",
    ]
    assert main(args) == 0
    assert "| ManiSkill-PickCube | 0: PickCube | 1 | 0.0 |" in capsys.readouterr().out


def test_failed_episodes_are_rerun_on_resume(pick_env, tmp_path):
    from policy_helpers import FlakyPolicy

    ivlr_gym.evaluate(FlakyPolicy(True), pick_env, episodes=2, out_dir=tmp_path, progress=False, on_error="record")
    again = FlakyPolicy(False)
    result = ivlr_gym.evaluate(again, pick_env, episodes=2, out_dir=tmp_path, progress=False)
    assert again.resets == 2 and all(r.error is None for r in result.records)
    merged = merge_results([tmp_path])
    assert len(merged.records) == 2 and all(r.error is None for r in merged.records)


def test_worker_that_cannot_build_the_env_stops_the_run():
    from wrappers import TraceWrapper

    from conftest import ListTraceGenerator

    env = TraceWrapper(gym.make(ENV, **FAST), ListTraceGenerator())  # a spec gymnasium cannot rebuild
    with pytest.raises(EvaluationError, match="could not build the env"):
        ivlr_gym.evaluate(CountingPolicy(), env, episodes=2, workers=2, progress=False)
    env.close()


def test_out_dir_of_another_env_configuration_is_refused(tmp_path):
    env_a = gym.make(ENV, wrist=False, step_budget=5)
    ivlr_gym.evaluate(CountingPolicy(), env_a, episodes=1, out_dir=tmp_path, progress=False)
    env_a.close()
    env_b = gym.make(ENV, wrist=False, step_budget=6)
    with pytest.raises(ValueError, match="env_kwargs"):
        ivlr_gym.evaluate(CountingPolicy(), env_b, episodes=1, out_dir=tmp_path, progress=False)
    env_b.close()


# ---- EvalConfig: the same options as keywords or as one object --------------------------------
OLD_CONFIG_JSON = (
    '{\n  "env_id": "IVLR-ManiSkill-PickCube-v0",\n  "env_kwargs": {\n    "wrist": false,\n'
    '    "step_budget": 12\n  },\n  "policy": "CountingPolicy",\n  "checkpoint": null,\n  "seed": 4,\n'
    '  "stress": [\n    {\n      "kind": "ee_perturbation",\n      "distance": 0.03,\n      "first_step": 1,\n'
    '      "last_fraction": 0.5,\n      "horizontal": false,\n      "seed": 0\n    }\n  ]\n}'
)
"""``config.json`` exactly as evaluate() wrote it before EvalConfig existed (same run as below)."""


def test_a_folder_written_before_eval_config_still_resumes(tmp_path):
    pick_env = gym.make(ENV, **FAST)
    pick_env.unwrapped.success_rule = "first"  # ManiSkill's rule when that folder was written
    (tmp_path / "config.json").write_text(OLD_CONFIG_JSON)
    cfg = EvalConfig(episodes=1, seed=4, out_dir=tmp_path, progress=False)
    result = ivlr_gym.evaluate(CountingPolicy(), pick_env, config=cfg, stress="ee_perturbation:distance=0.03")
    assert len(result.records) == 1 and "ee_perturbation" in result.records[0].extra["stress"]
    assert (tmp_path / "config.json").read_text() == OLD_CONFIG_JSON
    again = CountingPolicy()  # keywords, no config: the same evaluation, so it resumes
    ivlr_gym.evaluate(again, pick_env, episodes=1, seed=4, out_dir=tmp_path, progress=False,
                      stress=["ee_perturbation:distance=0.03"])  # fmt: skip
    assert again.resets == 0
    pick_env.close()


def test_keywords_beside_a_config_override_its_fields(pick_env):
    cfg = EvalConfig(episodes=3, seed=1, progress=False)
    result = ivlr_gym.evaluate(CountingPolicy(), pick_env, config=cfg, episodes=1, seed=2)
    assert [r.seed for r in result.records] == [episode_seed(2, 0, 0)]
    assert cfg.episodes == 3  # the caller's config is left as it was


def test_config_normalises_and_names_the_bad_field():
    cfg = EvalConfig(tasks=range(2), shard="1/3", out_dir=None, stress="trace_mask:rate=0.3")
    assert cfg.tasks == (0, 1) and cfg.shard == (1, 3) and cfg.stress[0].describe()["rate"] == 0.3
    assert EvalConfig.build(cfg) is cfg and EvalConfig.build(cfg, seed=5).shard == (1, 3)
    bad = [
        (dict(on_error="ignore"), ValueError, "on_error must be 'raise' or 'record'"),
        (dict(episode_timeout=0), ValueError, "episode_timeout must be > 0"),
        (dict(shard="2"), ValueError, "i/n"),
        (dict(shard=(2, 2)), ValueError, "need 0 <= i < n"),
        (dict(workers=0), ValueError, "workers must be >= 1"),
        (dict(episodes=0), ValueError, "episodes must be >= 1"),
        (dict(tasks=3), TypeError, "tasks must be a list of task ids"),
        (dict(seed="0"), TypeError, "seed must be an int"),
        (dict(stress=[{"kind": "trace_mask"}]), TypeError, "neither a stress spec"),
        (dict(stress="wobble"), ValueError, "unknown stress 'wobble'"),
    ]
    for options, error, message in bad:
        with pytest.raises(error, match=message):
            EvalConfig(**options)
    with pytest.raises(TypeError, match="unknown evaluate\\(\\) option 'episdoes'. Did you mean 'episodes'"):
        EvalConfig.build(episdoes=3)
    with pytest.raises(TypeError, match="config must be an EvalConfig"):
        EvalConfig.build({"episodes": 3})


def test_env_kwargs_beside_an_env_object_is_an_error(pick_env):
    with pytest.raises(ValueError, match="env_kwargs .* only apply when env is an id"):
        ivlr_gym.evaluate(CountingPolicy(), pick_env, episodes=1, progress=False, env_kwargs={"wrist": True})
