"""LeRobotDataset folders: our demos written as v3.0 and read back equal the originals (exactly
for tables and PNG frames, within codec tolerance for mp4), v2.1/v2.0 folders built here from
the published layout read with the right conventions, bad folders are named, and traces and
training from a folder equal those from the HDF5 file it came from.

Demos: 2 real PushCube expert episodes (64 px, both cameras) collected once per module."""

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ivlr_gym.data.annotate.pseudotrace import build_traces, default_traces_path, read_trace_lines
from ivlr_gym.data.collect.collect import collect_maniskill
from ivlr_gym.data.io.demo import demo_ids, demo_obs_keys, read_demos
from ivlr_gym.data.io.lerobot import (
    LeRobotFormatError,
    LeRobotMapping,
    convert_gripper,
    read_info,
    read_lerobot,
    write_lerobot,
)
from ivlr_gym.data.io.video import VideoEncoding, VideoError, write_video

pytestmark = pytest.mark.maniskill

ENV = "IVLR-ManiSkill-PushCube-v0"


@pytest.fixture(scope="module")
def h5(tmp_path_factory):
    path = tmp_path_factory.mktemp("lerobot") / "pushcube.hdf5"
    report = collect_maniskill(ENV, 2, path, seed=5, image_size=64, wrist=True, progress=False)
    assert len(report.written) == 2, report.summary()
    return path


@pytest.fixture(scope="module")
def originals(h5):
    return read_demos(h5)


def assert_tables_equal(a, b):
    assert (a.demo_id, a.instruction, a.env_id, a.success) == (b.demo_id, b.instruction, b.env_id, b.success)
    assert a.actions.dtype == b.actions.dtype and np.array_equal(a.actions, b.actions)
    assert set(a.obs) == set(b.obs) and set(a.privileged) == set(b.privileged)
    for k, v in a.obs.items():
        assert v.shape == b.obs[k].shape and v.dtype == b.obs[k].dtype, k
        if v.dtype != np.uint8:
            assert np.array_equal(v, b.obs[k]), k
    for k, v in a.privileged.items():
        assert v.dtype == b.privileged[k].dtype and np.array_equal(v, b.privileged[k]), k
    for name in ("rewards", "dones", "states"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None) and (x is None or np.array_equal(x, y)), name


def test_png_round_trip_is_exact(originals, tmp_path):
    root = write_lerobot(tmp_path / "ds", originals, video=False)
    back = read_lerobot(root)
    assert [d.demo_id for d in back] == [d.demo_id for d in originals] == demo_ids(root)
    for a, b in zip(originals, back):
        assert_tables_equal(a, b)
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            assert np.array_equal(a.obs[k], b.obs[k]), k
        assert b.metadata["image_convention"] == "upright" and b.metadata["fps"] == 20
    assert read_lerobot(root, keys=["ee_states"], ids=[originals[1].demo_id])[0].obs.keys() == {"ee_states"}


def test_video_round_trip_within_codec_tolerance_and_v30_layout(originals, tmp_path):
    root = write_lerobot(tmp_path / "ds", originals, robot_type="panda")
    back = read_lerobot(root)
    for a, b in zip(originals, back):
        assert_tables_equal(a, b)
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            err = a.obs[k].astype(np.float64) - b.obs[k].astype(np.float64)
            psnr = 10 * np.log10(255**2 / np.mean(err**2))
            assert np.abs(err).mean() < 8 and psnr > 24, (k, np.abs(err).mean(), psnr)
    info = json.loads((root / "meta/info.json").read_text())
    lengths = [len(d.obs["agentview_rgb"]) for d in originals]  # T + 1: the final observation is a row
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["total_frames"] == sum(lengths)
    assert info["features"]["observation.images.image"]["dtype"] == "video"
    assert info["features"]["observation.state"]["shape"] == [8] and info["features"]["action"]["shape"] == [7]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == lengths
    assert eps[1]["videos/observation.images.image/from_timestamp"] == pytest.approx(lengths[0] / 20)
    assert eps[1]["dataset_from_index"] == lengths[0] and eps[1]["dataset_to_index"] == sum(lengths)
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.num_rows == sum(lengths) and data.schema.field("action").type == pa.list_(pa.float32(), 7)
    assert data["index"].to_pylist() == list(range(sum(lengths)))
    last = data.slice(lengths[0] - 1, 1).to_pylist()[0]  # the final observation's row holds the pose
    assert last["next.done"] and last["action"][:6] == [0.0] * 6
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    assert np.array(stats["observation.images.image"]["mean"]).shape == (3, 1, 1)
    rows = np.concatenate([np.concatenate([d.actions, np.r_[[0.0] * 6, d.actions[-1, -1:]][None]]) for d in originals])
    assert np.allclose(stats["action"]["mean"], rows.mean(0)) and stats["action"]["count"] == [len(rows)]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"] and json.loads(tasks.schema.metadata[b"pandas"])[
        "index_columns"
    ] == ["task"]


