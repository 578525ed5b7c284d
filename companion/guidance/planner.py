"""Waypoint planning (paper sec. 3.2, eq. 14) and the per-state setpoint: pure functions.

Eq. 14 interpolates position linearly and orientation by slerp between a start and an end pose, with one
parameter t in [0, 1]. ``step_toward`` advances t by one tick on the *remaining* segment from the last
commanded pose, so that the horizontal speed, the vertical speed, the yaw rate and the per-tick step all stay
within their limits and position and heading arrive together. Applied tick after tick with a fixed goal it
produces exactly the eq. 14 waypoints (``plan_waypoints``); when the goal moves (a better estimate) the plan
simply continues from where the command is, so the commanded pose never steps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import assert_never

import numpy as np

from companion.config import GuidanceConfig
from companion.domain import ApproachState, Setpoint, Vec3
from companion.geometry import quat_from_euler, quat_slerp, rot_z, yaw_from_quat
from companion.geometry import wrap_pi as _wrap_pi

__all__ = [
    "Limits",
    "Pose",
    "SetpointContext",
    "Step",
    "abort_top",
    "at_pose",
    "choose_dock_yaw",
    "docked_pose",
    "plan_waypoints",
    "pose_distance",
    "setpoint_for",
    "step_toward",
    "wrap_yaw",
]



def wrap_yaw(a: float) -> float:
    """Wrap onto [-pi, pi) like ``geometry.wrap_pi``, leaving angles already there bit-for-bit unchanged."""
    return a if -math.pi <= a < math.pi else _wrap_pi(a)


_REACHED_M = 1e-6
_REACHED_RAD = 1e-6
# Arrival braking: near the goal the speed is capped at sqrt(2 a d), so the command (and its velocity
# feed-forward) comes to rest smoothly instead of stopping dead at full speed (``guidance.brake_mps2``,
# ``guidance.brake_yaw_dps2``).


@dataclass(frozen=True)
class Pose:
    """A commanded vehicle pose: position in local NED and heading (the vehicle stays level)."""

    p_ned_m: Vec3
    yaw_rad: float


@dataclass(frozen=True)
class Limits:
    speed_h_mps: float
    speed_v_mps: float
    yaw_rate_rps: float
    step_m: float  # largest 3-D move of the command per tick
    brake_mps2: float = 0.5  # arrival deceleration (speed near the goal capped at sqrt(2 a d))
    brake_yaw_rps2: float = math.radians(90.0)

    @staticmethod
    def from_config(cfg: GuidanceConfig) -> Limits:
        return Limits(cfg.max_speed_h_mps, cfg.max_speed_v_mps, math.radians(cfg.max_yaw_rate_dps),
                      cfg.max_step_m, cfg.brake_mps2, math.radians(cfg.brake_yaw_dps2))


@dataclass(frozen=True)
class Step:
    pose: Pose
    v_ned_mps: Vec3  # velocity of the commanded trajectory over this step (feed-forward)
    reached: bool  # the command is at the goal


def pose_distance(a: Pose, b: Pose) -> tuple[float, float]:
    """(3-D position distance in m, absolute heading difference in rad)."""
    d = math.dist(a.p_ned_m, b.p_ned_m)
    return d, abs(wrap_yaw(b.yaw_rad - a.yaw_rad))


def at_pose(a: Pose, b: Pose) -> bool:
    """The two poses coincide (to 1e-6 m and 1e-6 rad): the command has arrived."""
    d, dyaw = pose_distance(a, b)
    return d <= _REACHED_M and dyaw <= _REACHED_RAD


def choose_dock_yaw(sleeve_yaw_rad: float, reference_yaw_rad: float) -> float:
    """Of the two headings along the sleeve axis (yaw, yaw + pi), the one nearer ``reference_yaw_rad``.

    Call it once with the vehicle heading when the approach first sees the sleeve, and afterwards with the
    previous choice as the reference: then the choice follows the estimate continuously and never flips.
    """
    a = wrap_yaw(sleeve_yaw_rad)
    b = wrap_yaw(sleeve_yaw_rad + math.pi)
    return a if abs(wrap_yaw(a - reference_yaw_rad)) <= abs(wrap_yaw(b - reference_yaw_rad)) else b


def docked_pose(sleeve_p_ned_m: Sequence[float], dock_yaw_rad: float, height_m: float,
                dock_point_body_m: Sequence[float] = (0.0, 0.0, 0.0)) -> Pose:
    """Vehicle pose that puts the docking point ``height_m`` straight above the sleeve centre.

    p = p_sleeve - R_ned_body(yaw) @ dock_point_body + (0, 0, -height), level attitude.
    """
    p = (np.asarray(sleeve_p_ned_m, dtype=np.float64)
         - rot_z(dock_yaw_rad) @ np.asarray(dock_point_body_m, dtype=np.float64)
         + np.array([0.0, 0.0, -height_m]))
    return Pose((float(p[0]), float(p[1]), float(p[2])), wrap_yaw(dock_yaw_rad))


def _axis_time_s(d: float, v_max: float, brake: float) -> float:
    """Time to cover ``d`` at ``min(v_max, sqrt(2 brake d))``, the speed allowed at this distance."""
    if d <= 0.0:
        return 0.0
    return d / min(v_max, math.sqrt(2.0 * brake * d))


def _segment_time_s(a: Pose, b: Pose, dt_s: float, lim: Limits) -> float:
    """The time the remaining segment a -> b takes at the speeds allowed now (the slowest axis decides)."""
    dx, dy, dz = (b.p_ned_m[i] - a.p_ned_m[i] for i in range(3))
    dyaw = abs(wrap_yaw(b.yaw_rad - a.yaw_rad))
    t = max(_axis_time_s(math.hypot(dx, dy), lim.speed_h_mps, lim.brake_mps2),
            _axis_time_s(abs(dz), lim.speed_v_mps, lim.brake_mps2),
            _axis_time_s(dyaw, lim.yaw_rate_rps, lim.brake_yaw_rps2))
    if dt_s > 0.0:
        t = max(t, math.sqrt(dx * dx + dy * dy + dz * dz) / lim.step_m * dt_s)
    return t


def _interpolate(a: Pose, b: Pose, t: float) -> Pose:
    """Eq. 14: P(t) = P_a (1 - t) + P_b t, q(t) = slerp(q_a, q_b, t)."""
    # P_a (1 - t) + P_b t, written so that a coordinate the segment does not change stays bit-exact
    p = tuple(a.p_ned_m[i] + t * (b.p_ned_m[i] - a.p_ned_m[i]) for i in range(3))
    q = quat_slerp(quat_from_euler(0.0, 0.0, a.yaw_rad), quat_from_euler(0.0, 0.0, b.yaw_rad), t)
    return Pose((p[0], p[1], p[2]), wrap_yaw(yaw_from_quat(q)))


def step_toward(current: Pose, goal: Pose, dt_s: float, lim: Limits) -> Step:
    """One tick of eq. 14 from ``current`` toward ``goal`` within the limits."""
    if dt_s <= 0.0:
        return Step(current, (0.0, 0.0, 0.0), at_pose(current, goal))
    total = _segment_time_s(current, goal, dt_s, lim)
    if total <= dt_s:
        nxt, reached = Pose(goal.p_ned_m, wrap_yaw(goal.yaw_rad)), True
    else:
        nxt, reached = _interpolate(current, goal, dt_s / total), False
    v = tuple((nxt.p_ned_m[i] - current.p_ned_m[i]) / dt_s for i in range(3))
    return Step(nxt, (v[0], v[1], v[2]), reached)


def plan_waypoints(start: Pose, goal: Pose, dt_s: float, lim: Limits,
                   max_n: int = 100_000) -> tuple[Pose, ...]:
    """The whole eq. 14 waypoint list from ``start`` to ``goal``, one per tick, ending at ``goal``.

    Every waypoint is eq. 14 at some t (position and heading at the same fraction of the way), t rising to 1.
    """
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    out: list[Pose] = []
    pose = start
    for _ in range(max_n):
        step = step_toward(pose, goal, dt_s, lim)
        pose = step.pose
        out.append(pose)
        if step.reached:
            return tuple(out)
    raise ValueError(f"no arrival within {max_n} ticks of {dt_s} s")


def abort_top(hold: Pose, sleeve_z_ned_m: float | None, arm_z_ned_m: float, cfg: GuidanceConfig) -> Pose:
    """Where ABORT climbs to: straight above ``hold``, ``abort_climb_m`` above the sleeve, never lower than
    ``hold`` and never above the envelope's ceiling (``max_radius_m`` above the arming position)."""
    z = hold.p_ned_m[2]
    if sleeve_z_ned_m is not None:
        z = min(z, sleeve_z_ned_m - cfg.abort_climb_m)
    z = max(z, min(hold.p_ned_m[2], arm_z_ned_m - cfg.max_radius_m))
    return Pose((hold.p_ned_m[0], hold.p_ned_m[1], z), hold.yaw_rad)


