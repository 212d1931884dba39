"""Demo HDF5 I/O: LIBERO/robomimic round trip, resumable append, ManiSkill3 files, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from ivlr_gym.data.io.demo import Demo, DemoFormatError, demo_ids, merge_demos, read_demos, write_demos
from ivlr_gym.data.io.formats import FORMATS, format_of

INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"


def make_demo(i: int, t: int = 12, size: int = 16) -> Demo:
    rng = np.random.default_rng(i)
    dones = np.zeros(t, np.uint8)
    dones[-1] = 1
    return Demo(
        demo_id=f"demo_{i}",
        actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
        obs={
            "agentview_rgb": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
            "eye_in_hand_rgb": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
            "ee_states": rng.normal(size=(t, 6)),
            "gripper_states": rng.normal(size=(t, 2)),
            "joint_states": rng.normal(size=(t, 7)),
        },
        instruction=INSTRUCTION,
        env_id="IVLR-LiberoLong-v0",
        success=bool(i % 2 == 0),
        states=rng.normal(size=(t, 20)),
        rewards=dones.astype(np.float64),
        dones=dones,
        privileged={"object_poses/alphabet_soup_1": rng.normal(size=(t, 7))},
        extras={"robot_states": rng.normal(size=(t, 9))},
        metadata={"seed": i, "source_policy": "scripted"},
    )


def assert_same(a: Demo, b: Demo) -> None:
    assert (a.demo_id, a.instruction, a.env_id, a.success) == (b.demo_id, b.instruction, b.env_id, b.success)
    for name in ("actions", "states", "rewards", "dones"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    for name in ("obs", "privileged", "extras"):
        x, y = getattr(a, name), getattr(b, name)
        assert sorted(x) == sorted(y), name
        for key in x:
            assert x[key].dtype == y[key].dtype and np.array_equal(x[key], y[key]), (name, key)
    user = lambda d: {k: v for k, v in d.metadata.items() if k not in ("source", "hdf5_attrs")}  # noqa: E731
    assert user(a) == user(b)


def h5_tree(path) -> dict:
    """Every attr and dataset of a file, for equality checks."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            out[name + "@attrs"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()].tolist()

        f.visititems(visit)
        out["/@attrs"] = dict(f.attrs)
    return out


def test_libero_round_trip(tmp_path):
    demos = [make_demo(i) for i in range(3)]
    path = tmp_path / "task_demo.hdf5"
    assert write_demos(path, demos) == ["demo_0", "demo_1", "demo_2"]
    back = read_demos(path)
    assert len(back) == 3
    for a, b in zip(demos, back):
        assert_same(a, b)
    with h5py.File(path, "r") as f:  # what LIBERO/robomimic tools read
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == INSTRUCTION
        assert json.loads(data.attrs["env_args"])["env_name"] == "IVLR-LiberoLong-v0"
        assert data.attrs["num_demos"] == 3 and data.attrs["total"] == 36
        assert data["demo_1"].attrs["num_samples"] == 12
        assert data["demo_1/obs/agentview_rgb"].shape == (12, 16, 16, 3)
        assert data["demo_1/privileged/object_poses/alphabet_soup_1"].shape == (12, 7)
    # read -> write reproduces every attr and array
    path2 = tmp_path / "copy.hdf5"
    write_demos(path2, back)
    assert h5_tree(path) == h5_tree(path2)


