"""The ManiSkill adapter's render (wrist camera drawn without its own housing, no depth
read-back) gives frames bit-identical to ManiSkill's own ``_get_obs_sensor_data``, at every step
of an episode, with ``low_poly_housing=False``; with the decimated housing (the default) only a
few third-person pixels differ. Rendering never changes an episode: the same seed and actions
give the same states with images on every step as with none."""

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym  # noqa: F401
from ivlr_gym.envs.maniskill import to_numpy
from ivlr_gym.evaluation import EvalConfig
from ivlr_gym.evaluation.runner import evaluation_identity
from policies import RandomPolicy


@pytest.fixture(scope="module")
def env():
    e = gym.make("IVLR-ManiSkill-PushCube-v0", image_size=64, low_poly_housing=False)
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


def test_low_poly_housing_changes_a_few_third_person_pixels_only(env):
    """The decimated housing (≈ 3 % of its triangles) moves a handful of the third-person
    camera's edge pixels; the wrist frame stays bit-identical, and the copy stays invisible to
    ManiSkill's own sensor path."""
    base = env.unwrapped
    rng = np.random.default_rng(2)
    env.reset(seed=4)
    base.low_poly_housing = True
    try:
        for t in range(5):
            ref = _reference_frames(base)
            new = base._render()
            assert np.array_equal(new["wrist_image"], ref["wrist_image"]), t
            changed = int((new["image"] != ref["image"]).any(-1).sum())
            assert changed <= 0.01 * 64 * 64, (t, changed)
            assert all(np.array_equal(a, ref[k]) for k, a in _reference_frames(base).items())
            env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        (copy,) = base._low_poly_housing()
        ((housing, _),) = base._wrist_housing()
        count = lambda body: sum(len(p.triangles) for s in body.render_shapes for p in s.parts)  # noqa: E731
        assert copy.visibility == 0.0 and count(copy) < 0.05 * count(housing)
        on = evaluation_identity(env, "IVLR-ManiSkill-PushCube-v0", RandomPolicy(), EvalConfig())
        base.low_poly_housing = False
        off = evaluation_identity(env, "IVLR-ManiSkill-PushCube-v0", RandomPolicy(), EvalConfig())
        assert on.get("low_poly_housing") is True and "low_poly_housing" not in off  # never resumes into exact frames
    finally:
        base.low_poly_housing = False
