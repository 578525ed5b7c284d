"""Letterbox, decoding of a known raw YOLOv8-OBB tensor, rotated IoU and NMS (pure numpy runtime code)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.infer.decode import (
    decode_obb,
    letterbox,
    letterbox_params,
    preprocess,
    rotated_nms,
    to_oriented_boxes,
)
from companion.infer.rotated_iou import rotated_iou, rotated_iou_matrix


def test_letterbox_of_the_d455_frame_follows_the_ultralytics_rule() -> None:
    lb = letterbox_params(848, 480, 640, 384)
    assert lb.scale == pytest.approx(640 / 848)
    assert (lb.new_w, lb.new_h) == (640, 362)
    assert (lb.pad_x, lb.pad_y) == (0.0, 11.0)
    img = np.full((480, 848, 3), 7, np.uint8)
    out, _ = letterbox(img, 640, 384)
    assert out.shape == (384, 640, 3)
    assert (out[:11] == 114).all() and (out[-11:] == 114).all() and (out[11:-11] == 7).all()


def test_preprocess_gives_rgb_nchw_float_in_unit_range() -> None:
    img = np.zeros((480, 848, 3), np.uint8)
    img[..., 0] = 255  # blue in BGR
    x, _ = preprocess(img, 640, 384)
    assert x.shape == (1, 3, 384, 640) and x.dtype == np.float32
    assert x[0, 2, 100, 100] == pytest.approx(1.0)  # blue is the last RGB channel
    assert x[0, 0, 100, 100] == pytest.approx(0.0)
    assert x[0, 0, 0, 0] == pytest.approx(114 / 255)


def _raw(rows: list[tuple[float, float, float, float, float, float]], n: int = 20) -> np.ndarray:
    out = np.zeros((1, 6, n), np.float32)
    for i, r in enumerate(rows):
        out[0, :, i] = r  # cx, cy, w, h, score, angle
    return out


def test_decoding_a_known_raw_tensor_gives_known_boxes_in_original_pixels() -> None:
    raw = _raw(
        [
            (320.0, 203.0, 60.0, 6.0, 0.9, 0.25),
            (100.0, 100.0, 4.0, 40.0, 0.6, 0.1),
            (500.0, 300.0, 30.0, 5.0, 0.2, 0.0),
        ]
    )
    dets = decode_obb(raw, num_classes=1, class_id=0, score_threshold=0.35)
    assert dets.shape == (2, 6)
    lb = letterbox_params(848, 480, 640, 384)
    boxes = to_oriented_boxes(rotated_nms(dets, 0.5), lb)
    s = 848 / 640
    b0, b1 = boxes
    assert b0.score == pytest.approx(0.9)
    # network coordinates are continuous (pixel i's centre at i + 0.5), OrientedBox's at i: half a pixel back
    assert (b0.cx_px, b0.cy_px) == pytest.approx((320 * s - 0.5, (203 - 11) * 480 / 362 - 0.5), abs=1e-3)
    assert (b0.length_px, b0.width_px, b0.angle_rad) == pytest.approx((60 * s, 6 * s, 0.25), abs=1e-4)
    # w < h: the long side becomes the length and the angle turns by 90 degrees, normalised to [-pi/2, pi/2)
    assert (b1.length_px, b1.width_px) == pytest.approx((40 * s, 4 * s), abs=1e-4)
    assert b1.angle_rad == pytest.approx(0.1 + math.pi / 2 - math.pi, abs=1e-6)


def test_decoding_picks_the_configured_class_of_a_multi_class_model() -> None:
    out = np.zeros((1, 4 + 3 + 1, 4), np.float32)
    out[0, :4, :] = [[10], [10], [20], [4]]
    out[0, 4:7, 0] = [0.9, 0.1, 0.1]  # class 0
    out[0, 4:7, 1] = [0.5, 0.8, 0.1]  # class 1 wins although class 0 scores 0.5
    dets = decode_obb(out, num_classes=3, class_id=0, score_threshold=0.35)
    assert len(dets) == 1 and dets[0, 5] == pytest.approx(0.9)


def test_nms_keeps_the_best_of_overlapping_boxes_and_separate_thin_neighbours() -> None:
    dets = np.array(
        [
            [100, 100, 60, 6, 0.3, 0.7],
            [101, 100, 60, 6, 0.3, 0.9],  # best of the cluster
            [100, 101, 58, 6, 0.32, 0.8],
            [100, 112, 60, 6, 0.3, 0.6],  # parallel, 12 px away: no overlap, kept
            [300, 300, 20, 5, 0.0, 0.5],
        ],
        dtype=np.float64,
    )
    kept = rotated_nms(dets, 0.5)
    assert [round(float(k), 2) for k in kept[:, 5]] == [0.9, 0.6, 0.5]


def test_rotated_iou_of_known_configurations() -> None:
    a = (0.0, 0.0, 10.0, 2.0, 0.0)
    assert rotated_iou(a, a) == pytest.approx(1.0)
    assert rotated_iou(a, (5.0, 0.0, 10.0, 2.0, 0.0)) == pytest.approx(1 / 3)
    assert rotated_iou(a, (0.0, 0.0, 2.0, 10.0, math.pi / 2)) == pytest.approx(1.0, abs=1e-5)
    assert rotated_iou(a, (0.0, 0.0, 10.0, 2.0, math.pi / 2)) == pytest.approx(4 / 36, abs=1e-5)
    assert rotated_iou(a, (50.0, 0.0, 10.0, 2.0, 0.0)) == 0.0
    m = rotated_iou_matrix([a, (5.0, 0.0, 10.0, 2.0, 0.0)], [a])
    assert m[:, 0] == pytest.approx([1.0, 1 / 3])


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-50, 50),
    cy=st.floats(-50, 50),
    w=st.floats(1, 80),
    h=st.floats(1, 80),
    a=st.floats(-3.2, 3.2),
    dx=st.floats(-20, 20),
    da=st.floats(-1, 1),
)
def test_rotated_iou_is_symmetric_bounded_and_invariant_to_the_equivalent_form(
    cx: float, cy: float, w: float, h: float, a: float, dx: float, da: float
) -> None:
    b1 = (cx, cy, w, h, a)
    b2 = (cx + dx, cy, w * 0.8, h, a + da)
    i12 = rotated_iou(b1, b2)
    assert 0.0 <= i12 <= 1.0 + 1e-9
    assert i12 == pytest.approx(rotated_iou(b2, b1), abs=1e-4)
    assert rotated_iou(b1, (cx, cy, h, w, a + math.pi / 2)) == pytest.approx(1.0, abs=1e-3)
    assert rotated_iou(b1, (cx, cy, w, h, a + math.pi)) == pytest.approx(1.0, abs=1e-3)


def test_decoding_rejects_a_tensor_of_the_wrong_layout() -> None:
    with pytest.raises(ValueError, match=r"expected \(1, 6, N\)"):
        decode_obb(np.zeros((1, 7, 10), np.float32), num_classes=1, class_id=0, score_threshold=0.1)


def test_the_letterbox_maps_pixel_centres_the_way_opencv_resizes_the_image() -> None:
    """A block's intensity centroid: OrientedBox convention (pixel i at i) in the image, continuous (pixel i at
    i + 0.5) in the letterboxed input; ``to_input`` must land where cv2.resize put the block."""
    img = np.zeros((480, 848, 3), np.uint8)
    img[200:211, 101:141] = 255  # columns 101..140, rows 200..210
    x_img, y_img = (101 + 140) / 2, (200 + 210) / 2
    out, lb = letterbox(img, 640, 384)
    g = out[..., 0].astype(np.float64) - 114.0 * (out[..., 0] == 114)  # the padding is not the block
    g[g < 0] = 0
    ys, xs = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    x_in, y_in = (g * (xs + 0.5)).sum() / g.sum(), (g * (ys + 0.5)).sum() / g.sum()
    assert lb.to_input(x_img, y_img) == pytest.approx((x_in, y_in), abs=0.06)
    assert lb.to_image(x_in, y_in) == pytest.approx((x_img, y_img), abs=0.08)
    # without the half pixel the centre would be this far off, in input pixels
    assert abs(x_img * lb.scale + lb.pad_x - x_in) > 0.3


def test_a_candidate_without_size_does_not_suppress_its_valid_twin() -> None:
    """The head's side distances can sum below zero: a top-scoring box with h -4 overlapped its h +4 twin
    with IoU 1 in NMS (|area|), suppressed it, and was then dropped itself: the sleeve was lost."""
    from companion.infer.decode import letterbox_params

    raw = np.zeros((1, 6, 3), np.float32)
    raw[0, :, 0] = [320, 192, 60, -4, 0.90, 0.3]
    raw[0, :, 1] = [320, 192, 60, 4, 0.80, 0.3]
    raw[0, :, 2] = [100, 100, 0, 5, 0.95, 0.0]  # zero length
    d = decode_obb(raw, 1, 0, 0.35)
    assert d.shape[0] == 1 and d[0, 3] == pytest.approx(4.0)
    boxes = to_oriented_boxes(rotated_nms(d, 0.5, 20), letterbox_params(848, 480, 640, 384))
    assert len(boxes) == 1 and boxes[0].score == pytest.approx(0.8)
