"""Orientation conventions: q_LS (sensor -> local), NED/NWU -> ENU, column-major matrices, Euler ZYX."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.xsens.device import orientation_enu
from drivers.xsens.mtdata2 import decode_mtdata2, encode_mtdata2
from drivers.xsens.orientation import (
    column_major_from_quaternion,
    euler_deg_from_quaternion,
    from_enu,
    quaternion_from_column_major,
    quaternion_from_euler_deg,
    rotate,
    to_enu,
)

H = math.sqrt(0.5)


def same_rotation(a, b, tol=1e-6):
    dot = abs(sum(x * y for x, y in zip(a, b, strict=True)))
    return dot == pytest.approx(1.0, abs=tol)


def test_yaw_90_in_enu_points_sensor_x_north():
    q = quaternion_from_euler_deg(0, 0, 90)
    assert same_rotation(q, (H, 0, 0, H))
    assert rotate(q, (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)


def test_sensor_aligned_with_ned_axes_converts_to_enu():
    # Sensor x = North, y = East, z = Down: identity in NED.
    q = to_enu((1.0, 0.0, 0.0, 0.0), "NED")
    assert rotate(q, (1, 0, 0)) == pytest.approx((0, 1, 0), abs=1e-12)  # North in ENU
    assert rotate(q, (0, 1, 0)) == pytest.approx((1, 0, 0), abs=1e-12)  # East
    assert rotate(q, (0, 0, 1)) == pytest.approx((0, 0, -1), abs=1e-12)  # Down


def test_sensor_aligned_with_nwu_axes_converts_to_enu():
    q = to_enu((1.0, 0.0, 0.0, 0.0), "NWU")
    assert rotate(q, (1, 0, 0)) == pytest.approx((0, 1, 0), abs=1e-12)  # North
    assert rotate(q, (0, 1, 0)) == pytest.approx((-1, 0, 0), abs=1e-12)  # West
    assert rotate(q, (0, 0, 1)) == pytest.approx((0, 0, 1), abs=1e-12)  # Up


def test_reference_column_major_matrix_is_yaw_plus_90():
    q = quaternion_from_column_major((0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    assert same_rotation(q, (H, 0, 0, H))


quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(c * c for c in q) > 0.01)


@settings(max_examples=200, deadline=None)
@given(quats, st.sampled_from(["ENU", "NED", "NWU"]))
def test_every_orientation_item_and_frame_gives_the_same_enu_quaternion(q, frame):
    n = math.sqrt(sum(c * c for c in q))
    q_enu = tuple(c / n for c in q)
    q_local = from_enu(q_enu, frame)
    bits = {"ENU": 0, "NED": 4, "NWU": 8}[frame]
    items = [(0x2013, q_local), (0x2023, column_major_from_quaternion(q_local))]
    euler = euler_deg_from_quaternion(q_local)
    if abs(euler[1]) < 89.0:  # at pitch ±90° Euler angles lose a degree of freedom (gimbal lock)
        items.append((0x2033, euler))
    for xdi, value in items:
        packet = decode_mtdata2(encode_mtdata2([(xdi | bits, value)]))
        assert same_rotation(orientation_enu(packet), q_enu, tol=1e-9)


def test_bad_quaternion_is_an_error_not_a_made_up_orientation():
    with pytest.raises(ValueError, match="no direction"):
        to_enu((0.0, 0.0, 0.0, 0.0), "ENU")
    with pytest.raises(ValueError, match="no direction"):
        to_enu((float("nan"), 0.0, 0.0, 1.0), "ENU")
