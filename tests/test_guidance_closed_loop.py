"""Offline closed loop: the pure guidance flies a point mass from the paper's table 5 start poses.

No MAVLink, no camera: the vehicle is a point mass under a critically damped position controller (natural
frequency 3 rad/s, velocity feed-forward, acceleration limited to 4 m/s^2), its heading a first-order lag
(0.3 s); the autopilot accepts OFFBOARD when asked; the estimate is the true sleeve, optionally noisy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.config import GuidanceConfig
from companion.domain import (
    ApproachState,
    AutopilotStatus,
    SleeveEstimate,
    VehicleState,
    normalize_angle_half_pi,
)
from companion.geometry import quat_from_euler, wrap_pi
from companion.guidance import Guidance, OperatorCommand, TickInputs, docked_pose
from companion.sim.scenario import Run, load_scenario

CFG = GuidanceConfig()
DT_S = 1.0 / CFG.rate_hz
W_RAD_S = 3.0
A_MAX = 4.0
RUNS = load_scenario("paper-table5").runs


@dataclass(frozen=True)
class Result:
    final_state: ApproachState
    time_to_docked_s: float | None
    error_m: tuple[float, float, float]
    yaw_error_deg: float
    min_clearance_m: float
    max_setpoint_step_m: float


def fly(
    run: Run, cfg: GuidanceConfig = CFG, noise_m: float = 0.0, seed: int = 0, max_s: float = 60.0
) -> Result:
    rng = np.random.default_rng(seed)
    g = Guidance(cfg)
    p = np.array(run.start.position_ned_m, dtype=np.float64)
    v = np.zeros(3)
    yaw = math.radians(run.start.yaw_deg)
    s = np.array(run.sleeve.position_ned_m, dtype=np.float64)
    mode = 3  # POSCTL
    min_clear = math.inf
    max_step = 0.0
    last_sp = None
    docked_at = None
    for k in range(round(max_s / DT_S)):
        now = round(k * DT_S * 1e9)
        est_p = s + (rng.normal(0.0, noise_m, 3) if noise_m > 0 else 0.0)
        est = SleeveEstimate(
            now,
            (float(est_p[0]), float(est_p[1]), float(est_p[2])),
            normalize_angle_half_pi(run.sleeve.yaw_rad),
            (0.02, 0.02, 0.02),
            0.01,
            10 + k,
            now,
            True,
        )
        vehicle = VehicleState(
            now,
            (float(p[0]), float(p[1]), float(p[2])),
            (float(v[0]), float(v[1]), float(v[2])),
            quat_from_euler(0.0, 0.0, yaw),
        )
        out = g.tick(
            TickInputs(
                OperatorCommand.ARM if k == 0 else OperatorCommand.NONE,
                AutopilotStatus(now, True, mode, 0, "", 2),
                vehicle,
                est,
                now,
            ),
            now,
        )
        if out.request_offboard:
            mode = 6
        sp = out.setpoint
        if sp is not None:
            if last_sp is not None:
                max_step = max(max_step, math.dist(sp.p_ned_m, last_sp.p_ned_m))
            last_sp = sp
            v_ff = np.asarray(sp.v_ned_mps if sp.v_ned_mps is not None else (0.0, 0.0, 0.0))
            a = W_RAD_S**2 * (np.asarray(sp.p_ned_m) - p) + 2.0 * W_RAD_S * (v_ff - v)
            n = float(np.linalg.norm(a))
            if n > A_MAX:
                a *= A_MAX / n
            v = v + a * DT_S
            p = p + v * DT_S
            yaw = wrap_pi(yaw + wrap_pi(sp.yaw_rad - yaw) * (1.0 - math.exp(-DT_S / 0.3)))
        min_clear = min(min_clear, float(s[2] - p[2]))
        if out.docked:
            docked_at = k * DT_S
            break
    dock_yaw = g.memory.dock_yaw_rad if g.memory.dock_yaw_rad is not None else 0.0
    ideal = docked_pose(tuple(s.tolist()), dock_yaw, cfg.dock_height_m, cfg.dock_point_body_m)
    err = p - np.asarray(ideal.p_ned_m)
    yaw_err = math.degrees(wrap_pi(yaw - ideal.yaw_rad))
    return Result(
        g.state, docked_at, (float(err[0]), float(err[1]), float(err[2])), yaw_err, min_clear, max_step
    )


@pytest.mark.parametrize("run", RUNS, ids=lambda r: r.name)
def test_each_table5_start_docks_within_a_centimetre_in_under_a_minute(run: Run) -> None:
    r = fly(run)
    assert r.final_state is ApproachState.HOLD
    assert r.time_to_docked_s is not None and r.time_to_docked_s < 60.0
    assert math.hypot(*r.error_m) < 0.01, r.error_m
    assert abs(r.yaw_error_deg) < 0.5
    assert r.min_clearance_m >= 0.9, r.min_clearance_m
    assert r.max_setpoint_step_m <= CFG.max_step_m + 1e-9


def test_the_table5_heading_turns_60_deg_to_yaw_90_not_120_to_minus_90() -> None:
    run = RUNS[0]
    g = Guidance(CFG)
    now = 0
    p = run.start.position_ned_m
    for k in range(60):
        now = k * 50_000_000
        g.tick(
            TickInputs(
                OperatorCommand.ARM if k == 0 else OperatorCommand.NONE,
                AutopilotStatus(now, True, 3 if k == 0 else 6, 0, "", 2),  # armed in POSCTL, then OFFBOARD
                VehicleState(now, p, q_ned_frd=quat_from_euler(0, 0, math.radians(30))),
                SleeveEstimate(now, run.sleeve.position_ned_m, -math.pi / 2, (0.01,) * 3, 0.01, 9, now, True),
                now,
            ),
            now,
        )
    assert g.memory.dock_yaw_rad == pytest.approx(math.pi / 2)


def test_a_noisy_estimate_is_replanned_smoothly_and_still_docks() -> None:
    """1 cm of white noise on the estimate each tick: the command never steps and the docking still holds."""
    r = fly(RUNS[0], noise_m=0.01, seed=3)
    assert r.final_state is ApproachState.HOLD and r.time_to_docked_s is not None
    assert math.hypot(*r.error_m) < 0.05
    assert r.min_clearance_m >= 0.9
    assert r.max_setpoint_step_m <= CFG.max_step_m + 1e-9


def test_a_docking_point_offset_in_the_body_frame_is_honoured() -> None:
    cfg = GuidanceConfig(dock_point_body_m=(0.3, 0.1, 0.0))
    r = fly(RUNS[2], cfg=cfg)
    assert r.final_state is ApproachState.HOLD and r.time_to_docked_s is not None
    assert math.hypot(*r.error_m) < 0.01
