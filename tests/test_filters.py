"""Appendix A filters: each rule rejects its bad pattern and keeps a good one."""

from __future__ import annotations

import json

import pytest

from ivlr_gym.data.annotate.filters import (
    CAMERA_ONLY,
    DUPLICATE,
    EMPTY_CAPTION,
    INVALID_JSON,
    INVALID_SCHEMA,
    NO_TASK_OBJECT,
    NOT_IN_INSTRUCTION,
    NOT_IN_SCENE,
    FilterConfig,
    apply_filters,
    camera_only,
    match_object,
    mentioned_in,
    parse_records,
)
from ivlr_gym.errors import TraceFormatError
from ivlr_gym.trace import Trace

SCENE = ["alphabet_soup_1", "tomato_sauce_1", "ketchup_1", "basket_1", "milk_1"]
INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"


def rec(stage_id=0, caption="grasp the alphabet soup", objects=("alphabet soup",),
        gripper="close", relation="", keyframe=10):  # fmt: skip
    return {
        "stage_id": stage_id,
        "caption": caption,
        "objects": list(objects),
        "gripper_action": gripper,
        "spatial_relation": relation,
        "keyframe_index": keyframe,
    }


def run(items, **kwargs):
    return apply_filters(items, SCENE, INSTRUCTION, **kwargs)


def test_good_records_pass_and_load_as_trace():
    records = [
        rec(0, "grasp the alphabet soup", ["alphabet_soup_1", "gripper"], "close", "", 40),
        rec(1, "place the alphabet soup inside the basket", ["alphabet soup", "basket"], "open", "soup in basket", 80),
        rec(2, "grasp the tomato sauce", ["tomato sauce"], "close", "", 120),
        rec(3, "put the tomato sauce in the basket", ["Tomato Sauce", "baskets"], "open", "sauce in basket", 160),
    ]
    kept, report = run(records)
    assert kept == records and report.summary() == "kept 4/4 stages"
    assert len(Trace.from_records(kept)) == 4


def test_invalid_json_rejected_fenced_json_accepted():
    fenced = "Here is the annotation:\n```json\n" + json.dumps(rec(0)) + "\n```"
    listed = (
        "```\n"
        + json.dumps([rec(1, "lift the alphabet soup", keyframe=20), rec(2, "grasp the basket", ["basket"])])
        + "\n```"
    )
    kept, report = run([fenced, listed, "{'stage_id': 0, caption: oops}", '{"stage_id": 3,}'])
    assert [r["keyframe_index"] for r in kept] == [10, 20, 10]
    assert report.counts[INVALID_JSON] == 2 and report.rejected[0] == (None, INVALID_JSON)
    assert report.total == 5
    with pytest.raises(TraceFormatError, match="not a JSON record"):
        parse_records("Sure! " + json.dumps(rec()))
    assert parse_records("Sure! " + json.dumps(rec()) + " Done.", lenient=True) == [rec()]


def test_schema_violations_rejected():
    missing = rec(4)
    del missing["spatial_relation"]
    wrong = rec(5, keyframe="ten")
    kept, report = run([missing, wrong, rec(6)])
    assert [r["caption"] for r in kept] == ["grasp the alphabet soup"]
    assert report.rejected == [(4, INVALID_SCHEMA), (5, INVALID_SCHEMA)]
    assert "spatial_relation" in report.details[0]


def test_empty_caption_rejected():
    kept, report = run([rec(0, "   "), rec(1)])
    assert len(kept) == 1 and report.rejected == [(0, EMPTY_CAPTION)]


def test_adjacent_duplicates_merged_keep_later_keyframe():
    records = [
        rec(0, "Grasp the alphabet soup.", keyframe=30),
        rec(1, "grasp the alphabet soup", keyframe=45),  # same stage, no state change
        rec(2, "grasp the alphabet soup", gripper="open", keyframe=60),  # state changed: kept
        rec(3, "place the soup in the basket", ["alphabet soup", "basket"], "open", "in", 90),
    ]
    kept, report = run(records)
    assert [r["keyframe_index"] for r in kept] == [45, 60, 90]
    assert [r["stage_id"] for r in kept] == [0, 1, 2]  # renumbered
    assert report.rejected == [(0, DUPLICATE)]
    # a caller-supplied state check (e.g. privileged object poses) can keep them apart
    kept, _ = run(records[:2], state_changed=lambda a, b: True)
    assert len(kept) == 2


