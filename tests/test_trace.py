import json

import numpy as np
import pytest

from ivlr_gym import Stage, Trace, TraceFormatError
from ivlr_gym.trace import validate_record


def make_trace() -> Trace:
    rng = np.random.default_rng(0)
    return Trace(
        [
            Stage(
                "grasp the alphabet soup",
                rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                objects=["alphabet_soup_1"],
                gripper_action="close",
                keyframe_index=12,
            ),
            Stage(
                "place it in the basket",
                None,
                objects=["alphabet_soup_1", "basket_1"],
                gripper_action="open",
                spatial_relation="in basket",
                keyframe_index=40,
            ),
        ],
        instruction="put the soup in the basket",
        metadata={"annotator": "test"},
    )


def test_records_follow_appendix_schema():
    records = make_trace().to_records()
    assert [r["stage_id"] for r in records] == [0, 1]
    assert set(records[0]) == {"stage_id", "caption", "objects", "gripper_action", "spatial_relation", "keyframe_index"}
    for r in records:
        validate_record(r)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r.pop("caption"), "missing field"),
        (lambda r: r.update(stage_id="0"), "'stage_id' has type str"),
        (lambda r: r.update(objects="bowl"), "'objects' has type str"),
        (lambda r: r.update(objects=[1]), "list of strings"),
        (lambda r: r.update(keyframe_index=True), "'keyframe_index' has type bool"),
    ],
)
def test_malformed_records_are_rejected(mutate, message):
    record = make_trace().to_records()[0]
    mutate(record)
    with pytest.raises(TraceFormatError, match=message):
        validate_record(record)


def test_json_png_round_trip(tmp_path):
    trace = make_trace()
    trace.save(tmp_path / "t")
    loaded = Trace.load(tmp_path / "t")
    assert loaded.to_records() == trace.to_records()
    assert loaded.instruction == trace.instruction and loaded.metadata == trace.metadata
    np.testing.assert_array_equal(loaded.stages[0].keyframe, trace.stages[0].keyframe)
    assert loaded.stages[1].keyframe is None


def test_from_json_errors_are_clear():
    with pytest.raises(TraceFormatError, match="does not parse"):
        Trace.from_json("{not json")
    with pytest.raises(TraceFormatError, match="'stages' list"):
        Trace.from_json(json.dumps({"stages": 3}))


def test_obs_round_trip_fixed_shapes():
    trace = make_trace()
    arrays = trace.to_obs(max_stages=4, keyframe_size=(32, 32))
    assert arrays["trace_text"].shape == (4, 128)
    assert arrays["trace_keyframes"].shape == (4, 32, 32, 3)
    assert arrays["trace_stage_mask"].tolist() == [1, 1, 0, 0]
    assert arrays["trace_keyframe_mask"].tolist() == [1, 0, 0, 0]
    back = Trace.from_obs(arrays)
    assert [s.caption for s in back.stages] == [s.caption for s in trace.stages]
    np.testing.assert_array_equal(back.stages[0].keyframe, trace.stages[0].keyframe)
    assert back.stages[1].keyframe is None


def test_obs_resizes_keyframes_and_drops_extra_stages():
    arrays = make_trace().to_obs(max_stages=1, keyframe_size=(8, 16))
    assert arrays["trace_keyframes"].shape == (1, 8, 16, 3)
    assert arrays["trace_stage_mask"].tolist() == [1]


def test_from_obs_without_trace_keys_names_the_fix():
    with pytest.raises(TraceFormatError, match="TraceWrapper"):
        Trace.from_obs({"image": np.zeros((4, 4, 3), np.uint8)})


def test_stage_validates_keyframe():
    with pytest.raises(TraceFormatError, match=r"\(H, W, 3\)"):
        Stage("x", np.zeros((4, 4), np.uint8))
    with pytest.raises(TraceFormatError, match="uint8"):
        Stage("x", np.zeros((4, 4, 3), np.float32))


def test_storyboard_png(tmp_path):
    path = tmp_path / "board.png"
    image = make_trace().storyboard(path, tile=64)
    assert image.shape[1] == 2 * 64 and image.shape[2] == 3
    assert path.exists() and path.stat().st_size > 0