def test_original_libero_file_loads_and_keeps_attrs(tmp_path):
    """A file laid out as LIBERO's create_dataset.py writes it (no ivlr_* attrs)."""
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    t = 10
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": "turn on the stove",
            }
        )
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation", "env_kwargs": {}}
        )
        data.attrs["bddl_file_name"] = "libero/bddl_files/libero_90/KITCHEN_SCENE3_turn_on_the_stove.bddl"
        for k in (0, 1):
            g = data.create_group(f"demo_{k}")
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=np.full((t, 8, 8, 3), k, np.uint8))
            obs.create_dataset("eye_in_hand_rgb", data=np.zeros((t, 8, 8, 3), np.uint8))
            for key, dim in (
                ("gripper_states", 2),
                ("joint_states", 7),
                ("ee_states", 6),
                ("ee_pos", 3),
                ("ee_ori", 3),
            ):
                obs.create_dataset(key, data=np.ones((t, dim)))
            g.create_dataset("actions", data=np.zeros((t, 7)))
            g.create_dataset("states", data=np.zeros((t, 45)))
            g.create_dataset("robot_states", data=np.zeros((t, 9)))
            dones = np.zeros(t, np.uint8)
            dones[-1] = 1
            g.create_dataset("rewards", data=dones)
            g.create_dataset("dones", data=dones)
            g.attrs["num_samples"] = t
            g.attrs["model_file"] = "<mujoco/>"
            g.attrs["init_state"] = np.arange(45.0)
        data.attrs["num_demos"] = 2
        data.attrs["total"] = 2 * t
    demos = read_demos(path)
    assert [d.demo_id for d in demos] == ["demo_0", "demo_1"] == demo_ids(path)
    d = demos[1]
    assert d.instruction == "turn on the stove" and d.success
    assert d.env_id == "Libero_Kitchen_Tabletop_Manipulation"
    assert d.frames().shape == (t, 8, 8, 3) and d.frames()[0, 0, 0, 0] == 1
    assert sorted(d.extras) == ["robot_states"] and d.states.shape == (t, 45)
    out = tmp_path / "rewritten.hdf5"
    write_demos(out, demos)
    before, after = h5_tree(path), h5_tree(out)
    for name, value in before.items():  # everything LIBERO wrote survives unchanged
        if name.endswith("@attrs"):
            assert {k: v for k, v in after[name].items() if k in value} == value, name
        else:
            assert after[name] == value, name
    assert read_demos(path, keys=["ee_pos"])[0].obs.keys() == {"ee_pos"}


def test_append_is_resumable(tmp_path):
    path = tmp_path / "demos.hdf5"
    assert write_demos(path, [make_demo(i) for i in range(3)]) == ["demo_0", "demo_1", "demo_2"]
    with h5py.File(path, "a") as f:  # a crash mid-demo leaves a partial group behind
        f["data"].create_group("_partial_demo_3").create_dataset("actions", data=np.zeros((2, 7)))
    assert write_demos(path, [make_demo(i) for i in range(1, 5)]) == ["demo_3", "demo_4"]
    assert demo_ids(path) == [f"demo_{i}" for i in range(5)]
    with h5py.File(path, "r") as f:
        assert "_partial_demo_3" not in f["data"]
        assert f["data"].attrs["num_demos"] == 5 and f["data"].attrs["total"] == 60
    assert write_demos(path, [make_demo(0)]) == []
    assert write_demos(path, [make_demo(7)], append=False) == ["demo_7"]
    assert demo_ids(path) == ["demo_7"]


def test_merge_prefixes_shared_ids_keeps_arrays_and_resumes(tmp_path):
    a, b = tmp_path / "seed1.hdf5", tmp_path / "seed3.hdf5"
    write_demos(a, [make_demo(i) for i in range(2)])
    other = [make_demo(i + 10) for i in range(3)]
    for k, demo in enumerate(other):
        demo.demo_id = f"demo_{k}"  # the same ids as the first file, other episodes
    write_demos(b, other)
    out = tmp_path / "merged.hdf5"
    ids = ["seed1.demo_0", "seed1.demo_1", "seed3.demo_0", "seed3.demo_1", "seed3.demo_2"]
    assert merge_demos([a, b], out) == ids and demo_ids(out) == ids
    back = read_demos(out, ids=["seed3.demo_1"])[0]
    assert back.metadata["merged_from"] == str(b) and back.metadata["seed"] == 11
    back.demo_id = "demo_1"
    del back.metadata["merged_from"]
    assert_same(other[1], back)
    assert merge_demos([a, b], out) == []  # a re-run resumes: nothing twice
    assert demo_ids(out) == ids
    disjoint = tmp_path / "more.hdf5"
    write_demos(disjoint, [make_demo(5)])
    assert merge_demos([a, disjoint], tmp_path / "m2.hdf5") == ["demo_0", "demo_1", "demo_5"]  # no clash: ids kept


