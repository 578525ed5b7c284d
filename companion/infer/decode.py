"""Letterbox, decoding of the YOLOv8-OBB output layout and rotated NMS. Pure numpy (+ OpenCV resize).

Output layout (ultralytics YOLOv8-OBB export): ``(1, 4 + nc + 1, N)``: rows cx, cy, w, h in input pixels,
then ``nc`` class scores (already sigmoid), then the angle in radians (angle of side ``w``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from companion.domain import PIXEL_CENTRE, OrientedBox
from companion.infer.rotated_iou import rotated_iou

__all__ = [
    "Letterbox",
    "decode_obb",
    "letterbox",
    "letterbox_params",
    "preprocess",
    "rotated_nms",
    "to_oriented_boxes",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Letterbox:
    """Mapping between original image pixels and network input pixels.

    Two conventions meet here. ``OrientedBox`` (and the intrinsics, OpenCV's) puts pixel i's centre at i. The
    network works in continuous image coordinates, as ultralytics trains and exports it: the image spans
    [0, W], pixel i's centre is at i + 0.5, and the resize scales those coordinates exactly (pixel edges to
    pixel edges). So x_in = (x + 0.5) * scale_x + pad_x, and back x = (x_in - pad_x) / scale_x - 0.5: without the
    half pixel a box lands 0.5 * (1 / scale - 1) px off, and a model trained on such mapped labels learns
    an offset that depends on how its crops were flipped."""

    scale: float
    pad_x: float
    pad_y: float
    new_w: int
    new_h: int
    in_w: int
    in_h: int
    scale_x: float  # what the resize does to each axis: new_w / src_w, new_h / src_h (848x480 -> 640x362:
    scale_y: float  # 0.75472 and 0.75417; ``scale`` alone would put the bottom rows 0.26 px off)

    def to_input(self, x_px: float, y_px: float) -> tuple[float, float]:
        """An original-image point (pixel centres at integers) in network input coordinates (continuous)."""
        return ((x_px + PIXEL_CENTRE) * self.scale_x + self.pad_x,
                (y_px + PIXEL_CENTRE) * self.scale_y + self.pad_y)

    def to_image(self, x_in: float, y_in: float) -> tuple[float, float]:
        """The inverse of ``to_input``."""
        return ((x_in - self.pad_x) / self.scale_x - PIXEL_CENTRE, (y_in - self.pad_y) / self.scale_y - PIXEL_CENTRE)


def letterbox_params(src_w: int, src_h: int, in_w: int, in_h: int) -> Letterbox:
    """Ultralytics' rule (``LetterBox(auto=False, center=True)``): uniform scale, centred, pad 114."""
    r = min(in_w / src_w, in_h / src_h)
    new_w, new_h = round(src_w * r), round(src_h * r)
    dw, dh = (in_w - new_w) / 2, (in_h - new_h) / 2
    left = round(dw - 0.1)
    top = round(dh - 0.1)
    return Letterbox(r, float(left), float(top), new_w, new_h, in_w, in_h, new_w / src_w, new_h / src_h)


def letterbox(img: U8, in_w: int, in_h: int, pad_value: int = 114) -> tuple[U8, Letterbox]:
    h, w = img.shape[:2]
    lb = letterbox_params(w, h, in_w, in_h)
    if (lb.new_w, lb.new_h) != (w, h):
        img = np.asarray(cv2.resize(img, (lb.new_w, lb.new_h), interpolation=cv2.INTER_LINEAR), np.uint8)
    top, left = int(lb.pad_y), int(lb.pad_x)
    bottom, right = in_h - lb.new_h - top, in_w - lb.new_w - left
    out = np.asarray(
        cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(pad_value,) * 3),
        dtype=np.uint8,
    )
    return out, lb


def preprocess(color_bgr: U8, in_w: int, in_h: int) -> tuple[F32, Letterbox]:
    """BGR uint8 (H, W, 3) -> letterboxed RGB float32 NCHW in [0, 1], and the mapping."""
    img, lb = letterbox(color_bgr, in_w, in_h)
    x = img[:, :, ::-1].transpose(2, 0, 1)[None].astype(np.float32) * (1.0 / 255.0)
    return np.ascontiguousarray(x), lb


def decode_obb(
    raw: npt.ArrayLike, num_classes: int, class_id: int, score_threshold: float, max_candidates: int = 300
) -> F64:
    """(1, 4 + nc + 1, N) -> (K, 6) rows (cx, cy, w, h, angle_rad, score) of ``class_id`` above threshold,
    sorted by descending score (at most ``max_candidates``)."""
    out = np.asarray(raw)
    if out.ndim == 3:
        out = out[0]
    if out.ndim != 2 or out.shape[0] != 4 + num_classes + 1:
        raise ValueError(f"expected (1, {4 + num_classes + 1}, N), got {np.asarray(raw).shape}")
    scores = out[4 + class_id].astype(np.float64)
    # a candidate with a non-finite box or angle (an overflowing model) is no detection, nor is one with no
    # size (the head's side distances can sum below zero): it would take part in NMS (IoU uses |area|) and
    # suppress its valid twin before being dropped
    box = out[[0, 1, 2, 3, 4 + num_classes]].astype(np.float64)
    finite = np.isfinite(box).all(axis=0) & (box[2] > 0) & (box[3] > 0)
    keep = np.nonzero((scores >= score_threshold) & finite)[0]
    if keep.size == 0:
        return np.zeros((0, 6), dtype=np.float64)
    if num_classes > 1:  # a candidate belongs to class_id only when that class is its best
        best = np.argmax(out[4 : 4 + num_classes, keep], axis=0)
        keep = keep[best == class_id]
    order = keep[np.argsort(-scores[keep], kind="stable")][:max_candidates]
    o = out[:, order].astype(np.float64)
    return np.stack([o[0], o[1], o[2], o[3], o[4 + num_classes], scores[order]], axis=1)


def rotated_nms(dets: F64, iou_threshold: float, max_detections: int = 1000) -> F64:
    """Greedy NMS with exact rotated IoU on (K, 6) detections; returns the kept rows, best first."""
    if len(dets) == 0:
        return dets.reshape(0, 6)
    order = np.argsort(-dets[:, 5], kind="stable")
    d = dets[order]
    radius = np.hypot(d[:, 2], d[:, 3]) / 2
    kept: list[int] = []
    suppressed = np.zeros(len(d), dtype=bool)
    for i in range(len(d)):
        if suppressed[i]:
            continue
        kept.append(i)
        if len(kept) >= max_detections:
            break
        rest = np.nonzero(~suppressed[i + 1 :])[0] + i + 1
        if rest.size == 0:
            continue
        near = rest[np.hypot(d[rest, 0] - d[i, 0], d[rest, 1] - d[i, 1]) < radius[rest] + radius[i]]
        for j in near:
            if rotated_iou(d[i, :5], d[j, :5]) > iou_threshold:
                suppressed[j] = True
    return d[kept]


def to_oriented_boxes(dets: F64, lb: Letterbox) -> list[OrientedBox]:
    """Map (K, 6) detections from network input pixels back to the original image; DESIGN.md convention."""
    boxes = []
    for cx, cy, w, h, a, s in dets:
        ox, oy = lb.to_image(cx, cy)
        if not (math.isfinite(ox) and math.isfinite(oy) and w > 0 and h > 0):
            continue
        boxes.append(OrientedBox.from_sides(ox, oy, w / lb.scale, h / lb.scale, float(a), float(s)))
    return boxes