def _v21_folder(root, frames, states, actions, task, features_extra=None, version="v2.1"):
    """A v2.x folder written the way LeRobot 0.1–0.3 wrote them: per-episode parquet + mp4,
    episodes.jsonl, tasks.jsonl; LIBERO feature names of lerobot/libero."""
    n = len(actions)
    info = {
        "codebase_version": version,
        "robot_type": "panda",
        "total_episodes": 1,
        "total_frames": n,
        "total_tasks": 1,
        "total_videos": 1,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": 10,
        "splits": {"train": "0:1"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.images.image": {
                "dtype": "video",
                "shape": [64, 64, 3],
                "names": ["height", "width", "channel"],
            },
            "observation.state": {"dtype": "float32", "shape": [8], "names": None},
            "action": {"dtype": "float32", "shape": [actions.shape[1]], "names": None},
            **{
                k: {"dtype": "int64" if k != "timestamp" else "float32", "shape": [1], "names": None}
                for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")
            },
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes.jsonl").write_text(json.dumps({"episode_index": 0, "tasks": [task], "length": n}) + "\n")
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    table = pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(states.reshape(-1)), 8),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), actions.shape[1]),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / 10),
            "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.zeros(n, np.int64)),
            "index": pa.array(np.arange(n)),
            "task_index": pa.array(np.zeros(n, np.int64)),
        }
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/episode_000000.parquet")
    write_video(
        root / "videos/chunk-000/observation.images.image/episode_000000.mp4",
        frames,
        10,
        VideoEncoding(codec="libx264"),
    )


def test_v21_folder_reads_with_libero_conventions(tmp_path):
    rng = np.random.default_rng(0)
    n = 12
    frames = np.stack([np.full((64, 64, 3), 20 * i, np.uint8) for i in range(n)])  # flat grey ramps survive the codec
    states = rng.normal(size=(n, 8)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 7)).astype(np.float32)
    _v21_folder(tmp_path / "v21", frames, states, actions, "put the bowl on the plate")
    (demo,) = read_lerobot(tmp_path / "v21")
    assert demo.demo_id == "episode_000000" and demo.instruction == "put the bowl on the plate"
    assert np.array_equal(demo.actions, actions) and np.array_equal(demo.obs["ee_states"], states[:, :6])
    assert np.array_equal(demo.obs["gripper_states"], states[:, 6:])
    assert np.abs(demo.obs["agentview_rgb"][:, 32, 32].astype(int) - frames[:, 32, 32].astype(int)).max() <= 2
    assert demo.metadata["image_convention"] == "openvla" and demo.metadata["fps"] == 10
    assert demo.metadata["lerobot_mapping"]["cameras"]["observation.images.image"] == "agentview_rgb"
    assert demo_obs_keys(tmp_path / "v21") == ["agentview_rgb", "ee_states", "gripper_states"]


def test_openpi_v20_folder_with_png_images(tmp_path):
    """physical-intelligence/libero's layout: PNG structs in the parquet, `state`/`actions`."""
    import io

    from PIL import Image

    root = tmp_path / "openpi"
    n = 5
    img = [np.random.default_rng(i).integers(0, 255, (32, 32, 3), dtype=np.uint8) for i in range(n)]
    png = []
    for im in img:
        buf = io.BytesIO()
        Image.fromarray(im).save(buf, format="PNG")
        png.append({"bytes": buf.getvalue(), "path": None})
    info = {
        "codebase_version": "v2.0",
        "fps": 10,
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": {
            "image": {"dtype": "image", "shape": [32, 32, 3]},
            "wrist_image": {"dtype": "image", "shape": [32, 32, 3]},
            "state": {"dtype": "float32", "shape": [8]},
            "actions": {"dtype": "float32", "shape": [7]},
            "task_index": {"dtype": "int64", "shape": [1]},
            "episode_index": {"dtype": "int64", "shape": [1]},
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes.jsonl").write_text(
        json.dumps({"episode_index": 0, "tasks": ["open the drawer"], "length": n}) + "\n"
    )
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "open the drawer"}) + "\n")
    acts = np.tile(np.array([0, 0, 0, 0, 0, 0, 1], np.float32), (n, 1))
    struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    table = pa.table(
        {
            "image": pa.array(png, struct),
            "wrist_image": pa.array(png[::-1], struct),
            "state": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(8 * n, np.float32)), 8),
            "actions": pa.FixedSizeListArray.from_arrays(pa.array(acts.reshape(-1)), 7),
            "task_index": pa.array(np.zeros(n, np.int64)),
            "episode_index": pa.array(np.zeros(n, np.int64)),
        }
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/episode_000000.parquet")
    (demo,) = read_lerobot(root)
    assert np.array_equal(demo.obs["agentview_rgb"], np.stack(img)) and np.array_equal(
        demo.obs["eye_in_hand_rgb"], np.stack(img[::-1])
    )
    assert demo.metadata["lerobot_mapping"]["action"] == "actions" and np.array_equal(demo.actions, acts)
    # the same folder read as if its actions used ManiSkill's sign (+1 opens): converted to the harness's
    mapping = LeRobotMapping(
        cameras={"image": "agentview_rgb"}, action="actions", state="state", gripper="open_positive"
    )
    (flipped,) = read_lerobot(root, mapping=mapping)
    assert np.array_equal(flipped.actions[:, -1], -acts[:, -1]) and set(flipped.obs) == {
        "agentview_rgb",
        "ee_states",
        "gripper_states",
    }


