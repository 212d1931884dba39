"""TraceWrapper: spaces, fixed shapes, obs round trip, generator errors (fake env: wrapper
logic only), plus the same hook on a real ManiSkill env through gym.make."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ivlr_gym
from ivlr_gym import Stage, Trace, TraceGeneratorError
from wrappers import TraceWrapper, find_trace_wrapper

from conftest import FakeSuiteEnv, ListTraceGenerator


def test_spaces_and_fixed_shapes(fake_env):
    env = TraceWrapper(fake_env, ListTraceGenerator(3), max_stages=5, keyframe_size=8)
    space = env.observation_space
    assert space["trace_text"].shape == (5, 128)
    assert space["trace_keyframes"].shape == (5, 8, 8, 3)
    obs, info = env.reset(seed=0)
    assert space.contains(obs)
    assert obs["trace_stage_mask"].tolist() == [1, 1, 1, 0, 0]
    assert isinstance(info["trace"], Trace) and info["trace_seconds"] >= 0
    obs2, *_ = env.step(np.zeros(7))
    assert space.contains(obs2)
    np.testing.assert_array_equal(obs["trace_keyframes"], obs2["trace_keyframes"])


def test_generator_called_once_per_reset_and_trace_round_trips(fake_env):
    gen = ListTraceGenerator(2)
    env = TraceWrapper(fake_env, gen, max_stages=4, keyframe_size=(16, 16))
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.zeros(7))
    assert gen.calls == 1
    back = Trace.from_obs(obs)
    assert [s.caption for s in back.stages] == [s.caption for s in info["trace"].stages]
    np.testing.assert_array_equal(back.stages[0].keyframe, info["trace"].stages[0].keyframe)
    env.reset(seed=1)
    assert gen.calls == 2


def test_each_step_hands_out_fresh_arrays(fake_env):
    env = TraceWrapper(fake_env, ListTraceGenerator(1), max_stages=2, keyframe_size=4)
    obs, _ = env.reset(seed=0)
    obs["trace_keyframes"][:] = 7  # a caller writing into obs must not change the cache
    obs2, *_ = env.step(np.zeros(7))
    assert obs2["trace_keyframes"].max() != 7 or obs2["trace_keyframes"].min() != 7
    assert not np.shares_memory(obs["trace_text"], obs2["trace_text"])


def test_too_many_stages_are_counted(fake_env):
    env = TraceWrapper(fake_env, ListTraceGenerator(6), max_stages=4, keyframe_size=4)
    _, info = env.reset(seed=0)
    assert info["trace_dropped_stages"] == 2


def test_generator_that_raises_is_named(fake_env):
    def broken_planner(obs):
        raise RuntimeError("out of memory")

    env = TraceWrapper(fake_env, broken_planner)
    with pytest.raises(TraceGeneratorError, match="broken_planner raised RuntimeError: out of memory"):
        env.reset(seed=0)


def test_generator_returning_non_trace_is_named(fake_env):
    env = TraceWrapper(fake_env, lambda obs: ["grasp", "lift"])
    with pytest.raises(TraceGeneratorError, match="returned list, expected ivlr_gym.Trace"):
        env.reset(seed=0)


def test_generator_returning_malformed_trace_is_named(fake_env):
    class BadKeyframes:
        def generate_trace(self, obs):
            trace = Trace([Stage("grasp")])
            trace.stages[0].keyframe = np.zeros((4, 4, 3), np.float32)  # bypasses Stage checks
            return trace

    env = TraceWrapper(fake_env, BadKeyframes())
    with pytest.raises(TraceGeneratorError, match="BadKeyframes returned a malformed trace"):
        env.reset(seed=0)


def test_wrapping_twice_and_bad_generator_rejected(fake_env):
    env = TraceWrapper(fake_env, ListTraceGenerator())
    with pytest.raises(ValueError, match="wrapped twice"):
        TraceWrapper(env, ListTraceGenerator())
    with pytest.raises(TypeError, match="neither callable"):
        TraceWrapper(FakeSuiteEnv(), object())


def test_set_trace_replaces_cache(fake_env):
    env = TraceWrapper(fake_env, ListTraceGenerator(1), max_stages=3, keyframe_size=4)
    env.reset(seed=0)
    env.set_trace(Trace([Stage("a"), Stage("b")]))
    obs, *_ = env.step(np.zeros(7))
    assert [s.caption for s in Trace.from_obs(obs).stages] == ["a", "b"]


@pytest.mark.maniskill
def test_gym_make_with_generator_on_real_env():
    gen = ListTraceGenerator(2)
    env = gym.make("IVLR-ManiSkill-PickCube-v0", trace_generator=gen, max_stages=4, keyframe_size=32, wrist=False)
    try:
        assert find_trace_wrapper(env) is not None
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["trace_keyframes"].shape == (4, 32, 32, 3)
        assert ivlr_gym.decode_text(obs["instruction"]) == info["trace"].instruction
        check_env(find_trace_wrapper(env), skip_render_check=True)
    finally:
        env.close()


def test_evaluate_attaches_the_policys_generator(fake_env):
    from policies import RandomPolicy

    class PlanningPolicy(RandomPolicy):
        uses_images = True

        def __init__(self):
            super().__init__(0, chunk_size=3)
            self.generator = ListTraceGenerator(2)
            self.seen_stage_masks = []

        def generate_trace(self, obs):
            return self.generator.generate_trace(obs)

        def predict_chunk(self, obs):
            self.seen_stage_masks.append(obs["trace_stage_mask"].tolist())
            return super().predict_chunk(obs)

    policy = PlanningPolicy()
    result = ivlr_gym.evaluate(policy, fake_env, episodes=2, tasks=[0], progress=False)
    assert policy.generator.calls == 2
    assert all(r.trace_seconds is not None and r.success and r.length == 5 for r in result.records)
    assert policy.seen_stage_masks[0][:3] == [1, 1, 0]
    # render on demand: with chunks of 3, images were rendered at reset and after steps 3 only
    assert fake_env.renders == 2 * 2


def test_trace_options_follow_what_the_generator_declares():
    from ivlr_gym.registration import trace_options

    class Declares(ListTraceGenerator):
        keyframe_size, max_stages = (48, 48), 6

    assert trace_options(Declares(), None, None) == {"max_stages": 6, "keyframe_size": (48, 48)}
    assert trace_options(Declares(), 6, 48) == {"max_stages": 6, "keyframe_size": (48, 48)}
    assert trace_options(ListTraceGenerator(), None, 32) == {"keyframe_size": 32}
    match = "keyframe_size=64 contradicts the trace generator's own keyframe_size=\\(48, 48\\)"
    with pytest.raises(ValueError, match=match):
        trace_options(Declares(), None, 64)
    with pytest.raises(ValueError, match="max_stages=8 contradicts"):
        trace_options(Declares(), 8, None)
