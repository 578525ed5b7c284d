"""Domain values shared by every stage: one frozen dataclass per value.

Conventions (binding, see DESIGN.md):
- local frame: PX4 local NED, metres; body: FRD; camera: OpenCV optical (x right, y down, z forward);
- depth images: float32 metres along the optical axis (Z), aligned to colour, 0 = no data;
- ``OrientedBox``: centre, ``length_px`` (long side, along the sleeve axis), ``width_px`` (short side),
  ``angle_rad`` of the long side from the image x-axis in [-pi/2, pi/2);
- quaternions are (w, x, y, z), rotating body vectors into NED (PX4's ``q`` of ATTITUDE_QUATERNION);
- sleeve yaw is the NED heading of its axis, modulo pi;
- pixel coordinates put pixel i's centre at i (OpenCV, the intrinsics); where a format counts from the
  image's corner instead (the network, ultralytics label files, Foxglove), pixel i's centre is at
  i + ``PIXEL_CENTRE``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = [
    "PIXEL_CENTRE",
    "ApproachState",
    "AutopilotStatus",
    "CameraIntrinsics",
    "OrientedBox",
    "Quat",
    "RGBDFrame",
    "Setpoint",
    "SleeveEstimate",
    "SleeveObservation",
    "Vec3",
    "VehicleState",
    "normalize_angle_half_pi",
]

PIXEL_CENTRE = 0.5  # pixel 0's centre in coordinates that start at the image's corner (see above)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def normalize_angle_half_pi(angle_rad: float) -> float:
    """Map an undirected line angle onto [-pi/2, pi/2)."""
    a = math.fmod(angle_rad + math.pi / 2.0, math.pi)
    if a < 0.0:
        a += math.pi
    a -= math.pi / 2.0
    # fmod can land exactly on +pi/2 through rounding; fold it onto -pi/2.
    return -math.pi / 2.0 if a >= math.pi / 2.0 else a


MAX_FOCAL_PER_WIDTH = 1000.0  # a focal length above this many image widths is not a camera (FOV < 0.06 deg)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the (colour) image that depth is aligned to."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...] = ()  # OpenCV order (k1, k2, p1, p2, k3); empty = none

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not (self.fx_px > 0 and self.fy_px > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx_px} fy={self.fy_px}")
        # finite and plausible: an infinite or absurd focal length (a field of view under ~0.06 deg) would turn
        # every pixel into one ray, and a non-finite principal point every ray into NaN
        f_max_x, f_max_y = MAX_FOCAL_PER_WIDTH * self.width_px, MAX_FOCAL_PER_WIDTH * self.height_px
        if not (self.fx_px <= f_max_x and self.fy_px <= f_max_y):
            raise ValueError(f"focal lengths must be finite and at most {MAX_FOCAL_PER_WIDTH:g} x the image size, "
                             f"got fx={self.fx_px} fy={self.fy_px} for {self.width_px}x{self.height_px}")
        w, h = self.width_px, self.height_px
        if not (-w <= self.cx_px <= 2 * w and -h <= self.cy_px <= 2 * h):
            raise ValueError(f"principal point must be finite and near the image, got cx={self.cx_px} cy={self.cy_px} "
                             f"for {self.width_px}x{self.height_px}")
        if not all(math.isfinite(k) for k in self.distortion):
            raise ValueError(f"distortion coefficients must be finite, got {self.distortion}")

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan(self.width_px / (2.0 * self.fx_px))

    def matrix(self) -> npt.NDArray[np.float64]:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @staticmethod
    def from_hfov(width_px: int, height_px: int, hfov_deg: float) -> CameraIntrinsics:
        f = width_px / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        return CameraIntrinsics(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One colour image with depth aligned to it. Arrays are read-only."""

    color_bgr: npt.NDArray[np.uint8]  # (H, W, 3)
    depth_m: npt.NDArray[np.float32]  # (H, W), Z metres, 0 = no data
    intrinsics: CameraIntrinsics
    t_ns: int
    seq: int

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        if self.color_bgr.shape != (h, w, 3) or self.color_bgr.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 ({h}, {w}, 3), got {self.color_bgr.dtype} {self.color_bgr.shape}")
        if self.depth_m.shape != (h, w) or self.depth_m.dtype != np.float32:
            raise ValueError(f"depth must be float32 ({h}, {w}), got {self.depth_m.dtype} {self.depth_m.shape}")
        self.color_bgr.setflags(write=False)
        self.depth_m.setflags(write=False)