def test_gripper_conventions():
    a = np.array([[0, 0, 0, 0, 0, 0, 1.0], [0, 0, 0, 0, 0, 0, 0.0]], np.float32)
    assert convert_gripper(a, "open_one")[:, -1].tolist() == [-1.0, 1.0]  # 1 = open → −1
    assert convert_gripper(a, "open_positive")[:, -1].tolist() == [-1.0, 0.0]
    assert convert_gripper(a, "close_positive")[:, -1].tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="choose one of"):
        convert_gripper(a, "sideways")


def test_bad_folders_are_named(tmp_path):
    rng = np.random.default_rng(1)
    frames = np.zeros((4, 64, 64, 3), np.uint8)
    _v21_folder(
        tmp_path / "joint",
        frames,
        rng.normal(size=(4, 8)).astype(np.float32),
        rng.normal(size=(4, 14)).astype(np.float32),
        "bimanual",
    )
    with pytest.raises(
        LeRobotFormatError, match=r"action feature 'action' has shape \[14\].*observation.images.image video"
    ):
        read_lerobot(tmp_path / "joint")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="meta/info.json does not exist"):
        read_lerobot(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="is not a LeRobotDataset folder.*give an HDF5 demo file"):
        read_demos(tmp_path / "empty")
    _v21_folder(tmp_path / "noseq", frames, np.zeros((4, 8), np.float32), np.zeros((4, 7), np.float32), "x")
    info = json.loads((tmp_path / "noseq/meta/info.json").read_text())
    info["features"] = {
        "observation.images.front": info["features"]["observation.images.image"],
        "action": info["features"]["action"],
    }
    (tmp_path / "noseq/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match="no known feature layout.*observation.images.front"):
        read_lerobot(tmp_path / "noseq")
    (tmp_path / "noseq/videos/chunk-000/observation.images.image/episode_000000.mp4").unlink()
    mapping = {"cameras": {"observation.images.front": "agentview_rgb"}, "state": None}
    with pytest.raises(VideoError, match="video file .* does not exist"):
        read_lerobot(tmp_path / "noseq", mapping=mapping)
    with pytest.raises(ValueError, match="unknown LeRobot mapping 'libero'"):
        read_lerobot(tmp_path / "joint", mapping="libero")


def test_traces_and_training_data_from_a_folder_equal_the_hdf5s(h5, originals, tmp_path):
    from ivlr_gym.training.config import DataConfig
    from ivlr_gym.training.data import load_episodes

    root = write_lerobot(tmp_path / "ds", originals, video=False)
    build_traces(h5, out_jsonl=tmp_path / "h5_traces.jsonl")
    build_traces(root)
    assert default_traces_path(root) == root / "traces.jsonl"
    strip = lambda lines: [{k: v for k, v in line.items() if k not in ("source", "seconds")} for line in lines]  # noqa: E731
    assert strip(read_trace_lines(root / "traces.jsonl")) == strip(read_trace_lines(tmp_path / "h5_traces.jsonl"))
    (tmp_path / "h5dir").mkdir()
    h5_copy = tmp_path / "h5dir" / h5.name  # its traces name the file they were built from
    h5_copy.write_bytes(h5.read_bytes())
    (tmp_path / "h5dir" / "traces.jsonl").write_text((tmp_path / "h5_traces.jsonl").read_text())
    a = load_episodes(DataConfig(demos=str(h5_copy)))
    b = load_episodes(DataConfig(demos=str(root)))
    for x, y in zip(a, b):
        assert (x.demo_id, x.instruction, x.convention, x.captions, x.keyframes) == (
            y.demo_id,
            y.instruction,
            y.convention,
            y.captions,
            y.keyframes,
        )
        assert np.array_equal(x.actions, y.actions) and np.array_equal(x.states, y.states)


def test_cli_convert_and_train_on_the_folder(h5, tmp_path):
    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.loop import train

    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "ivlr_gym.cli", "convert", "lerobot", str(h5), str(out), "--codec", "libx264"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "2 demos" in res.stdout and read_info(out).version == "v3.0"
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "exists; pass overwrite=True (--overwrite)" in res.stderr
    build_traces(out)
    cfg = TrainConfig.from_dict(
        {
            "out_dir": str(tmp_path / "run"),
            "batch_size": 2,
            "max_steps": 3,
            "log_every": 1,
            "save_every": 1000,
            "data": {"demos": str(out), "queries_per_row": 2, "codec_fit_steps": 5, "codec_fit_frames": 50},
            "model": {"overrides": {"observation_keys": ["image", "wrist_image"], "max_stages": 4}},
        }
    )
    result = train(cfg, progress=False)
    assert result.step == 3 and (tmp_path / "run" / "metrics.jsonl").is_file()
