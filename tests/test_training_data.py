"""Training data from an original LIBERO HDF5 file: frames rendered by the real simulator in
MuJoCo's raw bottom-up rows, stored the way LIBERO's dataset script stores them, must reach the
model as the frames the env gives at evaluation (upright by default, or OpenVLA's 180°)."""

import json

import h5py
import numpy as np
import pytest
import torch

from ivlr_gym.model.config import preset
from ivlr_gym.model.ivlr import IVLRModel
from ivlr_gym.model.tokenizer import build_word_tokenizer
from ivlr_gym.training.config import DataConfig
from ivlr_gym.training.data import LatentCache, load_episodes

pytestmark = pytest.mark.libero


def write_original_libero(path, frames, wrist, states, actions, instruction) -> None:
    """The layout of LIBERO's create_dataset.py: no ivlr-gym attributes, OpenGL image rows."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero", "env_kwargs": {}})
        data.attrs["bddl_file_name"] = "libero_10/task0.bddl"
        g = data.create_group("demo_0")
        obs = g.create_group("obs")
        obs.create_dataset("agentview_rgb", data=frames)
        obs.create_dataset("eye_in_hand_rgb", data=wrist)
        obs.create_dataset("ee_states", data=states[:, :6])
        obs.create_dataset("gripper_states", data=states[:, 6:])
        g.create_dataset("actions", data=actions)
        dones = np.zeros(len(actions), np.uint8)
        dones[-1] = 1
        g.create_dataset("dones", data=dones)
        g.attrs["num_samples"] = len(actions)
        data.attrs["num_demos"] = 1
        data.attrs["total"] = len(actions)


def test_original_libero_frames_are_converted_to_the_env_convention(libero_long_env, tmp_path):
    env, base = libero_long_env, libero_long_env.unwrapped
    rng = np.random.default_rng(0)
    raw, upright, wrist_raw, states, actions = [], [], [], [], []
    obs, _ = env.reset(seed=0, options={"task_id": 0, "episode": 0})
    try:
        for _ in range(4):
            base.image_convention = "raw"
            images = base._render()
            raw.append(images["image"])
            wrist_raw.append(images["wrist_image"])
            base.image_convention = "upright"
            upright.append(base._render()["image"])  # what the policy sees at evaluation
            states.append(obs["state"])
            actions.append(rng.uniform(-0.5, 0.5, 7).astype(np.float32))
            obs, *_ = env.step(actions[-1])
    finally:
        base.image_convention = "upright"
    raw, upright = np.stack(raw), np.stack(upright)
    assert not np.array_equal(raw, upright)  # the renderer's rows really are bottom-up
    path = tmp_path / "libero_original.hdf5"
    write_original_libero(path, raw, np.stack(wrist_raw), np.stack(states), np.stack(actions), base.instruction)
    stage = {"stage_id": 0, "caption": "grasp the alphabet soup", "objects": [], "gripper_action": "close",
             "spatial_relation": "", "keyframe_index": 3}  # fmt: skip
    path.with_name("traces.jsonl").write_text(json.dumps({"demo_id": "demo_0", "stages": [stage]}) + "\n")

    torch.manual_seed(0)
    model = IVLRModel(preset("tiny"), build_word_tokenizer([base.instruction, stage["caption"]])).eval()
    for target, expected in (("upright", upright), ("openvla", raw[:, ::-1, ::-1])):
        cfg = DataConfig(demos=str(path), image_convention=target, cache_dir=str(tmp_path / f"cache-{target}"))
        (episode,) = load_episodes(cfg)
        assert episode.convention == "raw" and episode.keyframes == [3]
        np.testing.assert_allclose(episode.states, np.stack(states), atol=1e-6)
        cache = LatentCache.build(model, cfg, [episode], "image", progress=False)
        want = model.encode_images(np.ascontiguousarray(expected)).numpy()
        got = np.stack([cache.frame("demo_0", t) for t in range(4)]).astype(np.float32)
        np.testing.assert_allclose(got, want, atol=2e-2)  # float16 storage
        other = model.encode_images(raw).numpy()
        assert np.abs(got - other).mean() > 10 * np.abs(got - want).mean()  # not the raw rows