@dataclass(frozen=True)
class OrientedBox:
    """An oriented box in image pixels, in the DESIGN.md convention (see module docstring)."""

    cx_px: float
    cy_px: float
    length_px: float
    width_px: float
    angle_rad: float
    score: float = 1.0

    @staticmethod
    def from_sides(cx_px: float, cy_px: float, w_px: float, h_px: float, angle_rad: float,
                   score: float = 1.0) -> OrientedBox:
        """Normalise any (w, h, angle-of-w) box: the long side becomes the length."""
        if h_px > w_px:
            w_px, h_px = h_px, w_px
            angle_rad += math.pi / 2.0
        return OrientedBox(float(cx_px), float(cy_px), float(w_px), float(h_px),
                           normalize_angle_half_pi(float(angle_rad)), float(score))

    @staticmethod
    def from_min_area_rect(rect: tuple[tuple[float, float], tuple[float, float], float],
                           score: float = 1.0) -> OrientedBox:
        """The one place where ``cv2.minAreaRect``'s output (degrees, any OpenCV release) is normalised.

        Whatever range a release returns the angle in, (w, h, angle) always means: side ``w`` points
        along (cos angle, sin angle) in image coordinates. That is all we rely on.
        """
        (cx, cy), (w, h), angle_deg = rect
        return OrientedBox.from_sides(cx, cy, w, h, math.radians(angle_deg), score)

    def corners_px(self) -> npt.NDArray[np.float64]:
        """The four corners (4, 2), in order around the box."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        ux = np.array([c, s]) * self.length_px / 2.0
        uy = np.array([-s, c]) * self.width_px / 2.0
        ctr = np.array([self.cx_px, self.cy_px])
        return np.stack([ctr - ux - uy, ctr + ux - uy, ctr + ux + uy, ctr - ux + uy])

    def touches_border(self, width_px: int, height_px: int, margin_px: float = 2.0) -> bool:
        """Whether the box reaches within ``margin_px`` of the image edge (or beyond: cut by the frame).

        The image spans [-PIXEL_CENTRE, W - PIXEL_CENTRE] in pixel-centre coordinates, so the margin is
        measured from those edges, the same on every side."""
        corners = self.corners_px()
        lo, hi = corners.min(0) + PIXEL_CENTRE, corners.max(0) + PIXEL_CENTRE  # from the image's corner
        return bool(not np.isfinite(corners).all() or lo[0] < margin_px or lo[1] < margin_px
                    or hi[0] > width_px - margin_px or hi[1] > height_px - margin_px)

    def axis_endpoints_px(self) -> tuple[tuple[float, float], tuple[float, float]]:
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        hl = self.length_px / 2.0
        return ((self.cx_px - c * hl, self.cy_px - s * hl), (self.cx_px + c * hl, self.cy_px + s * hl))


@dataclass(frozen=True)
class VehicleState:
    """Kinematic state of the vehicle in local NED at ``t_ns`` (companion monotonic clock)."""

    t_ns: int
    p_ned_m: Vec3
    v_ned_mps: Vec3 = (0.0, 0.0, 0.0)
    q_ned_frd: Quat = (1.0, 0.0, 0.0, 0.0)  # (w, x, y, z) body FRD -> NED

    @property
    def yaw_rad(self) -> float:
        w, x, y, z = self.q_ned_frd
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class AutopilotStatus:
    """What we know of the autopilot from its HEARTBEAT and EXTENDED_SYS_STATE."""

    t_ns: int  # when the last heartbeat arrived
    armed: bool
    main_mode: int  # PX4 custom main mode (PX4_CUSTOM_MAIN_MODE_*)
    sub_mode: int
    mode_name: str
    landed_state: int = 0  # MAV_LANDED_STATE; 0 = undefined
    connected: bool = True

    @property
    def offboard(self) -> bool:
        return self.main_mode == 6  # PX4_CUSTOM_MAIN_MODE_OFFBOARD


class ApproachState(enum.IntEnum):
    """Approach states; the value is sent as our HEARTBEAT's custom_mode."""

    IDLE = 0
    HOVER_IDENTIFY = 1
    POSITION_ADJUST = 2
    ALTITUDE_ADJUST = 3
    HOLD = 4
    ABORT = 5


@dataclass(frozen=True)
class SleeveObservation:
    """One frame's measurement of the sleeve, in local NED."""

    t_ns: int
    p_ned_m: Vec3
    yaw_rad: float  # heading of the sleeve axis, modulo pi, in [-pi/2, pi/2)
    length_m: float
    diameter_m: float
    distance_m: float  # camera Z to the sleeve (paper eq. 11)
    box_coarse: OrientedBox
    box_fine: OrientedBox
    refined: bool  # False when the local clustering fell back to the coarse box
    n_depth_samples: int
    depth_spread_m: float
    score: float


@dataclass(frozen=True)
class SleeveEstimate:
    """The tracker's fused belief about the (static) sleeve."""

    t_ns: int  # time of the estimate
    p_ned_m: Vec3
    yaw_rad: float  # modulo pi, in [-pi/2, pi/2)
    sigma_p_m: Vec3  # one-sigma uncertainty per axis
    sigma_yaw_rad: float
    n_observations: int
    t_last_observation_ns: int
    confident: bool
    length_m: float = 0.0
    diameter_m: float = 0.0

    def age_s(self, now_ns: int) -> float:
        return (now_ns - self.t_last_observation_ns) * 1e-9


@dataclass(frozen=True)
class Setpoint:
    """A position + yaw target in local NED, optionally with velocity feed-forward."""

    t_ns: int
    p_ned_m: Vec3
    yaw_rad: float
    v_ned_mps: Vec3 | None = None
    reason: str = field(default="", compare=False)
