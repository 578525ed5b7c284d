"""``companion sim``: the closed loop with no drone and no PX4, all the real code in between.

Per run of a scenario, in one asyncio loop and in real time:
- the kinematic PX4-like vehicle (``VehicleEndpoint``) on two UDP loopback ports (it forwards between them the
  way mavlink-router does): one for the daemon, one for the ground station;
- the synthetic D455 rendering the run's scene from the vehicle's *true* pose through the configured mount;
- the daemon (``Daemon``): the shipped ONNX detector, localization, tracker, guidance and the MAVLink link;
- a small ground station (``GcsClient``) that sends the arm command as an operator would, once the companion's
  heartbeat is seen.
The run ends when the daemon reports the docked pose held (``HOLD`` + docked; with the run's ``hold_s``, once
it has held that much longer: it succeeds only if it stayed in HOLD, ends the hold with the sleeve in sight
and its true docking point stayed within ``HOLD_MAX_ERROR_M`` of the ideal, the largest error reported), when
the approach ends (``IDLE`` after ``ABORT``), or at the run's timeout. The result is the design's JSON.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.camera.base import BaseSource
from companion.camera.synthetic import SyntheticSource, intrinsics_from_config
from companion.config import Config
from companion.daemon import Daemon
from companion.domain import ApproachState
from companion.geometry import quat_from_euler, quat_to_matrix, wrap_half_pi, yaw_from_quat
from companion.mavlink.gcs import GcsClient
from companion.mavlink.link import MavLink
from companion.pipeline import BoxDetector, Perception
from companion.recorder import FlightRecorder
from companion.sim.camera_faults import stalling_factory
from companion.sim.oracle import OracleDetector, PoseLog
from companion.sim.render import Renderer, SceneSpec
from companion.sim.scenario import Run, Scenario
from companion.sim.vehicle import VehicleEndpoint, vehicle_for_run

__all__ = ["ORACLE", "RunResult", "SimResult", "config_for_run", "record_paths", "run_scenario"]

log = logging.getLogger("companion.sim")


@dataclass(frozen=True)
class RunResult:
    name: str
    success: bool
    final_state: str
    time_to_hold_s: float | None
    error_m: dict[str, float]
    yaw_error_deg: float
    min_clearance_m: float
    sim_time_s: float
    frames: int
    frames_processed: int
    detector_fps: float
    setpoint_rate_hz: float
    setpoint_jitter_p99_ms: float | None
    mean_infer_ms: float
    frame_to_setpoint_ms_p50: float | None
    frame_to_setpoint_ms_p99: float | None
    capture_to_setpoint_ms_p50: float | None
    capture_to_setpoint_ms_p99: float | None
    states: list[tuple[float, str, str]] = field(default_factory=list)
    trajectory: list[tuple[float, float, float, float, float]] = field(default_factory=list, repr=False)
    sleeve_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sleeve_yaw_deg: float = 0.0
    camera: str = ""  # the rendered camera: "WxH fx=..."
    hold_s: float = 0.0  # how long the run held after docking (the run's hold_s when it succeeded)
    hold_max_error_m: float | None = None  # the largest distance of the true docking point from the ideal then

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("trajectory")
        return d


@dataclass(frozen=True)
class SimResult:
    scenario: str
    runs: tuple[RunResult, ...]

    @property
    def mae(self) -> dict[str, float]:
        if not self.runs:
            return {}
        return {
            "x": float(np.mean([abs(r.error_m["x"]) for r in self.runs])),
            "y": float(np.mean([abs(r.error_m["y"]) for r in self.runs])),
            "z": float(np.mean([abs(r.error_m["z"]) for r in self.runs])),
            "yaw_deg": float(np.mean([abs(r.yaw_error_deg) for r in self.runs])),
        }

    def to_json(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "runs": [r.to_json() for r in self.runs], "mae": self.mae,
                "success": sum(r.success for r in self.runs), "n": len(self.runs)}


def config_for_run(cfg: Config, run: Run) -> Config:
    """The configuration for one run: the camera mount tilted by the run's ``camera_tilt_deg``."""
    if run.camera_tilt_deg == 0.0:
        return cfg
    R_tilt = quat_to_matrix(quat_from_euler(0.0, math.radians(run.camera_tilt_deg), 0.0))
    R = R_tilt @ np.asarray(cfg.camera.R_body_cam, dtype=np.float64)
    rows = tuple(tuple(float(v) for v in row) for row in R)
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, R_body_cam=rows))


def _dock_point_ned(p_ned: np.ndarray, q: tuple[float, float, float, float], dock_body: np.ndarray) -> np.ndarray:
    return p_ned + quat_to_matrix(q) @ dock_body


