"""Demo collection, replay, UVD on real recorded ManiSkill demos, captions and traces.jsonl.

CI-sized: 2 StackCube demos at 64x64 without the wrist camera, collected once per module."""

import json

import gymnasium as gym
import numpy as np
import pytest

from ivlr_gym.cli import main as cli_main
from ivlr_gym.data.annotate.captioners import PrivilegedStateCaptioner
from ivlr_gym.data.annotate.pseudotrace import DEFAULT_MIN_INTERVAL, build_traces, default_traces_path, load_traces
from ivlr_gym.data.annotate.uvd import UVDConfig, segment_demo, segments
from ivlr_gym.data.collect.collect import _check_housing, collect_maniskill, replay_check, replay_demo
from ivlr_gym.data.io.demo import DemoFormatError, read_demos
from ivlr_gym.envs.base import episode_seed
from ivlr_gym.trace import validate_record

pytestmark = pytest.mark.maniskill

ENV = "IVLR-ManiSkill-StackCube-v0"


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "stackcube.hdf5"
    report = collect_maniskill(ENV, 2, path, seed=0, image_size=64, wrist=False, progress=False)
    print(report.summary())
    assert report.written == ["demo_0", "demo_1"] and report.success_rate == 1.0
    return path


def test_collect_reads_back_and_resumes(demo_file):
    demos = read_demos(demo_file)
    assert [d.demo_id for d in demos] == ["demo_0", "demo_1"]
    for k, d in enumerate(demos):
        assert d.env_id == ENV and d.success and d.instruction.startswith("pick up the red cube")
        assert d.metadata["episode_seed"] == episode_seed(0, 0, k)
        length = d.num_steps + 1
        assert d.obs["agentview_rgb"].shape == (length, 64, 64, 3)
        assert "eye_in_hand_rgb" not in d.obs
        assert d.obs["ee_states"].shape == (length, 6) and d.obs["gripper_states"].shape == (length, 2)
        assert d.actions.shape == (d.num_steps, 7)
        assert d.privileged["objects/cubeA/pos"].shape == (length, 3)
        assert d.privileged["evaluate/success"][-1]
    again = collect_maniskill(ENV, 2, demo_file, seed=0, image_size=64, wrist=False, progress=False)
    assert again.written == [] and again.attempts == 0
    with pytest.raises(Exception, match="--seed"):
        collect_maniskill(ENV, 3, demo_file, seed=1, progress=False)
    settings = demos[0].metadata
    _check_housing(demo_file, settings, False)  # no wrist camera: nothing decimated
    with pytest.raises(DemoFormatError, match="housing exactly.*draws it decimated.*pass --exact-housing"):
        _check_housing(demo_file, settings, True)


def test_after_success_records_the_expert_past_its_first_success(tmp_path, demo_file):
    """StackCube's success is the release: with after_success the demo holds more than one opening action."""
    path = tmp_path / "after.hdf5"
    report = collect_maniskill(ENV, 1, path, seed=0, image_size=64, wrist=False, progress=False, after_success=5)
    assert report.written == ["demo_0"]
    demo, plain = read_demos(path)[0], read_demos(demo_file, ids=["demo_0"])[0]
    assert demo.metadata["after_success"] == 5 and demo.num_steps == plain.num_steps + 5  # the same episode, run on
    np.testing.assert_allclose(demo.actions[: plain.num_steps], plain.actions, atol=1e-6)
    assert (demo.actions[plain.num_steps - 1 :, 6] == -1).all()  # the gripper stays open
    assert demo.success and demo.privileged["evaluate/success"][-1]
    with pytest.raises(DemoFormatError, match="5 steps past their first success.*asks for 0.*--after-success 5"):
        collect_maniskill(ENV, 2, path, seed=0, image_size=64, wrist=False, progress=False)


def test_replay_reproduces_success(demo_file):
    first, second = read_demos(demo_file)
    assert replay_demo(first)  # a new env
    env = gym.make(ENV, image_size=64, wrist=False)
    try:  # a reused env, episodes in another order: the scene is rebuilt, so replays are exact
        for demo in (second, first):
            result = replay_check(demo, env=env)
            assert result.success and result.deterministic, result
    finally:
        env.close()


def test_uvd_boundary_near_grasp_and_captions(demo_file):
    cap = PrivilegedStateCaptioner()
    for demo in read_demos(demo_file):
        boundaries = segment_demo(demo, config=UVDConfig(min_interval=DEFAULT_MIN_INTERVAL))
        assert len(boundaries) >= 2, boundaries
        grasped = demo.privileged["evaluate/is_cubeA_grasped"].astype(bool)
        events = [int(np.argmax(grasped)), int(len(grasped) - np.argmax(grasped[::-1]))]  # grasp, release
        inner = boundaries[:-1]
        gap = min(abs(b - e) for b in inner for e in events)
        assert gap <= 6, (boundaries, events)
        assert [e for _, e, _ in cap.grasp_events(demo)][:1] == ["grasp"]
        records = cap.caption(demo, segments(boundaries))
        for r in records:
            validate_record(r)
        assert "grasp the red cube" in [r["caption"] for r in records]
        assert records[-1]["caption"] == "place the red cube on top of the green cube"


def test_traces_jsonl_round_trip_and_cli(demo_file, tmp_path):
    report = build_traces(demo_file)
    assert report.demos == 2 and report.stages_kept >= 4, report.summary()
    jsonl = default_traces_path(demo_file)
    lines = [json.loads(t) for t in jsonl.read_text().splitlines()]
    assert [line["demo_id"] for line in lines] == ["demo_0", "demo_1"]
    assert lines[0]["annotator"] == "privileged-state"
    assert lines[0]["preprocessing"] == {
        "camera": "agentview_rgb",
        "view_transform": "none",
        "frame_shape": [64, 64, 3],
    }
    pairs = load_traces(jsonl, demo_file)
    for (demo, trace), line in zip(pairs, lines):
        assert trace.to_records() == line["stages"]
        for stage in trace.stages:
            np.testing.assert_array_equal(stage.keyframe, demo.frames()[stage.keyframe_index])
    # view normalisation is applied to the keyframes too and recorded
    flipped = tmp_path / "flipped.jsonl"
    build_traces(demo_file, flipped, view_transform="hflip", ids=["demo_0"])
    ((demo, trace),) = load_traces(flipped, demo_file)
    k = trace.stages[0].keyframe_index
    np.testing.assert_array_equal(trace.stages[0].keyframe, demo.frames()[k][:, ::-1])
    # a stage cap keeps the last boundaries (UVD's keypoint_num): the final stage is unchanged
    capped = tmp_path / "capped.jsonl"
    build_traces(demo_file, capped, max_stages=1)
    for full_line, (_, trace) in zip(lines, load_traces(capped, demo_file)):
        assert len(trace.stages) == 1
        assert trace.stages[0].keyframe_index == full_line["stages"][-1]["keyframe_index"]
    with pytest.raises(ValueError, match="max_stages"):
        build_traces(demo_file, capped, max_stages=0)
    # CLI
    png = tmp_path / "board.png"
    assert cli_main(["traces", "build", str(demo_file), "--out", str(tmp_path / "t.jsonl")]) == 0
    assert (
        cli_main(
            [
                "traces",
                "show",
                str(demo_file),
                "--demo",
                "demo_1",
                "--out",
                str(png),
                "--traces",
                str(tmp_path / "t.jsonl"),
            ]
        )
        == 0
    )
    assert png.stat().st_size > 0