def test_merge_refuses_mixed_envs_and_self(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    write_demos(a, [make_demo(0)])
    pick = make_demo(1)
    pick.env_id = "IVLR-ManiSkill-StackCube-v0"
    write_demos(b, [pick])
    with pytest.raises(DemoFormatError, match="different envs"):
        merge_demos([a, b], tmp_path / "out.hdf5")
    assert not (tmp_path / "out.hdf5").exists()  # refused before anything was written
    with pytest.raises(DemoFormatError, match="one of the inputs"):
        merge_demos([a, b], a)
    with pytest.raises(DemoFormatError, match="at least two"):
        merge_demos([a], tmp_path / "out.hdf5")
    sub = tmp_path / "sub"
    write_demos(sub / "a.hdf5", [make_demo(0)])
    with pytest.raises(DemoFormatError, match="rename the files"):
        merge_demos([a, sub / "a.hdf5"], tmp_path / "out.hdf5")


def test_non_robomimic_ids_get_demo_k_groups(tmp_path):
    path = tmp_path / "demos.hdf5"
    a, b = make_demo(0), make_demo(1)
    a.demo_id, b.demo_id = "StackCube-v1/seed=3", "StackCube-v1/seed=4"
    write_demos(path, [a, b, a])
    with h5py.File(path, "r") as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]
    assert demo_ids(path) == ["StackCube-v1/seed=3", "StackCube-v1/seed=4"]
    (back,) = read_demos(path, ids=["StackCube-v1/seed=4"])
    assert_same(b, back)


def write_maniskill(path, t: int = 6, episodes: int = 2, json_file: bool = True) -> None:
    """A file in the layout of mani_skill.utils.wrappers.RecordEpisode (obs_mode="rgb")."""
    rng = np.random.default_rng(0)
    eps = []
    with h5py.File(path, "w") as f:
        for k in range(episodes):
            g = f.create_group(f"traj_{k}")
            g.create_dataset("obs/agent/qpos", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
            g.create_dataset("obs/agent/qvel", data=rng.normal(size=(t + 1, 9)).astype(np.float32))
            g.create_dataset("obs/extra/tcp_pose", data=rng.normal(size=(t + 1, 7)).astype(np.float32))
            g.create_dataset(
                "obs/sensor_data/base_camera/rgb",
                data=rng.integers(0, 256, (t + 1, 8, 8, 3), dtype=np.uint8),
                compression="gzip",
            )
            g.create_dataset("obs/sensor_param/base_camera/intrinsic_cv", data=np.ones((t + 1, 3, 3), np.float32))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (t, 7)).astype(np.float32))
            g.create_dataset("terminated", data=np.arange(t) == t - 1)
            g.create_dataset("truncated", data=np.zeros(t, bool))
            g.create_dataset("success", data=np.arange(t) >= t - 2)
            g.create_dataset("env_states/actors/cubeA", data=np.ones((t + 1, 13), np.float32))
            g.create_dataset("env_states/articulations/panda", data=np.ones((t + 1, 31), np.float32))
            g.create_dataset("rewards", data=np.zeros(t, np.float32))
            eps.append(
                dict(
                    episode_id=k,
                    episode_seed=k,
                    control_mode="pd_ee_delta_pose",
                    elapsed_steps=t,
                    reset_kwargs={"seed": k},
                    success=True,
                )
            )
    if json_file:
        meta = dict(
            env_info=dict(
                env_id="StackCube-v1",
                max_episode_steps=200,
                env_kwargs=dict(obs_mode="rgb", control_mode="pd_ee_delta_pose"),
            ),
            commit_info={},
            episodes=eps,
            source_type="motionplanning",
        )
        path.with_suffix(".json").write_text(json.dumps(meta))


def test_maniskill_file_reads_into_demos(tmp_path):
    path = tmp_path / "trajectory.rgb.pd_ee_delta_pose.h5"
    write_maniskill(path)
    assert demo_ids(path) == ["traj_0", "traj_1"]
    demos = read_demos(path)
    d = demos[0]
    assert d.env_id == "StackCube-v1" and d.success and d.num_steps == 6
    assert d.instruction.startswith("pick up the red cube")  # ivlr-gym's StackCube instruction
    assert d.frames().shape == (7, 8, 8, 3)  # T+1: the final observation is the UVD goal
    assert {"agent/qpos", "extra/tcp_pose", "sensor_data/base_camera/rgb"} <= d.obs.keys()
    assert d.privileged["env_states/actors/cubeA"].shape == (7, 13)
    assert d.extras["success"].dtype == bool and d.metadata["maniskill"]["episode"]["episode_seed"] == 0
    cams = read_demos(path, keys=["sensor_data/base_camera"], ids=["traj_1"])
    assert [c.demo_id for c in cams] == ["traj_1"] and list(cams[0].obs) == ["sensor_data/base_camera/rgb"]
    # and they can be stored in the LIBERO layout
    out = tmp_path / "as_libero.hdf5"
    write_demos(out, demos)
    for a, b in zip(demos, read_demos(out)):
        assert_same(a, b)


