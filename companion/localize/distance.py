"""Distance to the sleeve along the optical axis (paper eq. 11, "linear nearest-neighbour averaging").

Depth is sampled at the nearest pixels of the sleeve axis through the fine box centre, within +/- sigma/2
pixels of the centre with sigma = length_px / 10 (eq. 11), on the axis and on the parallel lines up to
``across_frac`` of the box width either side of it (more samples against the D455's per-pixel noise; 0 gives
exactly the paper's single line). Samples without data are skipped, outliers (beyond 3 scaled MADs of the
median, at least 5 mm + 0.2 %) dropped, and the rest averaged.

The samples lie on the sleeve's *surface*, which is nearer to the camera than its axis. Each sample is
moved to the axis: a ray through the axis meets the cylinder ``R / sin(ray, axis)`` before the axis, and a
sample at lateral offset ``u`` from it sees the surface ``sqrt(R^2 - u^2)`` above the axis level, so the axis
depth is ``Z_surface + sqrt(R^2 - u^2) * r_z / sin(ray, axis)``, with ``R`` half the diameter measured from
the box width at that depth and ``r_z`` the ray's optical-axis component. Without this the distance is short
by about the radius (3 cm for the paper's sleeve), which is more than the docking budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.config import LocalizationConfig
from companion.domain import CameraIntrinsics, OrientedBox

__all__ = ["SleeveDistance", "metres_per_px", "sleeve_distance"]


@dataclass(frozen=True)
class SleeveDistance:
    distance_m: float  # Z (optical axis) of the sleeve axis at the box centre
    surface_depth_m: float  # mean Z of the kept surface samples, uncorrected
    n_samples: int  # valid samples kept after outlier removal
    spread_m: float  # standard deviation of the kept samples
    radius_m: float  # the sleeve radius used for the surface-to-axis correction


def metres_per_px(intrinsics: CameraIntrinsics, depth_m: float, dir_x: float, dir_y: float) -> float:
    """Metric length of one pixel step in image direction (dir_x, dir_y) (unit) at depth ``depth_m``."""
    return depth_m * math.hypot(dir_x / intrinsics.fx_px, dir_y / intrinsics.fy_px)


def _median(a: npt.NDArray[np.floating]) -> float:
    n = a.shape[0]
    return float(np.partition(a, n // 2)[n // 2])


def sleeve_distance(depth_m: npt.NDArray[np.floating], box: OrientedBox, intrinsics: CameraIntrinsics,
                    cfg: LocalizationConfig, *, across_frac: float = 0.25, along_frac: float = 0.1,
                    correct_radius: bool = True) -> SleeveDistance | None:
    """Eq. 11 on ``box`` (the fine box); None when fewer than ``cfg.min_depth_samples`` samples are valid."""
    H, W = depth_m.shape
    if not all(math.isfinite(v) for v in (box.cx_px, box.cy_px, box.length_px, box.width_px, box.angle_rad)):
        return None
    ca, sa = math.cos(box.angle_rad), math.sin(box.angle_rad)
    half = max(along_frac * box.length_px / 2.0, 0.0)  # sigma / 2
    t = np.arange(math.ceil(-half), math.floor(half) + 1, dtype=np.float64)
    if t.size == 0:
        t = np.zeros(1)
    m = math.floor(max(across_frac * box.width_px, 0.0))
    uo = np.arange(-m, m + 1, dtype=np.float64)
    tt = np.tile(t, uo.size)
    uu = np.repeat(uo, t.size)
    xs = np.rint(box.cx_px + tt * ca - uu * sa).astype(np.intp)
    ys = np.rint(box.cy_px + tt * sa + uu * ca).astype(np.intp)
    ok = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    if not ok.all():
        xs, ys, uu = xs[ok], ys[ok], uu[ok]
    # nearest pixels of neighbouring samples can coincide (angles near 45 deg): count each pixel once
    lin = ys * W + xs
    order = np.argsort(lin, kind="stable")
    first = order[np.concatenate([[True], np.diff(lin[order]) != 0])] if lin.size > 1 else order
    xs, ys, uu = xs[first], ys[first], uu[first]
    d = np.asarray(depth_m[ys, xs], dtype=np.float64)
    with np.errstate(invalid="ignore"):
        good = (d > cfg.min_depth_m) & (d < cfg.max_depth_m)
    if int(np.count_nonzero(good)) < cfg.min_depth_samples:
        return None
    d, uu = d[good], uu[good]
    med = _median(d)
    mad = _median(np.abs(d - med))
    keep = np.abs(d - med) <= max(3.0 * 1.4826 * mad, 0.005 + 0.002 * med)
    d, uu = d[keep], uu[keep]
    n = int(d.size)
    if n < cfg.min_depth_samples:
        return None
    z_s = float(d.mean())
    spread = float(d.std())
    if not correct_radius:
        return SleeveDistance(z_s, z_s, n, spread, 0.0)
    # radius from the box width at this depth (across direction (-sa, ca))
    m_per_px_across = metres_per_px(intrinsics, z_s, -sa, ca)
    radius = 0.5 * box.width_px * m_per_px_across
    u_m = uu * m_per_px_across
    # sin of the angle between the viewing ray through the centre and the sleeve axis (camera frame)
    rx = (box.cx_px - intrinsics.cx_px) / intrinsics.fx_px
    ry = (box.cy_px - intrinsics.cy_px) / intrinsics.fy_px
    rn = math.sqrt(rx * rx + ry * ry + 1.0)
    rx, ry, rz = rx / rn, ry / rn, 1.0 / rn
    ax, ay = ca / intrinsics.fx_px, sa / intrinsics.fy_px  # axis direction at constant depth
    an = math.hypot(ax, ay)
    if not (an > 0.0 and math.isfinite(an)):  # (a NaN angle; finite, positive focal lengths give an > 0)
        return None
    ax, ay = ax / an, ay / an
    # |r x a| with a = (ax, ay, 0)
    sin_ra = math.sqrt((rz * ay) ** 2 + (rz * ax) ** 2 + (rx * ay - ry * ax) ** 2)
    sin_ra = max(sin_ra, 0.5)
    r_unit_z = rz
    lift = np.sqrt(np.maximum(radius * radius - u_m * u_m, 0.0)) * r_unit_z / sin_ra
    z_axis = float(np.mean(d + lift))
    return SleeveDistance(z_axis, z_s, n, spread, radius)