ORACLE = "oracle"
HOLD_MAX_ERROR_M = 0.1  # a run's hold (hold_s) counts only if its true docking point stayed this close to the ideal


async def _run_one(run: Run, cfg: Config, detector: BoxDetector | str, record_path: str | None) -> RunResult:
    cfg = config_for_run(cfg, run)
    vehicle = vehicle_for_run(run)
    endpoint = VehicleEndpoint(vehicle, ["udpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
    await endpoint.start()
    port_daemon, port_gcs = endpoint.local_port(0), endpoint.local_port(1)
    link = MavLink(dataclasses.replace(cfg.mavlink, url=f"udpout:127.0.0.1:{port_daemon}", gcs_url=None,
                                       signing_key_file=None))
    scene = SceneSpec.from_run(run)
    # the configured camera (size, intrinsics override), as the synthetic source of `companion run` renders it
    renderer = Renderer(scene, intrinsics=intrinsics_from_config(cfg.camera), seed=run.seed)
    R_body_cam = np.asarray(cfg.camera.R_body_cam, dtype=np.float64)
    tb = cfg.camera.t_body_cam_m
    t_body_cam_m = (float(tb[0]), float(tb[1]), float(tb[2]))

    poses = PoseLog(vehicle.true_pose)
    if detector == ORACLE:
        detector = OracleDetector(scene, poses, R_body_cam, t_body_cam_m, noise_px=2.0,
                                  seed=run.seed)
    assert not isinstance(detector, str)

    def camera() -> BaseSource:
        return SyntheticSource(renderer, poses, fps=float(cfg.camera.fps), R_body_cam=R_body_cam,
                               t_body_cam_m=t_body_cam_m, paced=True)

    source_factory = camera
    if run.camera_stall_after_s is not None:
        source_factory = stalling_factory(camera, run.camera_stall_after_s, run.camera_stall_duration_s)

    recorder = FlightRecorder(record_path, cfg) if record_path else None
    daemon = Daemon(cfg, source_factory=source_factory, link=link, perception=Perception(cfg, detector),
                    recorder=recorder)
    stop = asyncio.Event()
    sleeve = np.asarray(run.sleeve.position_ned_m, dtype=np.float64)
    dock_body = np.asarray(cfg.guidance.dock_point_body_m, dtype=np.float64)
    ideal = sleeve + np.array([0.0, 0.0, -cfg.guidance.dock_height_m])
    traj: list[tuple[float, float, float, float, float]] = []
    min_clear = math.inf
    t_arm: float | None = None
    t_hold: float | None = None
    t_docked: float | None = None
    hold_max_err = 0.0
    hold_lost = False
    processed_at_arm = 0  # frames processed before the arm command: not in the detector rate
    t0 = time.monotonic()

    async def monitor() -> None:
        nonlocal min_clear, t_arm, t_hold, processed_at_arm, t_docked, hold_max_err, hold_lost
        async with GcsClient(f"udpout:127.0.0.1:{port_gcs}") as gcs:
            # wait until the daemon sees frames, has processed one and sees the autopilot, as an operator would
            while not (daemon.ready.is_set() and daemon.stats.frames_processed > 0
                       and link.autopilot_status() is not None and link.vehicle_state_latest() is not None):
                await asyncio.sleep(0.05)
                if time.monotonic() - t0 > 20.0:
                    log.error("%s: daemon never became ready", run.name)
                    stop.set()
                    return
            await gcs.wait_companion(5.0)
            outcome = await gcs.send_approach(True)
            log.info("%s: arm command -> result %s (%s)", run.name, outcome.result, outcome.reason)
            t_arm = time.monotonic()
            processed_at_arm = daemon.stats.frames_processed
            seen_active = False
            while time.monotonic() - t0 < run.timeout_s:
                p, q = vehicle.true_pose()
                pd = _dock_point_ned(np.asarray(p), q, dock_body)
                t = time.monotonic() - t_arm
                traj.append((t, float(pd[0]), float(pd[1]), float(pd[2]), yaw_from_quat(q)))
                min_clear = min(min_clear, float(sleeve[2] - pd[2]))
                st = daemon.state
                seen_active |= st is not ApproachState.IDLE
                if st is ApproachState.HOLD and t_hold is None:
                    t_hold = t
                if t_docked is not None:
                    if st is not ApproachState.HOLD:
                        hold_lost = True
                        break
                    hold_max_err = max(hold_max_err, float(np.linalg.norm(pd - ideal)))
                    if t - t_docked >= run.hold_s:
                        # the hold ends with the sleeve in sight, not part way through a loss
                        hold_lost = daemon.guidance.memory.t_target_lost_since_ns is not None
                        break
                elif daemon.guidance.memory.docked:
                    t_docked = t
                    hold_max_err = float(np.linalg.norm(pd - ideal))
                    if run.hold_s <= 0.0:
                        break
                if seen_active and st is ApproachState.IDLE:
                    break
                await asyncio.sleep(0.02)
            stop.set()

    try:
        async with link, asyncio.TaskGroup() as tg:
            tg.create_task(monitor())
            await daemon.run(stop)
    finally:
        await endpoint.close()
        if recorder is not None:
            recorder.close()

    p, q = vehicle.true_pose()
    final = _dock_point_ned(np.asarray(p), q, dock_body)
    err = final - ideal
    yaw = yaw_from_quat(q)
    yaw_err = wrap_half_pi(yaw - run.sleeve.yaw_rad)
    yaw_err_deg = math.degrees(yaw_err)
    if yaw_err_deg <= -90.0:
        yaw_err_deg += 180.0  # the design's range is (-90, 90]
    st = daemon.stats
    dur = max(1e-6, (traj[-1][0] if traj else 0.0))
    ticks = np.diff(np.asarray(st.tick_times_s)) if len(st.tick_times_s) > 2 else np.array([])
    f2s = np.asarray(st.frame_to_setpoint_ms)
    c2s = np.asarray(st.capture_to_setpoint_ms)
    held_s = (traj[-1][0] - t_docked) if (t_docked is not None and traj) else 0.0
    held = t_docked is not None and not hold_lost and held_s >= run.hold_s - 0.1 and (
        run.hold_s <= 0.0 or hold_max_err <= HOLD_MAX_ERROR_M)
    return RunResult(
        name=run.name, success=held, final_state=daemon.state.name,
        time_to_hold_s=t_hold, error_m={"x": float(err[0]), "y": float(err[1]), "z": float(err[2])},
        yaw_error_deg=yaw_err_deg, min_clearance_m=min_clear if math.isfinite(min_clear) else float("nan"),
        sim_time_s=dur, frames=st.frames, frames_processed=st.frames_processed,
        detector_fps=(st.frames_processed - processed_at_arm) / max(dur, 1e-6),  # both from the arm
        setpoint_rate_hz=float(1.0 / ticks.mean()) if ticks.size else 0.0,
        setpoint_jitter_p99_ms=float(np.percentile(np.abs(ticks - 1.0 / cfg.guidance.rate_hz), 99) * 1e3)
        if ticks.size else None,
        mean_infer_ms=float(np.mean(st.infer_ms)) if st.infer_ms else 0.0,
        frame_to_setpoint_ms_p50=float(np.percentile(f2s, 50)) if f2s.size else None,
        frame_to_setpoint_ms_p99=float(np.percentile(f2s, 99)) if f2s.size else None,
        capture_to_setpoint_ms_p50=float(np.percentile(c2s, 50)) if c2s.size else None,
        capture_to_setpoint_ms_p99=float(np.percentile(c2s, 99)) if c2s.size else None,
        states=[((t - st.states[0][0]) / 1e9, s, r) for t, s, r in st.states],
        trajectory=traj, sleeve_ned_m=(float(sleeve[0]), float(sleeve[1]), float(sleeve[2])),
        sleeve_yaw_deg=run.sleeve.yaw_deg,
        camera=f"{renderer.K.width_px}x{renderer.K.height_px} fx={renderer.K.fx_px:.1f}",
        hold_s=held_s if run.hold_s > 0.0 else 0.0,
        hold_max_error_m=hold_max_err if (run.hold_s > 0.0 and t_docked is not None) else None,
    )


def record_paths(scenario: Scenario, record_path: str | os.PathLike[str],
                 only: list[str] | None = None) -> dict[str, Path]:
    """The recording of each selected run: ``record_path`` itself when one run is selected, else
    ``<stem>-<run><suffix>`` beside it (``flight.mcap`` -> ``flight-a.mcap``, ``flight.rec`` -> ``flight-a.rec``).
    Run names are unique within a scenario, so no two runs share a file."""
    base = Path(record_path)
    names = [r.name for r in scenario.runs if not only or r.name in only]
    if len(names) == 1:
        return {names[0]: base}
    return {n: base.with_name(f"{base.stem}-{n}{base.suffix}") for n in names}


async def run_scenario(scenario: Scenario, cfg: Config, detector: BoxDetector | str,
                       record_path: str | os.PathLike[str] | None = None,
                       only: list[str] | None = None) -> SimResult:
    results = []
    recs = record_paths(scenario, record_path, only) if record_path else {}
    for i, run in enumerate(scenario.runs):
        if only and run.name not in only:
            continue
        rec = recs.get(run.name)
        log.info("run %d/%d: %s", i + 1, len(scenario.runs), run.name)
        results.append(await _run_one(run, cfg, detector, str(rec) if rec is not None else None))
    return SimResult(scenario.name, tuple(results))

