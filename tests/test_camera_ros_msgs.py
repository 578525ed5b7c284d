"""ROS 2 image messages: CDR round trips through the schemas we write, byte orders, padding."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from mcap_ros2._dynamic import generate_dynamic

from companion.camera import ros_msgs
from companion.domain import CameraIntrinsics
from companion.errors import RecordingError


def cdr_round_trip(schema: str, msg: dict[str, Any]) -> Any:
    data = ros_msgs.encode_ros2(schema, ros_msgs.MSGDEFS[schema], msg)
    return generate_dynamic(schema, ros_msgs.MSGDEFS[schema])[schema](data)


shapes = st.tuples(st.integers(1, 12), st.integers(1, 12))


@settings(max_examples=60, deadline=None)
@given(img=hnp.arrays(np.uint8, shapes.map(lambda s: (*s, 3))), enc=st.sampled_from(["rgb8", "bgr8"]))
def test_colour_survives_encoding_exactly(img: np.ndarray, enc: str) -> None:
    msg = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(img, enc, 5, "cam"))
    assert msg.encoding == enc and msg.width == img.shape[1] and msg.height == img.shape[0]
    assert np.array_equal(ros_msgs.color_from_image(msg, "t"), img)


@settings(max_examples=60, deadline=None)
@given(d=hnp.arrays(np.float32, shapes, elements=st.floats(0.0, 60.0, width=32)))
def test_32fc1_depth_is_bit_exact_and_16uc1_within_half_a_millimetre(d: np.ndarray) -> None:
    m32 = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(d, "32FC1", 0, "c"))
    assert np.array_equal(ros_msgs.depth_from_image(m32, "t"), d)
    m16 = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(d, "16UC1", 0, "c"))
    got = ros_msgs.depth_from_image(m16, "t")
    assert got.dtype == np.float32 and np.all(np.abs(got - d) <= 0.0005 + 1e-5)


def test_non_finite_depth_becomes_no_data() -> None:
    d = np.array([[np.nan, np.inf, 1.25, -np.inf]], np.float32)
    m = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(d, "32FC1", 0, "c"))
    assert ros_msgs.depth_from_image(m, "t").tolist() == [[0.0, 0.0, 1.25, 0.0]]
    m16 = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(d, "16UC1", 0, "c"))
    assert ros_msgs.depth_from_image(m16, "t").tolist() == [[0.0, 0.0, 1.25, 0.0]]


def test_16uc1_clips_depth_beyond_its_range() -> None:
    d = np.array([[70.0]], np.float32)
    m = cdr_round_trip(ros_msgs.IMAGE, ros_msgs.image_msg(d, "16UC1", 0, "c"))
    assert ros_msgs.depth_from_image(m, "t")[0, 0] == pytest.approx(65.535)


def test_big_endian_and_padded_rows_decode() -> None:
    depth_mm = np.array([[1, 2, 3], [400, 500, 65535]], dtype=">u2")
    row_bytes = depth_mm.tobytes()
    padded = b"".join(row_bytes[i * 6:(i + 1) * 6] + b"\xff\xff" for i in range(2))  # step 8 > 6
    msg = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "c"}, "height": 2, "width": 3,
           "encoding": "16UC1", "is_bigendian": 1, "step": 8, "data": padded}
    got = ros_msgs.depth_from_image(cdr_round_trip(ros_msgs.IMAGE, msg), "t")
    assert np.allclose(got, depth_mm.astype(np.float32) / 1000.0)


def test_short_image_data_names_the_sizes() -> None:
    msg = ros_msgs.image_msg(np.zeros((4, 4, 3), np.uint8), "rgb8", 0, "c") | {"data": b"\x00" * 10}
    with pytest.raises(RecordingError, match="10 bytes, expected 4 rows of 12"):
        ros_msgs.color_from_image(cdr_round_trip(ros_msgs.IMAGE, msg), "topic /x")


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_colour_decodes(fmt: str) -> None:
    img = np.zeros((16, 24, 3), np.uint8)
    img[:, :12] = (10, 100, 200)
    m = cdr_round_trip(ros_msgs.COMPRESSED_IMAGE, ros_msgs.compressed_msg(img, fmt, 0, "c"))
    got = ros_msgs.color_from_compressed(m, "t")
    if fmt == "png":
        assert np.array_equal(got, img)
    else:
        assert np.mean(np.abs(got.astype(int) - img.astype(int))) < 4


def test_corrupt_compressed_colour_is_a_recording_error() -> None:
    header = {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}
    m = cdr_round_trip(ros_msgs.COMPRESSED_IMAGE, {"header": header, "format": "jpeg", "data": b"not a jpeg"})
    with pytest.raises(RecordingError, match="cannot be decoded"):
        ros_msgs.color_from_compressed(m, "t")


@settings(max_examples=40, deadline=None)
@given(fx=st.floats(1.0, 5000.0), fy=st.floats(1.0, 5000.0), cx=st.floats(-100, 1696),
       cy=st.floats(-100, 960), dist=st.one_of(st.just(()), st.tuples(*[st.floats(-1, 1)] * 5)),
       t_ns=st.integers(0, 2**31 * 10**9 - 1))
def test_camera_info_round_trips_intrinsics_and_stamp(fx: float, fy: float, cx: float, cy: float,
                                                      dist: tuple[float, ...], t_ns: int) -> None:
    K = CameraIntrinsics(848, 480, fx, fy, cx, cy, dist if any(d != 0 for d in dist) else ())
    m = cdr_round_trip(ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(K, t_ns, "cam"))
    assert ros_msgs.intrinsics_from_camera_info(m, "t") == K
    assert ros_msgs.stamp_ns(m) == t_ns


def test_unsupported_encodings_are_refused_with_the_supported_list() -> None:
    with pytest.raises(RecordingError, match="supported: rgb8, bgr8, 16UC1, 32FC1"):
        ros_msgs.image_msg(np.zeros((2, 2), np.float32), "mono8", 0, "c")
    m = ros_msgs.image_msg(np.zeros((2, 2, 3), np.uint8), "rgb8", 0, "c") | {"encoding": "bayer_rggb8"}
    with pytest.raises(RecordingError, match="bayer_rggb8"):
        ros_msgs.color_from_image(cdr_round_trip(ros_msgs.IMAGE, m), "t")
    with pytest.raises(RecordingError, match="unsupported compressed format 'tiff'"):
        ros_msgs.compressed_msg(np.zeros((2, 2, 3), np.uint8), "tiff", 0, "c")


def test_a_stamp_beyond_the_int32_seconds_of_ros_time_is_a_recording_error() -> None:
    K = CameraIntrinsics(8, 8, 1.0, 1.0, 4.0, 4.0)
    with pytest.raises(RecordingError, match="cannot encode a sensor_msgs/msg/CameraInfo"):
        ros_msgs.encode_ros2(ros_msgs.CAMERA_INFO, ros_msgs.MSGDEFS[ros_msgs.CAMERA_INFO],
                             ros_msgs.camera_info_msg(K, 2**31 * 10**9, "c"))


@pytest.mark.parametrize("d", [(0.1, -0.05, 0.001, 0.002), (0.1, -0.05, 0.001, 0.002, 0.01),
                               (0.1, -0.05, 0.001, 0.002, 0.01, 0.001, 0.0, 0.0)])
def test_camera_info_distortion_round_trips_through_its_named_model(d: tuple[float, ...]) -> None:
    K = CameraIntrinsics(848, 480, 420.0, 421.0, 424.0, 240.0, d)
    msg = cdr_round_trip(ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(K, 5, "cam"))
    assert msg.distortion_model == ("rational_polynomial" if len(d) == 8 else "plumb_bob")
    got = ros_msgs.intrinsics_from_camera_info(msg, "t")
    assert got.distortion[: len(d)] == pytest.approx(d) and not any(got.distortion[len(d):])


@pytest.mark.parametrize(("model", "d", "why"), [
    ("equidistant", (-0.01, 0.02, -0.005, 0.001), "distortion_model 'equidistant' is not supported"),
    ("plumb_bob", (0.1, 0.2, 0.3), "D has 3 coefficients"),
])
def test_camera_info_of_a_model_opencv_would_misread_is_refused(model: str, d: tuple[float, ...], why: str) -> None:
    msg = ros_msgs.camera_info_msg(CameraIntrinsics(848, 800, 286.0, 286.0, 424.0, 400.0), 5, "fisheye")
    msg |= {"distortion_model": model, "d": list(d)}
    with pytest.raises(RecordingError, match=why):
        ros_msgs.intrinsics_from_camera_info(cdr_round_trip(ros_msgs.CAMERA_INFO, msg), "f.mcap: topic /info")
    msg |= {"d": [0.0] * len(d)}  # without distortion the model does not matter
    assert ros_msgs.intrinsics_from_camera_info(cdr_round_trip(ros_msgs.CAMERA_INFO, msg), "f").distortion == ()


@pytest.mark.parametrize(("i", "v"), [(0, math.inf), (0, 1e12), (4, math.inf), (2, math.nan), (5, -math.inf)])
def test_camera_info_with_an_infinite_or_absurd_k_is_refused_not_flown_on(i: int, v: float) -> None:
    """fx = inf (or 1e12) passed the positive check and gave a sleeve pose 0.4 m and 120 deg off that looked
    valid; fx = fy = inf raised on every frame."""
    m = ros_msgs.camera_info_msg(CameraIntrinsics(848, 480, 420.0, 421.0, 424.0, 240.0), 5, "c")
    k = list(m["k"])
    k[i] = v
    m["k"] = k
    with pytest.raises(RecordingError, match=r"camera info is not usable: (focal lengths|principal point)"):
        ros_msgs.intrinsics_from_camera_info(cdr_round_trip(ros_msgs.CAMERA_INFO, m), "f.mcap: topic /info")