@dataclass(frozen=True)
class SetpointContext:
    """What ``setpoint_for`` needs besides the state."""

    dt_s: float  # time since the last tick
    time_in_state_s: float
    hold: Pose  # HOVER_IDENTIFY hold pose (the arming pose)
    last: Pose | None = None  # last emitted setpoint (None on the first tick of an approach)
    mid: Pose | None = None  # mid waypoint (None: no usable estimate yet)
    dock: Pose | None = None  # docked pose
    abort_top: Pose | None = None
    target_lost: bool = False  # freeze the command where it is
    feed_forward: bool = True


def _setpoint(pose: Pose, v: Vec3 | None, now_ns: int, reason: str, ff: bool) -> Setpoint:
    return Setpoint(now_ns, pose.p_ned_m, pose.yaw_rad, v if ff else None, reason)


def _go(goal: Pose | None, ctx: SetpointContext, now_ns: int, cfg: GuidanceConfig, reason: str,
        final_descent: bool = False) -> Setpoint:
    start = ctx.last if ctx.last is not None else ctx.hold
    if goal is None:
        return _setpoint(start, (0.0, 0.0, 0.0), now_ns, f"{reason}: no goal, holding", ctx.feed_forward)
    lim = Limits.from_config(cfg)
    if final_descent:  # the last metre down to the sleeve is flown slowly: no overshoot toward the line
        lim = dataclasses.replace(lim, speed_v_mps=min(lim.speed_v_mps, cfg.final_descent_speed_mps))
    step = step_toward(start, goal, ctx.dt_s, lim)
    return _setpoint(step.pose, step.v_ned_mps, now_ns, reason, ctx.feed_forward)


