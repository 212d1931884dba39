import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ivlr_gym.contract import decode_text, encode_text, quat_to_axis_angle, validate_action


def test_text_round_trip_and_padding():
    arr = encode_text("put the bowl on the plate", 256)
    assert arr.shape == (256,) and arr.dtype == np.uint8 and arr[-1] == 0
    assert decode_text(arr) == "put the bowl on the plate"


def test_text_cut_keeps_valid_utf8():
    arr = encode_text("é" * 100, 11)  # 2 bytes each: 11 bytes would split a character
    assert decode_text(arr) == "é" * 5


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((2, 7)), np.zeros(8)])
def test_wrong_action_shape_names_shape(bad):
    with pytest.raises(ValueError, match=r"shape .*expected \(7,\)"):
        validate_action(bad)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_index(value):
    a = np.zeros(7)
    a[4] = value
    with pytest.raises(ValueError, match=r"non-finite values at indices \[4\]"):
        validate_action(a)


def test_action_clipped_and_float32():
    out = validate_action([2, -3, 0.5, 0, 0, 0, 1])
    assert out.dtype == np.float32 and out.tolist() == [1, -1, 0.5, 0, 0, 0, 1]


def test_quat_to_axis_angle_matches_scipy_and_handles_antipodes():
    for q in Rotation.random(20, random_state=1).as_quat():
        expected = Rotation.from_quat(q).as_rotvec()
        np.testing.assert_allclose(quat_to_axis_angle(q), expected, atol=1e-9)
        np.testing.assert_allclose(quat_to_axis_angle(-q), expected, atol=1e-9)
    np.testing.assert_array_equal(quat_to_axis_angle([0, 0, 0, 1]), np.zeros(3))


def test_axis_angle_to_euler_xyz_matches_scipy():
    from ivlr_gym.contract import axis_angle_to_euler_xyz

    for rv in Rotation.random(20, random_state=2).as_rotvec() * 0.3:
        expected = Rotation.from_rotvec(rv).as_euler("XYZ")  # intrinsic, as ManiSkill's controller
        np.testing.assert_allclose(axis_angle_to_euler_xyz(rv), expected, atol=1e-9)
    np.testing.assert_array_equal(axis_angle_to_euler_xyz(np.zeros(3)), np.zeros(3))
