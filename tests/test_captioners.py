"""PrivilegedStateCaptioner on synthetic privileged-state sequences (no simulator)."""

import subprocess
import sys

import numpy as np
import pytest

from ivlr_gym.data.annotate.captioners import (
    CAPTIONERS,
    PrivilegedStateCaptioner,
    backend_task,
    make_captioner,
    readable,
)
from ivlr_gym.data.annotate.filters import apply_filters
from ivlr_gym.data.io.demo import Demo
from ivlr_gym.trace import validate_record

INSTRUCTION = "pick up the red cube and stack it on top of the green cube"


def _lerp(a, b, n):
    return np.linspace(np.asarray(a, float), np.asarray(b, float), n)


def stack_demo(flags: bool = True) -> Demo:
    """Reach (0-19), grasp at 25, carry above B (30-59), lower, release at 80, retreat (85-89)."""
    a0, b = np.array([0.1, 0.0, 0.02]), np.array([-0.05, 0.05, 0.02])
    tcp = np.concatenate(
        [
            _lerp([0.1, 0.0, 0.2], a0, 20),
            np.repeat(a0[None], 10, 0),
            _lerp(a0, b + [0, 0, 0.12], 30),
            _lerp(b + [0, 0, 0.12], b + [0, 0, 0.04], 20),
            _lerp(b + [0, 0, 0.04], b + [0, 0, 0.2], 10),
        ]
    )
    length = len(tcp)
    held = np.zeros(length, bool)
    held[25:80] = True
    cube_a = np.where(held[:, None], tcp, np.nan)
    cube_a[:25] = a0
    cube_a[80:] = b + [0, 0, 0.04]
    fingers = np.where(held[:, None], 0.02, 0.04) * np.ones((length, 2))
    priv = {
        "tcp_pos": tcp,
        "objects/cubeA/pos": cube_a,
        "objects/cubeB/pos": np.repeat(b[None], length, 0),
        "objects/table-workspace/pos": np.zeros((length, 3)),
    }
    if flags:
        priv["evaluate/is_cubeA_grasped"] = held
    return Demo(
        "demo_0",
        np.zeros((length - 1, 7)),
        obs={"gripper_states": fingers},
        instruction=INSTRUCTION,
        env_id="IVLR-ManiSkill-StackCube-v0",
        privileged=priv,
    )


SEGMENTS = [(0, 19), (20, 29), (30, 59), (60, 84), (85, 89)]


@pytest.mark.parametrize("flags", [True, False], ids=["grasp-flag", "finger-fallback"])
def test_captions_follow_grasp_carry_release(flags):
    demo = stack_demo(flags)
    cap = PrivilegedStateCaptioner()
    assert cap.scene_objects(demo) == ["red cube", "green cube"]
    events = cap.grasp_events(demo)
    assert [(t, e) for t, e, _ in events] == [(25, "grasp"), (80, "release")]
    records = cap.caption(demo, SEGMENTS)
    for r in records:
        validate_record(r)
    captions = [r["caption"] for r in records]
    assert captions[0] == "move the gripper to the red cube"
    assert captions[1] == "grasp the red cube" and records[1]["gripper_action"] == "close"
    assert captions[2] == "move the red cube above the green cube" and records[2]["gripper_action"] == "hold"
    assert captions[3] == "place the red cube on top of the green cube"
    assert records[3]["spatial_relation"] == "red cube on top of green cube"
    assert records[3]["gripper_action"] == "open"
    assert [r["keyframe_index"] for r in records] == [19, 29, 59, 84, 89]
    assert captions[4] == "move the gripper away from the red cube"
    assert all(set(r["objects"]) <= {"red cube", "green cube"} for r in records)
    kept, report = apply_filters(records, cap.scene_objects(demo), INSTRUCTION)
    assert report.kept == len(records), report.details


def test_pick_and_place_in_one_segment_and_push():
    demo = stack_demo()
    cap = PrivilegedStateCaptioner()
    (whole,) = cap.caption(demo, [(0, 89)])
    assert whole["caption"] == "pick up the red cube and place it on top of the green cube"
    assert whole["gripper_action"] == "close, open"
    # an object that moves without being grasped is pushed
    priv = dict(demo.privileged)
    priv.pop("evaluate/is_cubeA_grasped")
    length = len(priv["tcp_pos"])
    priv["objects/cubeA/pos"] = _lerp([0.1, 0.0, 0.02], [-0.05, 0.0, 0.02], length)
    pushed = Demo(
        "d",
        demo.actions,
        obs={"gripper_states": np.full((length, 2), 0.04)},
        instruction=INSTRUCTION,
        env_id=demo.env_id,
        privileged=priv,
    )
    (rec,) = cap.caption(pushed, [(0, length - 1)])
    assert rec["caption"].startswith("push the red cube") and rec["caption"].endswith("next to the green cube")


