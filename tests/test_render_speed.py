"""The ManiSkill adapter's render (wrist camera drawn without its own housing, no depth
read-back) gives frames bit-identical to ManiSkill's own ``_get_obs_sensor_data``, at every step
of an episode, and rendering never changes an episode: the same seed and actions give the same
states with images on every step as with none."""

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym  # noqa: F401
from ivlr_gym.envs.maniskill import to_numpy


@pytest.fixture(scope="module")
def env():
    e = gym.make("IVLR-ManiSkill-PushCube-v0", image_size=64)
    yield e
    e.close()


def _reference_frames(base) -> dict[str, np.ndarray]:
    data = base.backend._get_obs_sensor_data()  # ManiSkill's own path, as the adapter used before
    return {
        key: np.ascontiguousarray(to_numpy(data[cam]["rgb"]), dtype=np.uint8) for key, cam in base.camera_keys.items()
    }


def test_frames_bit_identical_to_maniskill_sensor_path(env):
    base = env.unwrapped
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    for t in range(6):
        ref = _reference_frames(base)
        new = base._render()
        again = _reference_frames(base)  # the housing is visible again for everyone else
        for key in ("image", "wrist_image"):
            assert new[key].shape == (64, 64, 3) and new[key].dtype == np.uint8
            assert np.array_equal(new[key], ref[key]), (t, key, np.abs(new[key].astype(int) - ref[key]).max())
            assert np.array_equal(again[key], ref[key])
        assert np.array_equal(obs["image"], ref["image"]) and np.array_equal(obs["wrist_image"], ref["wrist_image"])
        obs, *_ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
    assert base._wrist_housing(), "the wrist camera's housing should be visible outside its own draw"


def test_rendering_does_not_change_the_episode(env):
    base = env.unwrapped
    actions = np.random.default_rng(1).uniform(-1, 1, (8, 7)).astype(np.float32)

    def states(images: bool) -> list[np.ndarray]:
        obs, _ = env.reset(seed=5)
        out = [obs["state"]]
        for a in actions:
            base.request_images(images)
            obs, *_ = env.step(a)
            out.append(obs["state"])
        return out

    with_images, without = states(True), states(False)
    assert all(np.array_equal(a, b) for a, b in zip(with_images, without))
