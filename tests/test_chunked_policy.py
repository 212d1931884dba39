"""ChunkedPolicy's two ways of executing chunks: open loop from a queue, and ACT's temporal ensembling."""

from pathlib import Path

import numpy as np
import pytest

from ivlr_gym.evaluation.runner import policy_settings
from policies import IVLRPolicy
from policies.base import ChunkedPolicy

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "libero_long_task0"


class CountingPolicy(ChunkedPolicy):
    """Chunk n (0, 1, ...) predicts 10·n + j for its step j, in every action entry."""

    def __init__(self, k: int = 3, **kwargs) -> None:
        super().__init__(**kwargs)
        self.k, self.calls = k, 0

    def predict_chunk(self, obs):
        n, self.calls = self.calls, self.calls + 1
        return np.repeat((10.0 * n + np.arange(self.k))[:, None], 7, axis=1)


def test_open_loop_queue_decodes_every_chunk_size_steps():
    policy = CountingPolicy(chunk_size=2)
    got = [policy.act({})[0] for _ in range(4)]
    assert got == [0, 1, 10, 11] and policy.calls == 2
    assert policy.needs_images()  # the queue is empty: the next act decodes


def test_temporal_ensemble_averages_the_live_chunks_oldest_first():
    m = 0.5
    policy = CountingPolicy(k=3, temporal_ensemble=m)
    got = [policy.act({})[0] for _ in range(4)]
    w = np.exp(-m * np.arange(3))
    # step t sees chunk t-i's row i for each live chunk (at most k = 3), weighted oldest first
    expected = [
        0.0,
        (w[0] * 1 + w[1] * 10) / w[:2].sum(),
        (w[0] * 2 + w[1] * 11 + w[2] * 20) / w.sum(),
        (w[0] * 12 + w[1] * 21 + w[2] * 30) / w.sum(),
    ]
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert policy.calls == 4 and policy.needs_images()
    policy.reset()
    assert policy.act({})[0] == 40.0  # nothing of the last episode is averaged in


def test_temporal_ensemble_resets_per_vector_slot():
    policy = CountingPolicy(k=3, temporal_ensemble=0.0)
    obs = {"state": np.zeros((2, 8), np.float32)}
    policy.predict(obs, episode_start=np.array([True, True]))  # chunks 0 (slot 0) and 1 (slot 1)
    actions, _ = policy.predict(obs, episode_start=np.array([False, True]))  # chunks 2 and 3
    np.testing.assert_allclose(actions[:, 0], [(1 + 20) / 2, 30])  # slot 1 restarted alone


@pytest.mark.parametrize("bad", [-0.1, True, "0.01"])
def test_temporal_ensemble_refuses_bad_weights(bad):
    with pytest.raises(ValueError, match="temporal_ensemble"):
        CountingPolicy(temporal_ensemble=bad)


def test_ivlr_policy_ensembles_and_records_it():
    policy = IVLRPolicy.from_pretrained(SHIPPED / "no_trace", temporal_ensemble=0.01)
    assert policy_settings(policy) == {"temporal_ensemble": 0.01}
    with pytest.raises(ValueError, match="leave n_action_steps unset"):
        IVLRPolicy.from_pretrained(SHIPPED / "no_trace", temporal_ensemble=0.01, n_action_steps=4)


def test_ivlr_policy_keeps_a_two_way_gripper_two_way_when_ensembling(monkeypatch):
    model = IVLRPolicy.from_pretrained(SHIPPED / "no_trace").model
    monkeypatch.setattr(model.config, "binary_action_dims", (6,))
    policy = IVLRPolicy(model, temporal_ensemble=0.0)
    chunks = iter([np.full((8, 7), -1.0), np.full((8, 7), 1.0), np.full((8, 7), 1.0)])
    monkeypatch.setattr(policy, "predict_chunk", lambda obs, slot=0: next(chunks))
    got = [policy.act({}) for _ in range(3)]
    assert [a[6] for a in got] == [-1.0, -1.0, 1.0]  # means -1, 0, 1/3: > 0 gives +1, as the decoder
    assert [a[0] for a in got] == pytest.approx([-1.0, 0.0, 1 / 3])  # the other entries stay means
