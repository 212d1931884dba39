"""The privileged ManiSkill expert reaches success through evaluate(): proof that success
accounting works end to end on the real simulator."""

import pytest

import ivlr_gym
from ivlr_gym.evaluation import read_records
from policies import ManiSkillExpert

from policy_helpers import CountingPolicy

pytestmark = pytest.mark.maniskill


class CountingExpert(ManiSkillExpert):
    def __init__(self):
        super().__init__()
        self.episodes = 0

    def reset(self, seed=None):
        super().reset(seed)
        self.episodes += 1


def test_expert_stacks_cubes_through_evaluate_and_resumes(stackcube_env, tmp_path):
    expert = CountingExpert()
    result = ivlr_gym.evaluate(expert, stackcube_env, episodes=3, out_dir=tmp_path, progress=False)
    assert expert.episodes == 3
    assert result.success_rate == 1.0, result.table()
    budget = stackcube_env.unwrapped.max_episode_steps  # ManiSkill's rule: every episode runs it
    assert all(r.grasp and r.length == budget and r.success_rule == "once" for r in result.records)
    assert all(r.success_at_end for r in result.records), result.table()  # the stack still stands at the end
    # the result file resumes: a longer run only plays the missing episode
    again = CountingExpert()
    result = ivlr_gym.evaluate(again, stackcube_env, episodes=4, out_dir=tmp_path, progress=False)
    assert again.episodes == 1 and len(read_records(tmp_path)) == 4
    assert sorted(r.episode for r in result.records) == [0, 1, 2, 3]
    expert.close()
    again.close()


def test_random_policy_does_not_succeed_where_expert_does(stackcube_env):
    result = ivlr_gym.evaluate(CountingPolicy(), stackcube_env, episodes=2, progress=False)
    assert result.success_rate == 0.0


def test_expert_refuses_other_suites(fake_env):
    with pytest.raises(ValueError, match="ManiSkill"):
        ManiSkillExpert().bind(fake_env)