def _hold(ctx: SetpointContext, now_ns: int, reason: str) -> Setpoint:
    pose = ctx.last if ctx.last is not None else ctx.hold
    return _setpoint(pose, (0.0, 0.0, 0.0), now_ns, reason, ctx.feed_forward)


def setpoint_for(state: ApproachState, ctx: SetpointContext, now_ns: int,
                 cfg: GuidanceConfig) -> Setpoint | None:
    """The candidate setpoint for ``state`` (before the safety envelope); None: do not stream."""
    match state:
        case ApproachState.IDLE:
            return None
        case ApproachState.HOVER_IDENTIFY:
            return _go(ctx.hold, ctx, now_ns, cfg, "hover-identify: hold")
        case ApproachState.POSITION_ADJUST:
            if ctx.target_lost:
                return _hold(ctx, now_ns, "position-adjust: target lost, holding")
            return _go(ctx.mid, ctx, now_ns, cfg, "position-adjust: to the mid waypoint")
        case ApproachState.ALTITUDE_ADJUST:
            if ctx.target_lost:
                return _hold(ctx, now_ns, "altitude-adjust: target lost, holding")
            return _go(ctx.dock, ctx, now_ns, cfg, "altitude-adjust: down to dock height", final_descent=True)
        case ApproachState.HOLD:
            if ctx.target_lost:
                return _hold(ctx, now_ns, "hold: target lost, holding")
            # a correction of the docked pose (a settling estimate) is flown as slowly as the descent to it
            return _go(ctx.dock, ctx, now_ns, cfg, "hold: docked pose", final_descent=True)
        case ApproachState.ABORT:
            if ctx.time_in_state_s < cfg.target_lost_hold_s or ctx.abort_top is None:
                return _hold(ctx, now_ns, "abort: holding")
            return _go(ctx.abort_top, ctx, now_ns, cfg, "abort: climbing clear")
        case _:
            assert_never(state)
