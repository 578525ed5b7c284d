"""Pixel + depth -> camera -> body -> local NED (paper section 3.2, eq. 12-13), and one observation per frame.

- camera: OpenCV optical frame; a pixel (u, v) with depth Z (along the optical axis) is
  ``Z * ((u - cx) / fx, (v - cy) / fy, 1)`` after undistorting (u, v) when the intrinsics carry distortion;
- body (FRD): ``p_body = R_body_cam @ p_cam + t_body_cam_m`` (CameraConfig);
- NED: ``p_ned = R(q_ned_frd) @ p_body + p_ned_m`` (VehicleState at the frame time).

The sleeve's axis direction in NED comes from the fine box's two axis end points: their viewing rays are
intersected with the horizontal plane through the sleeve centre (a sleeve in service is horizontal, paper
section 3.2), which stays right however the camera is tilted; when a ray is nearly parallel to that plane the
end points are back-projected at the centre depth instead. The yaw is the heading of that direction modulo pi.

The sleeve's position is the midpoint of those two end points, not the ray through the box centre at the
axis depth (paper eq. 12): under perspective the middle of a sleeve's image is not the image of its middle
once the axis is inclined to the image plane, and the point on the centre ray lies on the axis but shifted
along it by about L^2 tan(tilt) / 4Z (0.8 mm per degree of pitch for a 0.6 m sleeve at 1 m; vehicle pitch
tilts the camera exactly along the axis once docked, and a steady wind means a steady pitch). The midpoint is
exact for a horizontal sleeve; where a ray is nearly parallel to the plane the centre ray is used as before.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import Config, LocalizationConfig
from companion.domain import CameraIntrinsics, OrientedBox, RGBDFrame, SleeveObservation, Vec3, VehicleState
from companion.geometry import quat_slerp, quat_to_matrix, wrap_half_pi
from companion.localize.distance import metres_per_px, sleeve_distance
from companion.localize.refine import refine_box

__all__ = [
    "AxisNed",
    "axis_ned",
    "axis_yaw_ned",
    "camera_to_ned",
    "depth_edges_px",
    "end_in_no_depth_band",
    "in_no_depth_band",
    "interpolate_vehicle_state",
    "no_depth_bands_px",
    "normalized_ray",
    "observe",
    "pixel_to_camera",
]

F64 = npt.NDArray[np.float64]


def normalized_ray(intrinsics: CameraIntrinsics, u_px: float, v_px: float) -> F64:
    """The camera-frame direction (x, y, 1) through pixel (u, v), undistorted when there is distortion."""
    if intrinsics.distortion and any(abs(c) > 0.0 for c in intrinsics.distortion):
        pts = np.array([[[u_px, v_px]]], dtype=np.float64)
        dist = np.asarray(intrinsics.distortion, dtype=np.float64)
        und = cv2.undistortPoints(pts, intrinsics.matrix(), dist)
        x, y = float(und[0, 0, 0]), float(und[0, 0, 1])
    else:
        x = (u_px - intrinsics.cx_px) / intrinsics.fx_px
        y = (v_px - intrinsics.cy_px) / intrinsics.fy_px
    return np.array([x, y, 1.0])


def pixel_to_camera(intrinsics: CameraIntrinsics, u_px: float, v_px: float, depth_m: float) -> F64:
    """The camera-frame point at pixel (u, v) with depth Z = ``depth_m`` along the optical axis."""
    return depth_m * normalized_ray(intrinsics, u_px, v_px)


def camera_to_ned(p_cam_m: npt.ArrayLike, R_body_cam: npt.ArrayLike, t_body_cam_m: npt.ArrayLike,
                  state: VehicleState) -> F64:
    """A camera-frame point into local NED through the mount and the vehicle pose."""
    p_body = np.asarray(R_body_cam, dtype=np.float64) @ np.asarray(p_cam_m, dtype=np.float64)
    p_body = p_body + np.asarray(t_body_cam_m, dtype=np.float64)
    return quat_to_matrix(state.q_ned_frd) @ p_body + np.asarray(state.p_ned_m, dtype=np.float64)


def _camera_pose(R_body_cam: npt.ArrayLike, t_body_cam_m: npt.ArrayLike, state: VehicleState
                 ) -> tuple[F64, F64]:
    R_ned_body = quat_to_matrix(state.q_ned_frd)
    R_ned_cam = R_ned_body @ np.asarray(R_body_cam, dtype=np.float64)
    o = R_ned_body @ np.asarray(t_body_cam_m, dtype=np.float64) + np.asarray(state.p_ned_m, dtype=np.float64)
    return R_ned_cam, o


@dataclass(frozen=True)
class AxisNed:
    """The sleeve axis in NED from a fine box's two axis end points (``axis_ned``).

    ``mid_ned_m`` is the midpoint of the two end points when both rays met the horizontal plane through the
    sleeve centre (the exact centre of a horizontal sleeve under perspective), None when a ray is nearly
    parallel to that plane (the end points were back-projected at the centre depth instead)."""

    yaw_rad: float
    length_m: float
    mid_ned_m: Vec3 | None


def axis_ned(intrinsics: CameraIntrinsics, box: OrientedBox, centre_cam_m: F64, R_ned_cam: F64,
             o_ned_m: F64) -> AxisNed:
    """The sleeve axis (yaw modulo pi in [-pi/2, pi/2), length, midpoint) from the box's axis end points."""
    centre_ned = R_ned_cam @ centre_cam_m + o_ned_m
    ends = []
    on_plane = True
    for u, v in box.axis_endpoints_px():
        d = R_ned_cam @ normalized_ray(intrinsics, u, v)
        if abs(d[2]) > 0.1 * float(np.linalg.norm(d)):
            s = (centre_ned[2] - o_ned_m[2]) / d[2]
            if s > 0:
                ends.append(o_ned_m + s * d)
                continue
        on_plane = False
        ends.append(R_ned_cam @ (float(centre_cam_m[2]) * normalized_ray(intrinsics, u, v)) + o_ned_m)
    e = ends[1] - ends[0]
    yaw = wrap_half_pi(math.atan2(float(e[1]), float(e[0])))
    m = (ends[0] + ends[1]) / 2.0
    mid: Vec3 | None = (float(m[0]), float(m[1]), float(m[2])) if on_plane else None
    return AxisNed(yaw, float(np.linalg.norm(e)), mid)