def test_duplicates_separated_by_a_rejected_stage_still_merge():
    kept, report = run([rec(0, keyframe=5), rec(1, "the camera pans left", []), rec(2, keyframe=9)])
    assert [r["keyframe_index"] for r in kept] == [9]
    assert report.counts[CAMERA_ONLY] == 1 and report.counts[DUPLICATE] == 1


def test_objects_not_in_scene_rejected_fuzzy_names_kept():
    kept, report = run(
        [
            rec(0, "grasp the soup can", ["alphabet_soup"]),  # scene: alphabet_soup_1
            rec(1, "grasp the sauce", ["tomato sause"]),  # typo
            rec(2, "grasp the red mug", ["red mug"]),  # hallucinated
        ]
    )
    assert [r["caption"] for r in kept] == ["grasp the soup can", "grasp the sauce"]
    assert report.rejected == [(2, NOT_IN_SCENE)] and "red mug" in report.details[0]
    assert match_object("alphabet soup", SCENE) == "alphabet_soup_1"
    assert match_object("Basket", SCENE) == "basket_1"
    assert match_object("red mug", SCENE) is None


def test_objects_not_in_instruction_rejected():
    kept, report = run([rec(0, "grasp the ketchup", ["ketchup"]), rec(1)])
    assert len(kept) == 1 and report.rejected == [(0, NOT_IN_INSTRUCTION)]
    kept, report = run(
        [rec(0, "grasp the ketchup", ["ketchup"], relation="")], config=FilterConfig(check_instruction=False)
    )
    assert report.rejected == [(0, NO_TASK_OBJECT)]  # still names nothing the task needs
    assert mentioned_in("akita_black_bowl_1", "pick up the black bowl and place it on the plate")
    assert not mentioned_in("white mug", "pick up the black bowl and place it on the plate")


def test_gripper_only_needs_task_object_or_relation():
    kept, report = run(
        [
            rec(0, "close the gripper", ["gripper"]),
            rec(1, "close the gripper around the soup", ["gripper", "alphabet soup"]),
            rec(2, "lift the gripper above the basket", ["gripper"], "open", "above the basket"),
        ]
    )
    assert [r["caption"] for r in kept] == ["close the gripper around the soup", "lift the gripper above the basket"]
    assert report.rejected == [(0, NO_TASK_OBJECT)]


@pytest.mark.parametrize("caption", [
    "the camera view changes",
    "The camera pans to the left",
    "zooming in on the scene",
    "background lighting flickers",
    "nothing happens in this segment",
    "the scene is static",
])  # fmt: skip
def test_camera_only_rejected(caption):
    kept, report = run([rec(0, caption, ["basket"])])
    assert kept == [] and report.rejected == [(0, CAMERA_ONLY)]


def test_captions_mentioning_camera_and_an_action_kept():
    assert not camera_only("grasp the soup while the camera pans")
    assert not camera_only("place the sauce in the basket in the background")
    assert not camera_only("pick up the alphabet soup")


def test_report_summary_and_instruction_required():
    _, report = run([rec(0, ""), "oops", rec(1, "the camera moves", [])])
    assert report.summary() == "kept 0/3 stages; rejected: invalid_json=1, empty_caption=1, camera_only=1"
    assert len(report.details) == len(report.rejected) == 3
    with pytest.raises(ValueError, match="instruction"):
        apply_filters([rec()], SCENE, "")


def test_scene_check_can_be_skipped():
    kept, _ = apply_filters([rec(0, "grasp the alphabet soup", ["alphabet soup"])], None, INSTRUCTION)
    assert len(kept) == 1
