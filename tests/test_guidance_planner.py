"""The eq. 14 planner: docked pose, heading choice, limits, continuity, abort climb, per-state setpoints."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import GuidanceConfig
from companion.domain import ApproachState
from companion.geometry import rot_z, wrap_half_pi, wrap_pi
from companion.guidance.planner import (
    Limits,
    Pose,
    SetpointContext,
    abort_top,
    choose_dock_yaw,
    docked_pose,
    plan_waypoints,
    setpoint_for,
    step_toward,
)

CFG = GuidanceConfig()
LIM = Limits.from_config(CFG)
DT = 1.0 / CFG.rate_hz
EPS = 1e-9

coord = st.floats(-30.0, 30.0, allow_nan=False)
angle = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
poses = st.builds(lambda x, y, z, a: Pose((x, y, z), a), coord, coord, coord, angle)


def test_the_docked_pose_puts_the_body_origin_dock_height_above_the_sleeve_by_default() -> None:
    p = docked_pose((-14.5, 14.5, -11.1), math.pi / 2, 1.0)
    assert p.p_ned_m == pytest.approx((-14.5, 14.5, -12.1))
    assert p.yaw_rad == pytest.approx(math.pi / 2)


@given(
    st.tuples(coord, coord, coord),
    angle,
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    st.floats(0.3, 10.0),
)
def test_the_docked_pose_puts_the_docking_point_straight_above_the_sleeve(
    sleeve: tuple[float, float, float], yaw: float, point: tuple[float, float, float], height: float
) -> None:
    pose = docked_pose(sleeve, yaw, height, point)
    docking_point = np.asarray(pose.p_ned_m) + rot_z(pose.yaw_rad) @ np.asarray(point)
    assert docking_point == pytest.approx(np.asarray(sleeve) + np.array([0.0, 0.0, -height]), abs=1e-9)


@pytest.mark.parametrize(
    ("sleeve_deg", "heading_deg", "expected_deg"),
    [
        (90.0, 30.0, 90.0),  # the paper's table 5: turn 60 deg, not 120
        (-90.0, 30.0, 90.0),  # the same axis, reported modulo pi
        (90.0, -100.0, -90.0),
        (89.0, -170.0, -91.0),  # across the +-180 wrap
        (-1.0, 179.0, 179.0),
        (-1.0, -179.0, 179.0),
        (0.0, 10.0, 0.0),
        (0.0, 170.0, -180.0),  # wrapped onto [-pi, pi)
    ],
)
def test_the_dock_heading_is_the_sleeve_direction_nearer_the_current_heading(
    sleeve_deg: float, heading_deg: float, expected_deg: float
) -> None:
    yaw = choose_dock_yaw(math.radians(sleeve_deg), math.radians(heading_deg))
    assert math.degrees(wrap_pi(yaw - math.radians(expected_deg))) == pytest.approx(0.0, abs=1e-9)


@given(angle, angle)
def test_the_dock_heading_is_along_the_sleeve_and_at_most_90_deg_from_the_heading(
    sleeve: float, heading: float
) -> None:
    yaw = choose_dock_yaw(sleeve, heading)
    assert abs(wrap_half_pi(yaw - sleeve)) < 1e-9 or abs(abs(wrap_half_pi(yaw - sleeve)) - math.pi / 2) < 1e-9
    assert abs(wrap_pi(yaw - heading)) <= math.pi / 2 + 1e-9
    assert -math.pi <= yaw < math.pi


@given(angle, st.lists(st.floats(-0.02, 0.02), min_size=1, max_size=40))
def test_the_dock_heading_follows_a_wobbling_estimate_without_flipping(
    start: float, wobble: list[float]
) -> None:
    """An estimate reported modulo pi jumps from -pi/2 to +pi/2; the chosen heading must not."""
    base = math.pi / 2  # right on the reporting boundary
    chosen = choose_dock_yaw(wrap_half_pi(base), start)
    for w in wobble:
        nxt = choose_dock_yaw(wrap_half_pi(base + w), chosen)
        assert abs(wrap_pi(nxt - chosen)) <= 0.04 + 1e-9
        chosen = nxt


@given(poses, poses, st.floats(0.001, 0.2))
def test_one_step_respects_every_speed_limit_and_the_step_bound(cur: Pose, goal: Pose, dt: float) -> None:
    s = step_toward(cur, goal, dt, LIM)
    dp = np.asarray(s.pose.p_ned_m) - np.asarray(cur.p_ned_m)
    assert math.hypot(dp[0], dp[1]) <= LIM.speed_h_mps * dt + EPS
    assert abs(dp[2]) <= LIM.speed_v_mps * dt + EPS
    assert abs(wrap_pi(s.pose.yaw_rad - cur.yaw_rad)) <= LIM.yaw_rate_rps * dt + EPS
    assert float(np.linalg.norm(dp)) <= LIM.step_m + EPS
    assert s.v_ned_mps == pytest.approx(tuple(dp / dt), abs=1e-6)
    if s.reached:
        assert s.pose.p_ned_m == goal.p_ned_m
        assert abs(wrap_pi(s.pose.yaw_rad - goal.yaw_rad)) < 1e-12


@settings(max_examples=40)
@given(poses, poses)
def test_the_waypoints_follow_eq_14_and_arrive(start: Pose, goal: Pose) -> None:
    wps = plan_waypoints(start, goal, DT, LIM)
    assert wps[-1].p_ned_m == goal.p_ned_m
    p0, p1 = np.asarray(start.p_ned_m), np.asarray(goal.p_ned_m)
    d = p1 - p0
    dyaw = wrap_pi(goal.yaw_rad - start.yaw_rad)
    prev_t = 0.0
    for wp in wps[:-1]:
        # one parameter t for position and orientation (eq. 14), rising monotonically
        if float(np.dot(d, d)) > 1e-12:
            t = float(np.dot(np.asarray(wp.p_ned_m) - p0, d) / np.dot(d, d))
            assert np.asarray(wp.p_ned_m) == pytest.approx(p0 + t * d, abs=1e-7)
        else:
            t = wrap_pi(wp.yaw_rad - start.yaw_rad) / dyaw
        if abs(dyaw) > 1e-6 and abs(abs(dyaw) - math.pi) > 1e-6:
            assert wrap_pi(wp.yaw_rad - start.yaw_rad) == pytest.approx(t * dyaw, abs=1e-6)
        assert prev_t - 1e-9 <= t <= 1.0 + 1e-9
        prev_t = t
    # no faster than the limits allow
    need = max(
        math.hypot(d[0], d[1]) / LIM.speed_h_mps, abs(d[2]) / LIM.speed_v_mps, abs(dyaw) / LIM.yaw_rate_rps
    )
    assert len(wps) * DT >= need - DT


@given(poses, st.lists(poses, min_size=1, max_size=60))
def test_a_moving_goal_never_makes_the_command_step(start: Pose, goals: list[Pose]) -> None:
    cur = start
    for g in goals:
        nxt = step_toward(cur, g, DT, LIM).pose
        assert math.dist(nxt.p_ned_m, cur.p_ned_m) <= LIM.step_m + EPS
        assert math.dist(nxt.p_ned_m[:2], cur.p_ned_m[:2]) <= LIM.speed_h_mps * DT + EPS
        assert abs(wrap_pi(nxt.yaw_rad - cur.yaw_rad)) <= LIM.yaw_rate_rps * DT + EPS
        cur = nxt


def test_the_command_brakes_before_the_goal() -> None:
    wps = plan_waypoints(Pose((0.0, 0.0, 0.0), 0.0), Pose((0.0, 0.0, 2.0), 0.0), DT, LIM)
    speeds = [abs(b.p_ned_m[2] - a.p_ned_m[2]) / DT for a, b in itertools.pairwise(wps)]
    assert max(speeds) == pytest.approx(LIM.speed_v_mps)
    assert speeds[-1] < 0.3 * LIM.speed_v_mps


@given(st.floats(-30, 0), st.one_of(st.none(), st.floats(-30, 0)), st.floats(-30, 0))
def test_the_abort_top_is_never_below_the_hold_and_is_clear_of_the_sleeve(
    hold_z: float, sleeve_z: float | None, arm_z: float
) -> None:
    hold = Pose((1.0, 2.0, hold_z), 0.5)
    top = abort_top(hold, sleeve_z, arm_z, CFG)
    assert top.p_ned_m[:2] == hold.p_ned_m[:2] and top.yaw_rad == hold.yaw_rad
    assert top.p_ned_m[2] <= hold_z
    ceiling = arm_z - CFG.max_radius_m
    if sleeve_z is not None and sleeve_z - CFG.abort_climb_m >= ceiling:
        assert top.p_ned_m[2] <= sleeve_z - CFG.abort_climb_m + EPS
    assert top.p_ned_m[2] >= min(hold_z, ceiling) - EPS


def _ctx(**kw: object) -> SetpointContext:
    base: dict[str, object] = {
        "dt_s": DT,
        "time_in_state_s": 5.0,
        "hold": Pose((0.0, 0.0, -5.0), 0.3),
        "last": Pose((1.0, 0.0, -5.0), 0.2),
        "mid": Pose((3.0, 0.0, -3.0), 1.0),
        "dock": Pose((3.0, 0.0, -2.5), 1.0),
        "abort_top": Pose((1.0, 0.0, -9.0), 0.2),
    }
    base.update(kw)
    return SetpointContext(**base)  # type: ignore[arg-type]


def test_idle_streams_nothing() -> None:
    assert setpoint_for(ApproachState.IDLE, _ctx(), 0, CFG) is None


def test_hover_identify_holds_the_arming_pose_from_the_first_tick() -> None:
    sp = setpoint_for(ApproachState.HOVER_IDENTIFY, _ctx(last=None), 7, CFG)
    assert sp is not None and sp.p_ned_m == (0.0, 0.0, -5.0) and sp.yaw_rad == 0.3 and sp.t_ns == 7


@pytest.mark.parametrize(
    "state",
    [ApproachState.POSITION_ADJUST, ApproachState.ALTITUDE_ADJUST, ApproachState.HOLD],
    ids=lambda s: s.name,
)
def test_a_lost_target_freezes_the_command_with_zero_feed_forward(state: ApproachState) -> None:
    sp = setpoint_for(state, _ctx(target_lost=True), 0, CFG)
    assert sp is not None and sp.p_ned_m == (1.0, 0.0, -5.0) and sp.v_ned_mps == (0.0, 0.0, 0.0)
    moving = setpoint_for(state, _ctx(), 0, CFG)
    assert moving is not None and moving.p_ned_m != (1.0, 0.0, -5.0)


def test_position_adjust_heads_for_the_mid_waypoint_and_altitude_adjust_for_the_dock() -> None:
    pa = setpoint_for(ApproachState.POSITION_ADJUST, _ctx(last=Pose((3.0, 0.0, -3.00005), 1.0)), 0, CFG)
    aa = setpoint_for(ApproachState.ALTITUDE_ADJUST, _ctx(last=Pose((3.0, 0.0, -2.50005), 1.0)), 0, CFG)
    assert pa is not None and pa.p_ned_m == (3.0, 0.0, -3.0)
    assert aa is not None and aa.p_ned_m == (3.0, 0.0, -2.5)


@pytest.mark.parametrize("state", [ApproachState.ALTITUDE_ADJUST, ApproachState.HOLD], ids=lambda s: s.name)
def test_near_the_line_the_vertical_speed_is_the_final_descent_limit(state: ApproachState) -> None:
    """The dock pose 0.25 m lower (the estimate settled): the step down is flown at final_descent_speed_mps,
    in HOLD as in ALTITUDE_ADJUST, not at max_speed_v_mps."""
    assert CFG.final_descent_speed_mps < CFG.max_speed_v_mps
    last = Pose((3.0, 0.0, -2.0), 1.0)
    sp = setpoint_for(state, _ctx(last=last, dock=Pose((3.0, 0.0, -1.75), 1.0)), 0, CFG)
    assert sp is not None and sp.v_ned_mps is not None
    assert 0.0 < sp.p_ned_m[2] - last.p_ned_m[2] <= CFG.final_descent_speed_mps * DT + 1e-9
    assert sp.v_ned_mps[2] <= CFG.final_descent_speed_mps + 1e-9


def test_abort_holds_first_then_climbs() -> None:
    early = setpoint_for(ApproachState.ABORT, _ctx(time_in_state_s=CFG.target_lost_hold_s - 0.01), 0, CFG)
    late = setpoint_for(ApproachState.ABORT, _ctx(time_in_state_s=CFG.target_lost_hold_s), 0, CFG)
    assert early is not None and early.p_ned_m == (1.0, 0.0, -5.0)
    assert late is not None and late.p_ned_m[2] < -5.0 and late.p_ned_m[:2] == (1.0, 0.0)


def test_feed_forward_can_be_switched_off() -> None:
    sp = setpoint_for(ApproachState.POSITION_ADJUST, _ctx(feed_forward=False), 0, CFG)
    assert sp is not None and sp.v_ned_mps is None


def test_the_braking_deceleration_comes_from_the_configuration() -> None:
    soft = Limits.from_config(dataclasses.replace(CFG, brake_mps2=0.1))
    hard = Limits.from_config(dataclasses.replace(CFG, brake_mps2=2.0))
    a = Pose((0.0, 0.0, -10.0), 0.0)
    b = Pose((0.3, 0.0, -10.0), 0.0)
    dt = 1.0 / CFG.rate_hz
    # near the goal the allowed speed is sqrt(2 a d): a softer brake moves the command less per tick
    assert step_toward(a, b, dt, soft).pose.p_ned_m[0] < step_toward(a, b, dt, hard).pose.p_ned_m[0]