def axis_yaw_ned(intrinsics: CameraIntrinsics, box: OrientedBox, centre_cam_m: F64, R_ned_cam: F64,
                 o_ned_m: F64) -> tuple[float, float]:
    """(yaw_rad modulo pi in [-pi/2, pi/2), length_m) of the sleeve axis from the box's axis end points."""
    a = axis_ned(intrinsics, box, centre_cam_m, R_ned_cam, o_ned_m)
    return a.yaw_rad, a.length_m


BORDER_MARGIN_PX = 2.0  # a box this close to the image edge is taken as cut by it


def no_depth_bands_px(depth_m: npt.NDArray[np.floating], min_depth_m: float, max_depth_m: float
                      ) -> tuple[int, int, int, int] | None:
    """(left, top, right, bottom): how many image columns / rows next to each edge hold no valid depth at
    all, the band where aligned depth has no data (the colour camera sees wider than the depth camera);
    None when no pixel has valid depth."""
    with np.errstate(invalid="ignore"):
        valid = (depth_m > min_depth_m) & (depth_m < max_depth_m)
    cols, rows = np.flatnonzero(valid.any(axis=0)), np.flatnonzero(valid.any(axis=1))
    if cols.size == 0:
        return None
    H, W = depth_m.shape
    return int(cols[0]), int(rows[0]), int(W - 1 - cols[-1]), int(H - 1 - rows[-1])


