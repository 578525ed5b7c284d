"""Rotations and frames: pure numpy functions shared by the localiser, guidance and the simulator.

Quaternions are (w, x, y, z), Hamilton convention, rotating vectors from the body frame into NED.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from companion.domain import Quat, Vec3

__all__ = [
    "R_BODY_CAM_DOWN",
    "camera_pose_ned",
    "quat_from_euler",
    "quat_from_matrix",
    "quat_multiply",
    "quat_normalize",
    "quat_slerp",
    "quat_to_matrix",
    "rot_z",
    "wrap_half_pi",
    "wrap_pi",
    "yaw_from_quat",
]

F64 = npt.NDArray[np.float64]

# Default mount: the camera looks straight down (camera z = body z = down) with the top of the image
# toward the nose (image up, camera -y, = body +x). So camera x (image right) = body +y (right wing).
R_BODY_CAM_DOWN: F64 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def wrap_pi(a: float) -> float:
    """Wrap an angle onto [-pi, pi)."""
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return -math.pi if w >= math.pi else w  # rounding can land on +pi (a hair below -pi): fold it back


def wrap_half_pi(a: float) -> float:
    """Wrap an undirected (modulo pi) angle onto [-pi/2, pi/2)."""
    w = (a + math.pi / 2.0) % math.pi - math.pi / 2.0
    return -math.pi / 2.0 if w >= math.pi / 2.0 else w  # as in ``wrap_pi``


def rot_z(yaw_rad: float) -> F64:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_normalize(q: Sequence[float]) -> Quat:
    a = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} cannot be normalised")
    a = a / n
    if a[0] < 0.0:
        a = -a
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


def quat_to_matrix(q: Sequence[float]) -> F64:
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R: F64) -> Quat:
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = ((0.25 * s), (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    return quat_normalize(q)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """ZYX (yaw, pitch, roll) aerospace Euler angles to a body->NED quaternion."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return quat_normalize(
        (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
    )


def yaw_from_quat(q: Sequence[float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_slerp(q0: Sequence[float], q1: Sequence[float], t: float) -> Quat:
    """Spherical linear interpolation (paper eq. 14), shortest path, t in [0, 1]."""
    a = np.asarray(quat_normalize(q0))
    b = np.asarray(quat_normalize(q1))
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    dot = min(1.0, dot)
    theta = math.acos(dot)
    if theta < 1e-6:
        out = a + t * (b - a)
    else:
        out = (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / math.sin(theta)
    return quat_normalize(out)


def camera_pose_ned(p_ned_m: Vec3, q_ned_frd: Quat, R_body_cam: F64, t_body_cam_m: Vec3) -> tuple[F64, F64]:
    """Camera pose in NED from the vehicle pose and the camera mount: (R_ned_cam, p_ned_cam_m)."""
    R_ned_body = quat_to_matrix(q_ned_frd)
    R_ned_cam = R_ned_body @ np.asarray(R_body_cam, dtype=np.float64)
    p_ned_cam = np.asarray(p_ned_m, dtype=np.float64) + R_ned_body @ np.asarray(t_body_cam_m, dtype=np.float64)
    return R_ned_cam, p_ned_cam
