"""The kinematic vehicle: pure dynamics, limits, wind, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geometry import quat_to_matrix, wrap_pi
from companion.sim.scenario import load_scenario
from companion.sim.vehicle import KinematicVehicle, Target, VehicleLimits, WindModel, vehicle_for_run


def fly(v: KinematicVehicle, seconds: float, dt_s: float = 0.02) -> tuple[float, float, float]:
    """Fly and return the largest horizontal speed, vertical speed and yaw rate seen."""
    max_h = max_v = max_r = 0.0
    for _ in range(round(seconds / dt_s)):
        v.step(dt_s)
        s = v.truth()
        max_h = max(max_h, math.hypot(s.v_ned_mps[0], s.v_ned_mps[1]))
        max_v = max(max_v, abs(s.v_ned_mps[2]))
        max_r = max(max_r, abs(s.yaw_rate_rad_s))
    return max_h, max_v, max_r


@given(st.floats(-8, 8), st.floats(-8, 8), st.floats(-4, 4), st.floats(-3.1, 3.1))
@settings(max_examples=15, deadline=None)
def test_the_vehicle_converges_to_a_setpoint_within_its_limits(dx: float, dy: float, dz: float,
                                                                 yaw: float) -> None:
    lim = VehicleLimits()
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, limits=lim)
    goal = (dx, dy, -10.0 + dz)
    v.set_target(Target(goal, yaw))
    max_h, max_v, max_r = fly(v, 25.0)
    s = v.truth()
    assert np.linalg.norm(np.subtract(s.p_ned_m, goal)) < 0.02
    assert abs(wrap_pi(s.yaw_rad - yaw)) < math.radians(0.5)
    assert max_h <= lim.max_speed_h_mps + 1e-9
    assert max_v <= lim.max_speed_v_mps + 1e-9
    assert max_r <= lim.max_yaw_rate_rad_s + 1e-9


def test_a_long_move_reaches_the_speed_limit_but_not_beyond() -> None:
    lim = VehicleLimits(max_speed_h_mps=1.5)
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, limits=lim)
    v.set_target(Target((20.0, 0.0, -10.0), 0.0))
    max_h, _, _ = fly(v, 8.0)
    assert max_h == pytest.approx(1.5, abs=1e-6)
    # acceleration limit: after 0.2 s it cannot be faster than a_max * 0.2
    v2 = KinematicVehicle((0.0, 0.0, -10.0), 0.0, limits=lim)
    v2.set_target(Target((20.0, 0.0, -10.0), 0.0))
    v2.step(0.2)
    assert v2.truth().v_ned_mps[0] <= lim.max_accel_h_mps2 * 0.2 + 1e-9


def test_steady_wind_is_rejected_and_gusts_only_perturb_the_hover() -> None:
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, wind=WindModel((3.0, -2.0, 0.0), 0.0))
    fly(v, 30.0)
    assert np.linalg.norm(np.subtract(v.truth().p_ned_m, (0.0, 0.0, -10.0))) < 0.02
    g = KinematicVehicle((0.0, 0.0, -10.0), 0.0, wind=WindModel((0.0, 0.0, 0.0), 2.0), seed=3)
    errs = []
    for _ in range(1500):
        g.step(0.02)
        errs.append(np.linalg.norm(np.subtract(g.truth().p_ned_m, (0.0, 0.0, -10.0))))
    assert 0.005 < max(errs) < 1.5


def test_same_seed_gives_the_same_flight_and_the_step_size_barely_matters() -> None:
    def final(seed: int, dt_s: float) -> tuple[float, float, float]:
        v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, wind=WindModel((1.0, 0.0, 0.0), 1.0), seed=seed)
        v.set_target(Target((5.0, 1.0, -9.0), 1.0))
        for _ in range(round(10.0 / dt_s)):
            v.step(dt_s)
        return v.truth().p_ned_m
    assert final(7, 0.02) == final(7, 0.02)
    assert final(7, 0.02) != final(8, 0.02)
    a = KinematicVehicle((0.0, 0.0, -10.0), 0.0)
    b = KinematicVehicle((0.0, 0.0, -10.0), 0.0)
    for v in (a, b):
        v.set_target(Target((5.0, 1.0, -9.0), 1.0))
    for _ in range(100):
        a.step(0.1)
    for _ in range(1000):
        b.step(0.01)
    assert np.allclose(a.truth().p_ned_m, b.truth().p_ned_m, atol=1e-9)


def test_accelerating_north_pitches_the_nose_down() -> None:
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0)
    v.set_target(Target((10.0, 0.0, -10.0), 0.0))
    v.step(0.1)
    _, q = v.true_pose()
    R = quat_to_matrix(q)
    assert R[2, 0] > 0.05  # body x (nose) points partly down: pitched forward
    assert abs(R[2, 1]) < 1e-6


def test_the_published_estimate_has_seeded_noise_and_the_truth_has_none() -> None:
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, position_noise_m=0.05, seed=1)
    est = np.array([v.estimate()[0] for _ in range(400)])
    assert est.std(axis=0) == pytest.approx([0.05] * 3, rel=0.2)
    assert v.true_pose()[0] == (0.0, 0.0, -10.0)


def test_a_vehicle_for_a_scenario_run_starts_at_its_start_pose() -> None:
    run = load_scenario("paper-table5").runs[0]
    v = vehicle_for_run(run)
    p, _q = v.true_pose()
    assert p == run.start.position_ned_m
    assert math.degrees(v.truth().yaw_rad) == pytest.approx(run.start.yaw_deg)
    fly(v, 2.0)
    assert np.allclose(v.true_pose()[0], run.start.position_ned_m, atol=1e-6)
