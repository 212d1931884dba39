"""Success rules: ``first`` ends at the first success (LIBERO), ``end`` scores the final step
(SimplerEnv's evaluator, its default here), ``once`` scores any step (ManiSkill's success_once);
every record carries success_once and success_at_end, and the table says which rule scored it."""

import gymnasium as gym
import numpy as np
import pytest

from ivlr_gym.envs.simpler import SimplerWidowXEnv
from ivlr_gym.evaluation import EvalConfig, evaluate
from ivlr_gym.evaluation.runner import evaluation_identity
from policies import RandomPolicy

from conftest import FakeSuiteEnv


def run(rule: str | None, **kw):
    env = FakeSuiteEnv(success_at=4, max_episode_steps=10, success_until=7, tasks=1, success_rule=rule, **kw)
    return env, evaluate(RandomPolicy(0), env, episodes=2, progress=False).records


def test_first_success_ends_the_episode():
    _, recs = run(None)
    assert all(
        r.success and r.length == 4 and r.success_once and r.success_at_end and r.success_rule == "first" for r in recs
    )


def test_end_rule_runs_the_budget_and_scores_the_last_step():
    """Succeeds on steps 4–6, undone at 7: a success at first-success scoring, a failure at the end."""
    _, recs = run("end")
    assert all(r.length == 10 and not r.success and r.success_once and not r.success_at_end for r in recs)


def test_once_rule_runs_the_budget_and_scores_any_step():
    _, recs = run("once")
    assert all(r.length == 10 and r.success and r.success_once and not r.success_at_end for r in recs)


def test_table_names_the_rule_and_bad_rule_is_refused():
    env = FakeSuiteEnv(success_at=4, max_episode_steps=10, tasks=1, success_rule="end")
    res = evaluate(RandomPolicy(0), env, episodes=1, progress=False)
    table = res.table()
    assert "Success rule: `end` (the whole budget runs and the final step is scored)" in table
    assert "| Once (%) | At end (%) |" in table and res.to_dict()["success_rule"] == "end"
    with pytest.raises(ValueError, match=r"success_rule='sometimes'; choose one of \('first', 'end', 'once'\)"):
        FakeSuiteEnv(success_rule="sometimes")


def test_suites_default_to_their_official_rules():
    from ivlr_gym.envs.libero import LiberoEnv
    from ivlr_gym.envs.maniskill import ManiSkillEnv

    assert SimplerWidowXEnv.default_success_rule == "end"  # SimplerEnv's evaluator: the final step
    assert ManiSkillEnv.default_success_rule == "once"  # ManiSkill's: terminations ignored, success_once
    assert LiberoEnv.default_success_rule == "first"  # OpenVLA's/openpi's loops stop at success


@pytest.mark.maniskill
def test_real_pushcube_expert_under_each_rule(tmp_path):
    """The expert solves PushCube in ≈ 70 of its 100 steps: ``first`` stops there, ``once`` runs
    all 100 and still counts it, and a rule other than ``first`` is part of the evaluation identity."""
    from policies.maniskill_expert import ManiSkillExpert

    lengths = {}
    for rule in ("first", "once"):
        env = gym.make("IVLR-ManiSkill-PushCube-v0", wrist=False, success_rule=rule)
        (rec,) = evaluate(ManiSkillExpert(), env, episodes=1, progress=False).records
        lengths[rule] = rec.length
        assert rec.success and rec.success_once and rec.success_rule == rule
        ident = evaluation_identity(env, "IVLR-ManiSkill-PushCube-v0", ManiSkillExpert(), EvalConfig())
        assert ident.get("success_rule") == (None if rule == "first" else rule)
        env.close()
    assert lengths["first"] < 100 == lengths["once"]
    assert np.isfinite(lengths["first"])
