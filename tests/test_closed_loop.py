"""The closed loop, all the real code: vehicle on UDP loopback, synthetic D455, the shipped ONNX detector,
localization, tracker, guidance, MAVLink, and a ground station that arms the approach."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
import yaml

from companion.config import Config
from companion.domain import ApproachState
from companion.infer.detector import Detector
from companion.sim.closed_loop import run_scenario
from companion.sim.scenario import load_scenario

pytestmark = pytest.mark.slow


def test_paper_run_reaches_hold_within_tolerance_with_the_shipped_detector():
    cfg = Config()
    scenario = load_scenario("paper-table5")
    result = asyncio.run(run_scenario(scenario, cfg, Detector(None, cfg.detector), only=["table5-1"]))
    (r,) = result.runs
    assert r.success and r.final_state == ApproachState.HOLD.name, r
    assert all(abs(e) <= 0.05 for e in r.error_m.values()), r.error_m
    assert abs(r.yaw_error_deg) <= 2.0
    assert r.min_clearance_m >= 0.9
    assert r.time_to_hold_s is not None and r.time_to_hold_s < 60.0
    assert r.setpoint_rate_hz == pytest.approx(cfg.guidance.rate_hz, rel=0.1)


def test_target_lost_mid_approach_holds_then_aborts_and_climbs(tmp_path: Path):
    """The camera stalls once the approach is under way: guidance freezes, then aborts and climbs."""
    path = tmp_path / "stall.yaml"
    path.write_text(yaml.safe_dump({"runs": [{
        "name": "stall", "sleeve": {"position_ned_m": [-14.5, 14.5, -11.1], "yaw_deg": 90},
        "start": {"position_ned_m": [-12.5, 14.5, -15.5], "yaw_deg": 30},
        "camera_stall_after_s": 5.0, "camera_stall_duration_s": 60.0, "timeout_s": 30}]}))
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text("camera: {width_px: 640, height_px: 480}\n")  # the configured camera is the one flown
    from companion.config import load_config
    cfg = load_config(cfg_path)
    result = asyncio.run(run_scenario(load_scenario(str(path)), cfg, "oracle"))
    (r,) = result.runs
    assert r.camera.startswith("640x480"), r.camera  # (it rendered 848x480 whatever the configuration)
    names = [s for _, s, _ in r.states]
    assert "ABORT" in names, r.states
    assert not r.success
    # never below the clearance while blind, and the abort climbed to abort_climb_m above the sleeve
    assert r.min_clearance_m >= 0.9
    t_abort = next(t for t, s, _ in r.states if s == "ABORT")
    at_abort = min(r.trajectory, key=lambda p: abs(p[0] - t_abort))
    height_at_abort_m = r.sleeve_ned_m[2] - at_abort[3]
    final_height_m = r.sleeve_ned_m[2] - r.trajectory[-1][3]
    assert final_height_m >= cfg.guidance.abort_climb_m - 0.15
    assert final_height_m >= height_at_abort_m - 0.05
    assert "IDLE" in names[names.index("ABORT"):]  # handed back after the abort


def test_a_docked_vehicle_holds_on_a_drifting_gnss_estimate(tmp_path: Path):
    """PX4's GNSS estimate wanders (0.3 m one-sigma, 60 s, the estimator scenario's GNSS runs): the sleeve
    drifts in the local frame while the vehicle holds over it. A jump reference fixed at identification, or a
    tracker that assumes a near-static local frame, took that drift for a jump or gated the sleeve out, and
    the hold aborted (7.6 s into it). The hold is 30 s: this seed's bias starts 0.59 m out (2 sigma) and
    relaxes towards zero, and by 40 s some realisations (the bias process draws per simulation step, so it
    varies with the wall-clock step sizes) walked past what guidance follows by design
    (``max_target_drift_h_m`` / ``_v_m`` plus ``max_target_jump_m``), where aborting is the designed
    answer: the 40-s hold failed 2 of 4 runs under load, before this session's changes as after."""
    path = tmp_path / "drift.yaml"
    path.write_text(yaml.safe_dump({"runs": [{
        "name": "drift", "sleeve": {"position_ned_m": [-14.5, 14.5, -11.1], "yaw_deg": 90},
        "start": {"position_ned_m": [-14.5, 15.5, -15.5], "yaw_deg": 30},
        "estimate_error": {"horizontal_m": 0.3, "vertical_m": 0.1, "tau_s": 60, "yaw_deg": 2.0},
        "hold_s": 30, "seed": 5, "timeout_s": 80}]}))
    result = asyncio.run(run_scenario(load_scenario(str(path)), Config(), "oracle"))
    (r,) = result.runs
    assert r.success, r.states
    assert r.hold_s >= 29.9 and r.hold_max_error_m is not None and r.hold_max_error_m < 0.1, r
    assert all(abs(e) <= 0.05 for e in r.error_m.values()), r.error_m
