"""``SyntheticSource``: the synthetic D455 (``companion.sim.render.Renderer``) as a frame source.

A pose provider ``() -> (p_ned_m, q_ned_frd)`` gives the vehicle pose at each tick (the simulator passes its
vehicle; standalone, a hover at a scenario run's start pose). The camera pose follows from the mount
(``R_body_cam``, ``t_body_cam_m``). Rendering runs in a worker thread.

``paced=True``: one frame every 1/fps s of wall time, ``t_ns`` from ``clock_ns`` (monotonic by default).
``paced=False``: frames as fast as they render, ``t_ns = t0_ns + seq / fps`` (deterministic, for tests and
recording).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from companion import geometry
from companion.camera.base import BaseSource, PoseProvider
from companion.config import CameraConfig
from companion.domain import CameraIntrinsics, Quat, RGBDFrame, Vec3
from companion.errors import CameraError

__all__ = ["SyntheticSource", "hover_pose_provider", "intrinsics_from_config"]


def intrinsics_from_config(cfg: CameraConfig) -> CameraIntrinsics:
    """D455-like intrinsics at the configured size, or the configured [fx, fy, cx, cy] override."""
    from companion.sim.render import d455_intrinsics

    if cfg.intrinsics is not None:
        fx, fy, cx, cy = cfg.intrinsics
        return CameraIntrinsics(cfg.width_px, cfg.height_px, fx, fy, cx, cy)
    return d455_intrinsics(cfg.width_px, cfg.height_px)


def hover_pose_provider(p_ned_m: Vec3, yaw_rad: float, *, sway_m: float = 0.0, sway_period_s: float = 20.0,
                        clock_s: Callable[[], float] = time.monotonic) -> PoseProvider:
    """A hover at ``p_ned_m`` with heading ``yaw_rad``; ``sway_m`` > 0 adds a slow horizontal circle."""
    q = geometry.quat_from_euler(0.0, 0.0, yaw_rad)
    t0 = clock_s()

    def pose() -> tuple[Vec3, Quat]:
        if sway_m <= 0.0:
            return p_ned_m, q
        a = 2.0 * math.pi * (clock_s() - t0) / sway_period_s
        return (p_ned_m[0] + sway_m * math.sin(a), p_ned_m[1] + sway_m * (1.0 - math.cos(a)), p_ned_m[2]), q

    return pose


class SyntheticSource(BaseSource):
    """One frame per tick from the pose provider's current pose, until closed (or ``max_frames``)."""

    def __init__(self, renderer: Any, pose_provider: PoseProvider, *, fps: float = 30.0,
                 R_body_cam: Any = geometry.R_BODY_CAM_DOWN, t_body_cam_m: Vec3 = (0.0, 0.0, 0.0),
                 paced: bool = True, clock_ns: Callable[[], int] = time.monotonic_ns, t0_ns: int = 0,
                 max_frames: int | None = None) -> None:
        super().__init__()
        if fps <= 0:
            raise CameraError(f"synthetic camera: fps must be positive, got {fps}")
        self.renderer = renderer
        self.pose_provider = pose_provider
        self.fps = float(fps)
        self.R_body_cam = np.asarray(R_body_cam, dtype=np.float64)
        self.t_body_cam_m = (float(t_body_cam_m[0]), float(t_body_cam_m[1]), float(t_body_cam_m[2]))
        self.paced = paced
        self.clock_ns = clock_ns
        self.t0_ns = int(t0_ns)
        self.max_frames = max_frames

    @staticmethod
    def from_config(cfg: CameraConfig, *, pose_provider: PoseProvider | None = None, renderer: Any = None,
                    paced: bool = True, run_index: int = 0, sway_m: float = 0.0,
                    max_frames: int | None = None) -> SyntheticSource:
        """Renderer of ``cfg.scenario``'s run ``run_index`` at the configured size; the pose defaults to a
        hover at that run's start (position, heading)."""
        if renderer is None or pose_provider is None:
            from companion.sim.render import Renderer, SceneSpec
            from companion.sim.scenario import load_scenario

            scenario = load_scenario(cfg.scenario)
            if not 0 <= run_index < len(scenario.runs):
                raise CameraError(f"scenario {scenario.name} has {len(scenario.runs)} runs, "
                                  f"no run {run_index}")
            run = scenario.runs[run_index]
            if renderer is None:
                renderer = Renderer(SceneSpec.from_run(run), intrinsics=intrinsics_from_config(cfg),
                                    seed=run.seed)
            if pose_provider is None:
                pose_provider = hover_pose_provider(run.start.position_ned_m, math.radians(run.start.yaw_deg),
                                                    sway_m=sway_m)
        return SyntheticSource(renderer, pose_provider, fps=cfg.fps, R_body_cam=cfg.R_body_cam,
                               t_body_cam_m=(cfg.t_body_cam_m[0], cfg.t_body_cam_m[1], cfg.t_body_cam_m[2]),
                               paced=paced, max_frames=max_frames)

    async def _open(self) -> CameraIntrinsics:
        K = getattr(self.renderer, "K", None)
        if not isinstance(K, CameraIntrinsics):
            raise CameraError("synthetic camera: the renderer has no intrinsics (expected Renderer.K)")
        return K

    def render_one(self, seq: int, t_ns: int, pose: tuple[Vec3, Quat] | None = None) -> RGBDFrame:
        """Render the frame for ``pose`` (default: the provider's current pose), synchronously."""
        p_ned_m, q_ned_frd = pose if pose is not None else self.pose_provider()
        R_ned_cam, p_ned_cam = geometry.camera_pose_ned(p_ned_m, q_ned_frd, self.R_body_cam,
                                                        self.t_body_cam_m)
        frame: RGBDFrame = self.renderer.render(R_ned_cam, p_ned_cam, t_ns=t_ns, seq=seq).frame
        return frame

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        period_ns = round(1e9 / self.fps)
        loop = asyncio.get_running_loop()
        start = loop.time()
        seq = 0
        while not self._closed and (self.max_frames is None or seq < self.max_frames):
            if self.paced:
                delay = start + seq / self.fps - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif delay < -1.0 / self.fps:
                    start -= delay  # rendering fell behind: restart the schedule instead of bursting
                t_ns = self.clock_ns()
            else:
                t_ns = self.t0_ns + seq * period_ns
            # The pose is sampled here, on the event loop (where the simulator updates it), then rendered.
            pose = self.pose_provider()
            yield await asyncio.to_thread(self.render_one, seq, t_ns, pose)
            seq += 1
