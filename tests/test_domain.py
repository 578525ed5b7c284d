"""Domain values: the OrientedBox convention, minAreaRect normalisation, geometry helpers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.domain import OrientedBox, normalize_angle_half_pi
from companion.geometry import (
    R_BODY_CAM_DOWN,
    quat_from_euler,
    quat_from_matrix,
    quat_slerp,
    quat_to_matrix,
    wrap_half_pi,
    wrap_pi,
    yaw_from_quat,
)


@given(st.floats(-100, 100, allow_nan=False))
def test_normalised_angle_is_in_half_open_range_and_equivalent(a):
    n = normalize_angle_half_pi(a)
    assert -math.pi / 2 <= n < math.pi / 2
    assert abs(math.sin(2 * (n - a))) < 1e-6  # same undirected line


@pytest.mark.parametrize("angle_deg", [-89.0, -45.0, -10.0, 0.0, 10.0, 45.0, 80.0, 90.0, 135.0])
def test_min_area_rect_of_a_drawn_box_gives_the_box_back(angle_deg):
    """Whatever angle range this OpenCV release uses, the normalised box is the one drawn."""
    truth = OrientedBox(200.0, 150.0, 120.0, 20.0, normalize_angle_half_pi(math.radians(angle_deg)))
    pts = truth.corners_px().astype(np.float32)
    got = OrientedBox.from_min_area_rect(cv2.minAreaRect(pts))
    assert got.cx_px == pytest.approx(200.0, abs=1e-3) and got.cy_px == pytest.approx(150.0, abs=1e-3)
    assert got.length_px == pytest.approx(120.0, abs=1e-3) and got.width_px == pytest.approx(20.0, abs=1e-3)
    assert abs(normalize_angle_half_pi(got.angle_rad - truth.angle_rad)) < 1e-4


@pytest.mark.parametrize(
    "rect",
    [((10.0, 20.0), (30.0, 5.0), -30.0),  # OpenCV < 4.5 style, angle in [-90, 0)
     ((10.0, 20.0), (5.0, 30.0), 60.0)],  # OpenCV >= 4.5 style, same rectangle, angle in (0, 90]
)
def test_both_min_area_rect_angle_conventions_give_the_same_box(rect):
    b = OrientedBox.from_min_area_rect(rect)
    assert b.length_px == 30.0 and b.width_px == 5.0
    assert b.angle_rad == pytest.approx(math.radians(-30.0))


def test_from_sides_swaps_so_length_is_the_long_side():
    b = OrientedBox.from_sides(0, 0, 4.0, 10.0, 0.0)
    assert (b.length_px, b.width_px) == (10.0, 4.0)
    assert b.angle_rad == pytest.approx(-math.pi / 2)


@given(st.floats(-3, 3), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
def test_quaternion_matrix_round_trip_and_yaw(roll, pitch, yaw):
    q = quat_from_euler(roll, pitch, yaw)
    R = quat_to_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    q2 = quat_from_matrix(R)
    assert np.allclose(quat_to_matrix(q2), R, atol=1e-9)
    assert abs(math.sin(yaw_from_quat(q) - yaw)) < 1e-9 or abs(pitch) > 1.39


def test_slerp_end_points_and_midpoint():
    q0 = quat_from_euler(0, 0, 0.0)
    q1 = quat_from_euler(0, 0, 1.0)
    assert np.allclose(quat_slerp(q0, q1, 0.0), q0)
    assert np.allclose(quat_slerp(q0, q1, 1.0), q1)
    assert yaw_from_quat(quat_slerp(q0, q1, 0.5)) == pytest.approx(0.5)


def test_default_camera_mount_looks_down_with_image_top_toward_the_nose():
    # camera z (optical axis) is body z (down); image up (-y_cam) is body +x (nose)
    assert np.allclose(R_BODY_CAM_DOWN @ [0, 0, 1], [0, 0, 1])
    assert np.allclose(R_BODY_CAM_DOWN @ [0, -1, 0], [1, 0, 0])
    assert np.allclose(R_BODY_CAM_DOWN @ [1, 0, 0], [0, 1, 0])


def test_wrap_half_pi():
    assert wrap_half_pi(math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_half_pi(math.pi) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("a", [math.nextafter(-math.pi, -math.inf), -math.pi, math.pi, 3 * math.pi,
                               math.nextafter(-math.pi / 2, -math.inf), math.nextafter(math.pi, math.inf)])
def test_wraps_never_return_their_excluded_upper_bound(a: float):
    """A hair below the lower bound wraps, through rounding, onto the upper bound unless folded back."""
    assert -math.pi <= wrap_pi(a) < math.pi
    assert -math.pi / 2 <= wrap_half_pi(a) < math.pi / 2


@pytest.mark.parametrize("gap_px", [0.0, 1.0, 1.9, 2.1, 3.0])
def test_touches_border_measures_the_margin_the_same_on_every_side(gap_px: float) -> None:
    """A box ``gap_px`` from the image edge: the same answer at the left, right, top and bottom (pixel i's
    centre is at i, so the image spans [-0.5, W - 0.5]; before, the margin was 2.5 px at the left and top and
    1.5 px at the right and bottom)."""
    W, H, g, n = 848, 480, gap_px, 40.0
    left = OrientedBox(-0.5 + g + n / 2, 240.0, n, 10.0, 0.0)
    right = OrientedBox(W - 0.5 - g - n / 2, 240.0, n, 10.0, 0.0)
    top = OrientedBox(424.0, -0.5 + g + n / 2, n, 10.0, math.pi / 2)
    bottom = OrientedBox(424.0, H - 0.5 - g - n / 2, n, 10.0, math.pi / 2)
    got = [b.touches_border(W, H, 2.0) for b in (left, right, top, bottom)]
    assert got == [g < 2.0] * 4


@pytest.mark.parametrize(
    ("args", "why"),
    [
        ((848, 480, math.inf, 420.0, 424.0, 240.0), "focal lengths must be finite"),
        ((848, 480, 420.0, 1e12, 424.0, 240.0), "focal lengths must be finite"),
        ((848, 480, 0.0, 420.0, 424.0, 240.0), "focal lengths must be positive"),
        ((848, 480, 420.0, 420.0, math.nan, 240.0), "principal point"),
        ((848, 480, 420.0, 420.0, 424.0, 1e6), "principal point"),
        ((0, 480, 420.0, 420.0, 424.0, 240.0), "image size"),
    ],
)
def test_camera_intrinsics_refuse_what_no_camera_has(args: tuple, why: str) -> None:
    from companion.domain import CameraIntrinsics

    with pytest.raises(ValueError, match=why):
        CameraIntrinsics(*args)
    with pytest.raises(ValueError, match="distortion"):
        CameraIntrinsics(848, 480, 420.0, 420.0, 424.0, 240.0, (0.1, math.nan, 0.0, 0.0, 0.0))
    CameraIntrinsics(848, 480, 1.0, 1.0, -100.0, 2 * 480.0)  # wide and off-centre, but a camera
