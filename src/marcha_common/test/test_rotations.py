"""Quaternion order conversions of marcha_common.rotations against scipy's own scalar-first form."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from marcha_common.rotations import (rotation_from_wxyz, rotation_from_xyzw, rotation_to_wxyz, rotation_to_xyzw,
                                     without_heading, heading_of, wxyz_to_xyzw, xyzw_to_wxyz, xyzw_values_to_wxyz)

ROTATIONS = Rotation.random(20, random_state=3)


def test_reordering_matches_scipy_scalar_first_and_round_trips():
    q_xyzw = ROTATIONS.as_quat()
    q_wxyz = ROTATIONS.as_quat(scalar_first=True)
    np.testing.assert_array_equal(xyzw_to_wxyz(q_xyzw), q_wxyz)
    np.testing.assert_array_equal(wxyz_to_xyzw(q_wxyz), q_xyzw)
    np.testing.assert_array_equal(wxyz_to_xyzw(xyzw_to_wxyz(q_xyzw)), q_xyzw)
    assert xyzw_to_wxyz([1, 2, 3, 4]).tolist() == [4.0, 1.0, 2.0, 3.0]
    assert wxyz_to_xyzw([1, 2, 3, 4]).tolist() == [2.0, 3.0, 4.0, 1.0]
    assert xyzw_values_to_wxyz((1.0, 2.0, 3.0, 4.0)) == (4.0, 1.0, 2.0, 3.0)


def test_reordering_returns_a_new_float_array_and_keeps_leading_shapes():
    q = np.arange(24).reshape(2, 3, 4)
    out = wxyz_to_xyzw(q)
    assert out.shape == (2, 3, 4) and out.dtype == float
    out[...] = -1.0
    assert q.min() == 0


def test_rotations_from_and_to_either_order_agree_with_w_non_negative():
    q_wxyz = rotation_to_wxyz(ROTATIONS)
    assert np.all(q_wxyz[:, 0] >= 0.0)
    np.testing.assert_allclose(rotation_to_xyzw(ROTATIONS), wxyz_to_xyzw(q_wxyz))
    for back in (rotation_from_wxyz(q_wxyz), rotation_from_xyzw(rotation_to_xyzw(ROTATIONS))):
        assert np.allclose((back * ROTATIONS.inv()).magnitude(), 0.0, atol=1e-12)


@pytest.mark.parametrize("rot", [Rotation.from_euler("zyx", [40, 10, -5], degrees=True),
                                 Rotation.from_euler("zy", [-120, 89], degrees=True)])
def test_without_heading_leaves_no_heading(rot):
    assert abs(heading_of(without_heading(rot))) < 1e-9
