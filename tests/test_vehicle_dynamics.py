"""The kinematic vehicle: pure dynamics, limits, wind, determinism."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geometry import quat_to_matrix, wrap_pi
from companion.sim.scenario import load_scenario
from companion.sim.vehicle import (
    EstimateError,
    KinematicVehicle,
    Target,
    VehicleLimits,
    WindModel,
    vehicle_for_run,
)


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


def test_the_vehicle_flies_its_estimate_so_the_truth_is_off_by_the_estimators_error() -> None:
    """PX4 holds its *estimated* position on the setpoint: with an estimator bias b the true position settles
    at target - b, and the heading at the target less the heading error."""
    err = EstimateError(horizontal_m=0.3, vertical_m=0.1, tau_s=1e6, yaw_deg=3.0)  # a bias that barely moves
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, seed=4, estimate_error=err)
    b0 = np.asarray(v.position_bias_m)
    assert np.linalg.norm(b0) > 0.01 and v.yaw_bias_rad != 0.0
    # at the start it holds where it is (its estimate is the target): no jump
    fly(v, 2.0)
    assert np.allclose(v.true_pose()[0], (0.0, 0.0, -10.0), atol=1e-3)
    v.set_target(Target((2.0, -1.0, -11.0), 0.5))
    fly(v, 25.0)
    p_est, _v, q_est = v.estimate()
    b = np.asarray(v.position_bias_m)
    assert np.allclose(p_est, (2.0, -1.0, -11.0), atol=5e-3)  # the estimate is on the target
    assert np.allclose(np.asarray(v.true_pose()[0]), np.array((2.0, -1.0, -11.0)) - b, atol=5e-3)
    assert v.truth().yaw_rad == pytest.approx(0.5 - v.yaw_bias_rad, abs=1e-3)
    # the published attitude is the true one turned by the heading error about the vertical
    R_est, R_true = quat_to_matrix(q_est), quat_to_matrix(v.true_pose()[1])
    yaw_est = math.atan2(R_est[1, 0], R_est[0, 0])
    assert yaw_est == pytest.approx(0.5, abs=1e-3)
    assert R_est[2] == pytest.approx(R_true[2], abs=1e-9)  # tilt unchanged


def test_the_estimator_bias_wanders_with_its_sigma_and_correlation_time() -> None:
    err = EstimateError(horizontal_m=0.2, vertical_m=0.05, tau_s=5.0, smoothing_s=0.0)
    samples = []
    for seed in range(6):
        v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, seed=seed, estimate_error=err)
        for _ in range(60):
            v.step(1.0)
            samples.append(v.position_bias_m)
    s = np.asarray(samples)
    assert s.std(axis=0) == pytest.approx([0.2, 0.2, 0.05], rel=0.25)
    a = s[:, 0].reshape(6, 60)
    lag5 = np.mean([np.corrcoef(r[:-5], r[5:])[0, 1] for r in a])
    assert 0.1 < lag5 < 0.7  # exp(-1) = 0.37 at one correlation time


def test_no_estimator_error_flies_as_before() -> None:
    a = KinematicVehicle((0.0, 0.0, -10.0), 0.3, seed=7, wind=WindModel((1.0, 0.0, 0.0), 0.5))
    b = KinematicVehicle((0.0, 0.0, -10.0), 0.3, seed=7, wind=WindModel((1.0, 0.0, 0.0), 0.5),
                         estimate_error=EstimateError())
    for v in (a, b):
        v.set_target(Target((3.0, 2.0, -12.0), 1.0))
        fly(v, 5.0)
    assert a.true_pose() == b.true_pose()
    assert a.estimate()[0] == a.true_pose()[0] and a.estimate()[2] == a.true_pose()[1]


def test_a_scenario_run_gives_its_vehicle_the_estimator_error() -> None:
    from companion.sim.scenario import parse_scenario

    data = {"runs": [{"sleeve": {"position_ned_m": [0, 0, -10]}, "start": {"position_ned_m": [0, 0, -12]},
                      "estimate_error": {"horizontal_m": 0.1, "vertical_m": 0.02, "tau_s": 20, "yaw_deg": 1.5}}]}
    run = parse_scenario(data, "t", "t.yaml").runs[0]
    v = vehicle_for_run(run)
    assert v.estimate_error == EstimateError(0.1, 0.02, 20.0, 1.5, 5.0)
    assert v.true_pose()[0] == (0.0, 0.0, -12.0)
    assert v.estimate()[0] != v.true_pose()[0]


@pytest.mark.parametrize(("err", "where"), [
    ({"yaw_deg": -1}, "runs[0].estimate_error.yaw_deg"),
    ({"tau_s": 0}, "runs[0].estimate_error.tau_s"),
    ({"smoothing_s": -1}, "runs[0].estimate_error.smoothing_s"),
    ({"bias_m": 0.1}, "runs[0].estimate_error.bias_m: unknown key"),
    ([0.1], "runs[0].estimate_error: expected a mapping"),
])
def test_a_bad_estimator_error_names_its_key(err: object, where: str) -> None:
    from companion.sim.scenario import ScenarioError, parse_scenario

    data = {"runs": [{"sleeve": {"position_ned_m": [0, 0, -10]}, "start": {"position_ned_m": [0, 0, -12]},
                      "estimate_error": err}]}
    with pytest.raises(ScenarioError, match=re.escape(where)):
        parse_scenario(data, "t", "runs")


def test_the_smoothed_estimator_bias_moves_little_within_a_second() -> None:
    """The EKF blends the GNSS error in over seconds: with the lag, a 0.3 m / 60 s bias moves about 1 cm in a
    second (5 cm without it), while its spread over minutes stays."""
    steps = {}
    spread = {}
    for lag in (0.0, 5.0):
        d1, vals = [], []
        for seed in range(4):
            v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, seed=seed,
                                 estimate_error=EstimateError(horizontal_m=0.3, tau_s=60.0, smoothing_s=lag))
            prev = np.asarray(v.position_bias_m)
            for _ in range(300):
                v.step(1.0)
                b = np.asarray(v.position_bias_m)
                d1.append(b[0] - prev[0])
                vals.append(b[0])
                prev = b
        steps[lag] = float(np.std(d1))
        spread[lag] = float(np.std(vals))
    assert steps[0.0] == pytest.approx(0.3 * math.sqrt(2.0 / 60.0), rel=0.2)
    assert steps[5.0] < 0.4 * steps[0.0]
    assert spread[5.0] == pytest.approx(spread[0.0], rel=0.35)


def test_the_published_velocity_carries_the_rate_of_the_estimators_bias() -> None:
    v = KinematicVehicle((0.0, 0.0, -10.0), 0.0, seed=3,
                         estimate_error=EstimateError(horizontal_m=0.3, tau_s=60.0, smoothing_s=5.0))
    errs, rates = [], []
    for _ in range(200):
        b0 = np.asarray(v.position_bias_m)
        vel = np.asarray(v.estimate()[1])
        v.step(0.05)
        rate = (np.asarray(v.position_bias_m) - b0) / 0.05
        errs.append(np.linalg.norm(vel - np.asarray(v.truth().v_ned_mps) - rate))
        rates.append(np.linalg.norm(rate))
    # the published velocity less the true one is the bias rate (to the roughness of the raw process)
    assert float(np.median(errs)) < 0.25 * float(np.median(rates))
