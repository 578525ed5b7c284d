"""Exact rotated-rectangle IoU (Sutherland-Hodgman clipping of the two convex quadrilaterals).

Boxes are arrays of (cx, cy, w, h, angle_rad) where side ``w`` points along (cos angle, sin angle).
Exact IoU is used both for NMS and for evaluation: a splicing sleeve is a long thin box, and the Gaussian
ProbIoU over-rates the overlap of thin boxes that are side by side, so NMS with it would merge them.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["box_corners", "rotated_iou", "rotated_iou_matrix"]

F64 = npt.NDArray[np.float64]


def _corners1(b: npt.ArrayLike) -> list[tuple[float, float]]:
    cx, cy, w, h, a = (float(v) for v in np.asarray(b, dtype=np.float64)[:5])
    c, s = math.cos(a), math.sin(a)
    ux, uy = c * w / 2, s * w / 2
    vx, vy = -s * h / 2, c * h / 2
    return [
        (cx - ux - vx, cy - uy - vy),
        (cx + ux - vx, cy + uy - vy),
        (cx + ux + vx, cy + uy + vy),
        (cx - ux + vx, cy - uy + vy),
    ]


def _area(poly: list[tuple[float, float]]) -> float:
    n = len(poly)
    acc = 0.0
    for i in range(n):
        x0, y0 = poly[i]
        x1, y1 = poly[(i + 1) % n]
        acc += x0 * y1 - x1 * y0
    return abs(acc) / 2.0


def _clip(
    subject: list[tuple[float, float]], clipper: list[tuple[float, float]]
) -> list[tuple[float, float]]:
    """Sutherland-Hodgman: ``subject`` clipped by the convex, counter-clockwise ``clipper``."""
    out = subject
    n = len(clipper)
    for i in range(n):
        if not out:
            break
        ax, ay = clipper[i]
        bx, by = clipper[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        inp = out
        out = []
        m = len(inp)
        for j in range(m):
            px, py = inp[j]
            qx, qy = inp[(j + 1) % m]
            sp = ex * (py - ay) - ey * (px - ax)
            sq = ex * (qy - ay) - ey * (qx - ax)
            if sp >= 0:
                out.append((px, py))
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((px + t * (qx - px), py + t * (qy - py)))
    return out


def _ccw(poly: list[tuple[float, float]]) -> list[tuple[float, float]]:
    n = len(poly)
    acc = sum(poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n))
    return poly if acc >= 0 else poly[::-1]


def rotated_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """IoU of two rotated boxes (cx, cy, w, h, angle_rad), by exact convex polygon clipping.

    (``cv2.rotatedRectangleIntersection`` drops vertices for thin, nearly nested rectangles, which is exactly
    the sleeve case, so it is not used.)
    """
    pa, pb = _ccw(_corners1(a)), _ccw(_corners1(b))
    area_a, area_b = _area(pa), _area(pb)
    if area_a <= 0 or area_b <= 0:
        return 0.0
    inter_poly = _clip(pa, pb)
    inter = _area(inter_poly) if len(inter_poly) >= 3 else 0.0
    union = area_a + area_b - inter
    return float(min(max(inter / union, 0.0), 1.0)) if union > 0 else 0.0


def box_corners(boxes: npt.ArrayLike) -> F64:
    """(N, 5) boxes -> (N, 4, 2) corners."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(b[:, 4]), np.sin(b[:, 4])
    ux = np.stack([c, s], -1) * (b[:, 2:3] / 2)
    uy = np.stack([-s, c], -1) * (b[:, 3:4] / 2)
    ctr = b[:, :2]
    return np.stack([ctr - ux - uy, ctr + ux - uy, ctr + ux + uy, ctr - ux + uy], 1)


def rotated_iou_matrix(a: npt.ArrayLike, b: npt.ArrayLike) -> F64:
    """(N, 5) x (M, 5) -> (N, M) exact IoU; pairs whose circumcircles do not meet are skipped (IoU 0)."""
    A = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    B = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    out = np.zeros((len(A), len(B)), dtype=np.float64)
    if len(A) == 0 or len(B) == 0:
        return out
    ra = np.hypot(A[:, 2], A[:, 3]) / 2
    rb = np.hypot(B[:, 2], B[:, 3]) / 2
    d = np.hypot(A[:, None, 0] - B[None, :, 0], A[:, None, 1] - B[None, :, 1])
    near = d < (ra[:, None] + rb[None, :])
    for i, j in zip(*np.nonzero(near), strict=True):
        out[i, j] = rotated_iou(A[i], B[j])
    return out