def test_errors_name_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.hdf5"):
        read_demos(tmp_path / "nope.hdf5")
    (tmp_path / "text.hdf5").write_text("hello")
    with pytest.raises(DemoFormatError, match="text.hdf5"):
        read_demos(tmp_path / "text.hdf5")
    odd = tmp_path / "odd.hdf5"
    with h5py.File(odd, "w") as f:
        f.create_dataset("foo", data=[1])
    with pytest.raises(DemoFormatError, match=r"odd.hdf5.*top-level keys: \['foo'\]"):
        read_demos(odd)
    broken = tmp_path / "broken.hdf5"
    with h5py.File(broken, "w") as f:
        f.create_group("data/demo_0/obs")
    with pytest.raises(DemoFormatError, match=r"broken.hdf5: data/demo_0 has no 'actions'"):
        read_demos(broken)
    good = tmp_path / "good.hdf5"
    write_demos(good, [make_demo(0)])
    with pytest.raises(DemoFormatError, match="no observation 'wrist_rgb'"):
        read_demos(good, keys=["wrist_rgb"])
    with pytest.raises(DemoFormatError, match="no demo"):
        read_demos(good, ids=["demo_9"])
    with h5py.File(good, "a") as f:
        del f["data/demo_0/obs/ee_states"]
        f["data/demo_0/obs/ee_states"] = np.zeros((5, 6))
    with pytest.raises(DemoFormatError, match=r"good.hdf5: data/demo_0.*obs\['ee_states'\] has shape \(5, 6\)"):
        read_demos(good)
    ms = tmp_path / "traj.h5"
    write_maniskill(ms, json_file=False)
    with pytest.raises(FileNotFoundError, match=r"traj.json"):
        read_demos(ms)


def test_one_registry_recognises_every_format(tmp_path):
    libero, maniskill, folder = tmp_path / "demos.hdf5", tmp_path / "traj.h5", tmp_path / "lerobot"
    write_demos(libero, [make_demo(0)])
    write_maniskill(maniskill)
    folder.mkdir()
    assert [format_of(p).name for p in (libero, maniskill, folder)] == ["libero", "maniskill", "lerobot"]
    assert FORMATS["libero"].write is write_demos and FORMATS["maniskill"].write is None
    (tmp_path / "text.hdf5").write_text("hello")
    with pytest.raises(DemoFormatError, match=r"text.hdf5: cannot be opened as HDF5.*Known demo formats: lerobot: "):
        format_of(tmp_path / "text.hdf5")
    with pytest.raises(FileNotFoundError, match="nope.h5 does not exist"):
        format_of(tmp_path / "nope.h5")


def test_demo_validation():
    with pytest.raises(DemoFormatError, match=r"actions must be a numeric \(T, A\)"):
        Demo("d", actions=np.zeros(5))
    with pytest.raises(DemoFormatError, match=r"obs\['agentview_rgb'\] must be uint8"):
        Demo("d", actions=np.zeros((4, 7)), obs={"agentview_rgb": np.zeros((4, 8, 8, 3))})
    with pytest.raises(DemoFormatError, match=r"privileged\['pose'\] has shape \(9, 7\)"):
        Demo("d", actions=np.zeros((4, 7)), privileged={"pose": np.zeros((9, 7))})
    with pytest.raises(DemoFormatError, match="no image observations"):
        Demo("d", actions=np.zeros((4, 7)), obs={"ee_states": np.zeros((4, 6))}).frames()


def test_package_import_is_cheap():
    code = "import sys, ivlr_gym.data; print(sorted({'torch', 'h5py', 'scipy'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
