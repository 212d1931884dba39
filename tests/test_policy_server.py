"""``evaluate(..., workers=N, policy_server=True)``: one policy in the evaluating process answers
the env workers' trace and chunk requests; the records are those of workers holding their own
copy, decode for decode, and what cannot be served is refused up front."""

import gymnasium as gym
import pytest

import ivlr_gym
from policies import ManiSkillExpert, RandomPolicy

from policy_helpers import DigestPolicy, RaisesPolicy

pytestmark = pytest.mark.maniskill
ENV = "IVLR-ManiSkill-PickCube-v0"
FAST = {"wrist": False, "step_budget": 12}
STABLE = ("task_id", "episode", "seed", "success", "length", "grasp", "error")


def _rows(result):
    return sorted((*(getattr(r, k) for k in STABLE), r.extra.get("digest")) for r in result.records)


def test_served_records_equal_those_of_workers_with_their_own_policy():
    """Every trace caption, decoded frame and chunk of every episode hashes the same whether the
    policy runs in each worker or is served to two workers from this process."""
    opts = dict(episodes=4, progress=False, env_kwargs=FAST, seed=2)
    own = ivlr_gym.evaluate(DigestPolicy(), ENV, workers=2, **opts)
    served = ivlr_gym.evaluate(DigestPolicy(), ENV, workers=2, policy_server=True, **opts)
    assert len(served.records) == 4 and all(r.extra["digest"] for r in served.records)
    assert _rows(served) == _rows(own)
    assert len({r.extra["digest"] for r in served.records}) == 4  # the episodes differ
    # the env made with the policy as its trace generator: the workers' envs get the stand-in there
    policy = DigestPolicy()
    env = gym.make(ENV, trace_generator=policy, **FAST)
    opts.pop("env_kwargs")
    assert _rows(ivlr_gym.evaluate(policy, env, workers=2, policy_server=True, **opts)) == _rows(own)


def test_a_failing_request_fails_its_episode_and_what_cannot_be_served_is_refused(tmp_path):
    result = ivlr_gym.evaluate(RaisesPolicy(), ENV, episodes=2, workers=2, policy_server=True, on_error="record",
                               progress=False, env_kwargs=FAST)  # fmt: skip
    assert [r.length for r in result.records] == [0, 0]
    assert all("policy server failed on a chunk request: RuntimeError: policy bug" in r.error for r in result.records)
    with pytest.raises(ValueError, match="binds to the env it acts in"):
        ivlr_gym.evaluate(ManiSkillExpert(), ENV, episodes=1, workers=2, policy_server=True, progress=False,
                          env_kwargs=FAST)  # fmt: skip
    ensembled = RandomPolicy(chunk_size=4)
    ensembled.temporal_ensemble = 0.01
    with pytest.raises(ValueError, match="temporal_ensemble"):
        ivlr_gym.evaluate(ensembled, ENV, episodes=1, workers=2, policy_server=True, progress=False, env_kwargs=FAST)
    with pytest.raises(ValueError, match="policy_server .* backend='local'"):
        ivlr_gym.evaluate(RandomPolicy(), ENV, episodes=1, backend="ray", policy_server=True, progress=False)