def test_names_and_errors():
    assert backend_task("IVLR-ManiSkill-StackPyramid-v0") == "StackPyramid-v1"
    assert readable("cubeC", "IVLR-ManiSkill-StackPyramid-v0") == "blue cube"
    assert readable("box_with_hole_0", "Unknown-v1") == "box with hole"
    bare = Demo("d", np.zeros((3, 7)), instruction=INSTRUCTION)
    with pytest.raises(ValueError, match="privileged object poses"):
        PrivilegedStateCaptioner().caption(bare, [(0, 3)])
    with pytest.raises(ValueError, match="unknown captioner"):
        make_captioner("nope")


def test_closed_gripper_pushing_an_object_holds_nothing():
    """Finger fallback (no grasp flags): the fingers are closed next to the cube while it slides
    along the table, as in PushCube or ManiSkill's StackPyramid plan — a push, not a grasp."""
    length = 40
    cube = np.stack([np.linspace(0.0, 0.1, length), np.zeros(length), np.full(length, 0.02)], 1)
    tcp = cube - [0.03, 0.0, 0.0]
    demo = Demo(
        "demo_0",
        np.zeros((length - 1, 7)),
        obs={"gripper_states": np.zeros((length, 2))},
        instruction="push the cube",
        env_id="IVLR-ManiSkill-PushCube-v0",
        privileged={"tcp_pos": tcp, "objects/cube/pos": cube},
    )
    cap = PrivilegedStateCaptioner()
    assert cap.grasp_events(demo) == []
    assert cap.caption(demo, [(0, length - 1)])[0]["caption"] == "push the cube"


def test_captioner_modules_depend_one_way():
    """captioners names the VLM factory by its entry point; vlm_captioner imports captioners."""
    code = (
        "import sys, ivlr_gym.data.annotate.captioners as c; "
        "assert 'ivlr_gym.data.annotate.vlm_captioner' not in sys.modules; "
        "import ivlr_gym.data.annotate.vlm_captioner as v; "
        "assert v.PrivilegedStateCaptioner is c.PrivilegedStateCaptioner"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    with pytest.raises(ValueError, match="needs a local model folder"):
        make_captioner("vlm")


def test_a_captioner_named_by_entry_point(monkeypatch):
    monkeypatch.setitem(CAPTIONERS, "mine", "ivlr_gym.data.annotate.captioners:PrivilegedStateCaptioner")
    assert isinstance(make_captioner("mine"), PrivilegedStateCaptioner)


def test_a_fixture_goal_that_comes_true_names_its_stage():
    """LIBERO demos record each BDDL goal's truth per step: the stage in which the drawer shuts
    (or the stove goes on) is captioned with that verb and the fixture, in the instruction's words."""
    length = 60
    tcp = _lerp([0.0, 0.0, 0.3], [0.0, 0.2, 0.1], length)
    shut, on = np.zeros(length, bool), np.zeros(length, bool)
    shut[45:], on[15:] = True, True
    demo = Demo(
        "task3_init0",
        np.zeros((length - 1, 7)),
        obs={"gripper_states": np.full((length, 2), 0.01)},
        instruction="put the black bowl in the bottom drawer of the cabinet and close it",
        env_id="IVLR-LiberoLong-v0",
        privileged={
            "tcp_pos": tcp,
            "objects/akita_black_bowl_1/pos": np.repeat([[0.0, 0.25, 0.0]], length, 0),
            "goal/0": shut,
            "goal/1": on,
        },
        metadata={"goal_predicates": [["close", "white_cabinet_1_bottom_region"], ["turnon", "flat_stove_1"]]},
    )
    records = PrivilegedStateCaptioner().caption(demo, [(0, 9), (10, 29), (30, 59)])
    assert [r["caption"] for r in records[1:]] == ["turn on the stove", "close the bottom drawer of the cabinet"]
    assert records[2]["objects"] == ["bottom drawer of the cabinet"] and records[2]["keyframe_index"] == 59
    assert "close" not in records[0]["caption"] and "turn on" not in records[0]["caption"]
