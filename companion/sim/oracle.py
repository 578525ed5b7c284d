"""An oracle "detector" for diagnosing the closed loop without the learned model: it projects the scene's
true sleeve through the pinhole model from the pose the camera had. Never used by default: ``companion sim
--detector oracle`` says so in its output. Boxes are the min-area rectangle of the projected end-cap rims
(the silhouette of a convex cylinder), perturbed like a coarse detector when ``noise`` is on.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import cv2
import numpy as np

from companion.domain import OrientedBox, Quat, RGBDFrame, Vec3
from companion.geometry import camera_pose_ned
from companion.sim.render import SceneSpec

__all__ = ["OracleDetector", "PoseLog"]

PoseProvider = Callable[[], tuple[Vec3, Quat]]


class PoseLog:
    """Wraps a pose provider and remembers (monotonic time, pose) of each call."""

    def __init__(self, inner: PoseProvider, maxlen: int = 256) -> None:
        self.inner = inner
        self._log: deque[tuple[int, tuple[Vec3, Quat]]] = deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def __call__(self) -> tuple[Vec3, Quat]:
        pose = self.inner()
        with self._lock:
            self._log.append((time.monotonic_ns(), pose))
        return pose

    def at(self, t_ns: int) -> tuple[Vec3, Quat] | None:
        with self._lock:
            if not self._log:
                return None
            return min(self._log, key=lambda e: abs(e[0] - t_ns))[1]


class OracleDetector:
    def __init__(self, scene: SceneSpec, poses: PoseLog, R_body_cam: np.ndarray, t_body_cam_m: Vec3,
                 noise_px: float = 0.0, seed: int = 0) -> None:
        self.scene = scene
        self.poses = poses
        self.R_body_cam = R_body_cam
        self.t_body_cam_m = t_body_cam_m
        self.noise_px = noise_px
        self._rng = np.random.default_rng(seed)

    def detect(self, frame: RGBDFrame) -> list[OrientedBox]:
        pose = self.poses.at(frame.t_ns)
        if pose is None:
            return []
        R, o = camera_pose_ned(pose[0], pose[1], self.R_body_cam, self.t_body_cam_m)
        K = frame.intrinsics
        out = []
        for s in self.scene.sleeves:
            a = np.array([math.cos(s.yaw_rad), math.sin(s.yaw_rad), 0.0])
            n1 = np.array([-a[1], a[0], 0.0])
            n2 = np.array([0.0, 0.0, 1.0])
            phi = np.linspace(0, 2 * math.pi, 64, endpoint=False)
            pts = np.concatenate([np.asarray(s.p_ned_m) + e * s.length_m / 2 * a
                                  + s.diameter_m / 2 * (np.cos(phi)[:, None] * n1 + np.sin(phi)[:, None] * n2)
                                  for e in (-1, 1)])
            pc = (R.T @ (pts - o).T).T
            if np.any(pc[:, 2] <= 0.1):
                continue
            uv = np.stack([K.fx_px * pc[:, 0] / pc[:, 2] + K.cx_px, K.fy_px * pc[:, 1] / pc[:, 2] + K.cy_px], 1)
            (c, wh, ang) = cv2.minAreaRect(uv.astype(np.float32))
            box = OrientedBox.from_min_area_rect(((c[0], c[1]), (wh[0], wh[1]), ang), score=0.99)
            if not (0 <= box.cx_px < K.width_px and 0 <= box.cy_px < K.height_px):
                continue
            if self.noise_px > 0:
                r = self._rng.normal(0.0, 1.0, 5)
                box = OrientedBox.from_sides(box.cx_px + r[0] * self.noise_px, box.cy_px + r[1] * self.noise_px,
                                             box.length_px * (1 + 0.05 * r[2]), box.width_px * (1 + 0.1 * r[3]),
                                             box.angle_rad + math.radians(3.0) * r[4], 0.99)
            out.append(box)
        return out