def _far_depth(depth_m: npt.NDArray[np.floating], col: int, min_depth_m: float, max_depth_m: float) -> float | None:
    """The farthest valid depth in one column, None when it has none."""
    a = np.asarray(depth_m[:, col], dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = (a > min_depth_m) & (a < max_depth_m)
    return float(a[ok].max()) if ok.any() else None


def depth_edges_px(depth_m: npt.NDArray[np.floating], intrinsics: CameraIntrinsics, loc: LocalizationConfig,
                   depth_at_m: float, cap: bool = True) -> tuple[float, float, float, float] | None:
    """(u_left, v_top, u_right, v_bottom): where the depth camera stops seeing a surface ``depth_at_m`` away,
    in colour pixel-centre coordinates (the image itself spans -0.5 .. W - 0.5); None when no pixel has
    valid depth.

    Aligned depth has no data in bands along the colour image's edges (``no_depth_bands_px`` measures them
    as whole columns / rows without depth). A stereo camera's left band (the left imager is the reference;
    the right one, ``stereo_baseline_m`` to its right, cannot see there) is ``fx * (B - t) / Z`` wider for a
    surface Z away, and its right edge ``fx * t / Z`` nearer, with the colour camera ``t =
    depth_to_color_x_m`` right of the left imager (D455: B 95 mm, t 59 mm). The measured bands belong to the
    farthest surface in their first column with depth, so each edge is moved from there to ``depth_at_m``
    (never narrower than the band at that depth). A band wider than the narrowest depth field of view
    allows (``depth_min_fov_deg``, at ``min_depth_m``) is not the camera's but a frame with depth on few
    surfaces (far ground, only the sleeve itself): with ``cap`` it is capped there."""
    bands = no_depth_bands_px(depth_m, loc.min_depth_m, loc.max_depth_m)
    if bands is None:
        return None
    left, top, right, bottom = bands
    H, W = depth_m.shape
    K = intrinsics
    z = max(float(depth_at_m), 1e-3)
    c_l = max(0.0, loc.stereo_baseline_m - loc.depth_to_color_x_m)
    c_r = max(0.0, loc.depth_to_color_x_m)
    u_left, u_right = -0.5, W - 0.5
    v_top, v_bottom = -0.5, H - 0.5
    if left:
        zf = _far_depth(depth_m, left, loc.min_depth_m, loc.max_depth_m) or z
        u_left = left - 0.5 + max(0.0, K.fx_px * c_l * (1.0 / z - 1.0 / zf))
    if right:
        zf = _far_depth(depth_m, W - 1 - right, loc.min_depth_m, loc.max_depth_m) or z
        u_right = W - 0.5 - right - max(0.0, K.fx_px * c_r * (1.0 / z - 1.0 / zf))
    if top:
        v_top = top - 0.5
    if bottom:
        v_bottom = H - 0.5 - bottom
    if not cap:
        return u_left, v_top, u_right, v_bottom
    # the widest bands the camera's field of view allows (at this depth)
    th = math.tan(math.radians(loc.depth_min_fov_deg[0]) / 2.0)
    tv = math.tan(math.radians(loc.depth_min_fov_deg[1]) / 2.0)
    u_left = min(u_left, max(-0.5, K.cx_px + K.fx_px * (-th + c_l / z)))
    u_right = max(u_right, min(W - 0.5, K.cx_px + K.fx_px * (th - c_r / z)))
    v_top = min(v_top, max(-0.5, K.cy_px - K.fy_px * tv))
    v_bottom = max(v_bottom, min(H - 0.5, K.cy_px + K.fy_px * tv))
    return u_left, v_top, u_right, v_bottom


def in_no_depth_band(depth_m: npt.NDArray[np.floating], fine: OrientedBox, intrinsics: CameraIntrinsics,
                     loc: LocalizationConfig, depth_at_m: float, margin_px: float = BORDER_MARGIN_PX) -> bool:
    """Whether the refined box reaches within ``margin_px`` of where the depth camera stops seeing a surface
    at the sleeve's depth (``depth_edges_px``): there the sleeve may go on unseen by the depth camera, and
    its depth fit would end, or be pushed sideways, short of the sleeve. Every corner counts, so an oblique
    sleeve cut by a band, or one lying along a band and overlapping it, is caught as well as one pointing
    into it."""
    edges = depth_edges_px(depth_m, intrinsics, loc, depth_at_m)
    if edges is None:
        return True
    u_left, v_top, u_right, v_bottom = edges
    c = fine.corners_px()
    if not np.isfinite(c).all():
        return True
    return bool(c[:, 0].min() <= u_left + margin_px or c[:, 0].max() >= u_right - margin_px
                or c[:, 1].min() <= v_top + margin_px or c[:, 1].max() >= v_bottom - margin_px)


def end_in_no_depth_band(depth_m: npt.NDArray[np.floating], fine: OrientedBox, intrinsics: CameraIntrinsics,
                         loc: LocalizationConfig, depth_at_m: float, margin_px: float = BORDER_MARGIN_PX) -> bool:
    """Whether an end of the refined box lies within ``margin_px`` of a band without depth *of the image edge it
    points to*, taking every band as measured (``depth_edges_px`` without the field-of-view cap). For a box
    the detector sees reaching the image edge, whatever the camera model says: only the edge an end points
    to counts, since far or missing ground beside a sleeve leaves only its conductor's depth in whole
    columns along it."""
    edges = depth_edges_px(depth_m, intrinsics, loc, depth_at_m, cap=False)
    if edges is None:
        return True
    u_left, v_top, u_right, v_bottom = edges
    c, s = math.cos(fine.angle_rad), math.sin(fine.angle_rad)
    for sign in (-1.0, 1.0):
        u = fine.cx_px + sign * c * fine.length_px / 2.0
        v = fine.cy_px + sign * s * fine.length_px / 2.0
        du, dv = sign * c, sign * s  # outward along the axis
        if ((du < -1e-6 and u <= u_left + margin_px) or (du > 1e-6 and u >= u_right - margin_px)
                or (dv < -1e-6 and v <= v_top + margin_px) or (dv > 1e-6 and v >= v_bottom - margin_px)):
            return True
    return False


def observe(frame: RGBDFrame, box: OrientedBox, vehicle_state: VehicleState, cfg: Config
            ) -> SleeveObservation | None:
    """One frame's sleeve observation in local NED from a coarse detector box; None when the sleeve is cut by
    the image edge (the detector's centre outside the image, or the refined box within ``BORDER_MARGIN_PX``
    of the edge: its centre and length would be those of the visible part; or the refined box within
    ``BORDER_MARGIN_PX`` of a band without depth (``in_no_depth_band``): aligned depth has no data in bands
    along the colour image's edges, wider for a near sleeve on a stereo camera, so the depth fit of a
    sleeve that runs into one ends, or is pushed sideways, short of the sleeve, whether or not the sleeve
    reaches the image edge; where the detector's box reaches the image edge, an end at any band it points
    into counts, even one wider than the depth camera's field of view explains: ``end_in_no_depth_band``),
    when the depth does not refine the box (the depth there does not show a whole sleeve: no estimate rather
    than one from the detector's box alone), when there is no usable depth at the sleeve, or when its
    measured size is implausible (outside half / 1.5x the configured ranges).

    So a sleeve must fit in the image at the docking height: along the image's short axis (the sleeve's
    direction once docked) about ``dock_height_m * height_px / fy`` (1.1 m at 1 m for the D455 colour
    stream at 848x480); a longer one is lost at docking and the approach aborts."""
    loc = cfg.localization
    intr = frame.intrinsics
    if not (0.0 <= box.cx_px < intr.width_px and 0.0 <= box.cy_px < intr.height_px):
        return None  # the detector's centre outside the image: most of the sleeve is not in view
    ref = refine_box(frame.depth_m, box, loc)
    if not ref.refined or ref.box.touches_border(intr.width_px, intr.height_px, BORDER_MARGIN_PX):
        return None
    dist = sleeve_distance(frame.depth_m, ref.box, intr, loc)
    if dist is None:
        return None
    if in_no_depth_band(frame.depth_m, ref.box, intr, loc, dist.distance_m):
        return None
    if box.touches_border(intr.width_px, intr.height_px, BORDER_MARGIN_PX) and end_in_no_depth_band(
            frame.depth_m, ref.box, intr, loc, dist.distance_m):
        return None  # the colour shows the sleeve going on to the edge: any band it points into may hide it
    R_body_cam = np.asarray(cfg.camera.R_body_cam, dtype=np.float64)
    t_body_cam = np.asarray(cfg.camera.t_body_cam_m, dtype=np.float64)
    fine = ref.box
    p_cam = pixel_to_camera(intr, fine.cx_px, fine.cy_px, dist.distance_m)
    R_ned_cam, o = _camera_pose(R_body_cam, t_body_cam, vehicle_state)
    axis = axis_ned(intr, fine, p_cam, R_ned_cam, o)
    yaw, length_m = axis.yaw_rad, axis.length_m
    # the sleeve's middle, not the ray through its image's middle (see the module docstring)
    p_ned = np.asarray(axis.mid_ned_m) if axis.mid_ned_m is not None else R_ned_cam @ p_cam + o
    diameter_m = fine.width_px * metres_per_px(intr, dist.distance_m, -math.sin(fine.angle_rad),
                                               math.cos(fine.angle_rad))
    lo_l, hi_l = loc.expected_length_m
    lo_d, hi_d = loc.expected_diameter_m
    if not (0.5 * lo_l <= length_m <= 1.5 * hi_l and 0.5 * lo_d <= diameter_m <= 1.5 * hi_d):
        return None
    p: Vec3 = (float(p_ned[0]), float(p_ned[1]), float(p_ned[2]))
    return SleeveObservation(
        t_ns=frame.t_ns, p_ned_m=p, yaw_rad=yaw, length_m=length_m, diameter_m=diameter_m,
        distance_m=dist.distance_m, box_coarse=box, box_fine=fine, refined=ref.refined,
        n_depth_samples=dist.n_samples, depth_spread_m=dist.spread_m, score=box.score,
    )


def interpolate_vehicle_state(states: Sequence[VehicleState], t_ns: int, max_extrapolate_ns: int = 50_000_000
                              ) -> VehicleState | None:
    """The vehicle state at ``t_ns`` from states sorted by time: position and velocity linear, attitude slerp.

    Outside the span of ``states`` the nearest end is used when it is at most ``max_extrapolate_ns`` away;
    otherwise (or with no states) None.
    """
    if not states:
        return None
    times = [s.t_ns for s in states]
    i = bisect.bisect_left(times, t_ns)
    if i < len(times) and times[i] == t_ns:
        return states[i]
    if i == 0:
        return states[0] if times[0] - t_ns <= max_extrapolate_ns else None
    if i == len(times):
        return states[-1] if t_ns - times[-1] <= max_extrapolate_ns else None
    a, b = states[i - 1], states[i]
    f = (t_ns - a.t_ns) / (b.t_ns - a.t_ns)

    def lerp(x: Vec3, y: Vec3) -> Vec3:
        return (x[0] + f * (y[0] - x[0]), x[1] + f * (y[1] - x[1]), x[2] + f * (y[2] - x[2]))

    return VehicleState(t_ns, lerp(a.p_ned_m, b.p_ned_m), lerp(a.v_ned_mps, b.v_ned_mps),
                        quat_slerp(a.q_ned_frd, b.q_ned_frd, f))
