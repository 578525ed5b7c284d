"""One guidance tick: the state machine, the planner and the envelope combined. Pure.

``guidance_step(memory, tick, now_ns, cfg) -> GuidanceOutput`` takes what the daemon observed this tick
(``TickInputs``) and the memory returned by the previous tick, and returns the new memory, the transition,
the setpoint to stream (None: stream nothing), whether to request OFFBOARD now, whether to ask PX4 to hold
(AUTO_LOITER) now, and notes to log.
``Guidance`` is a small holder of the memory for callers that prefer an object.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from companion.config import GuidanceConfig
from companion.domain import ApproachState, AutopilotStatus, Setpoint, SleeveEstimate, VehicleState
from companion.guidance.envelope import EnvelopeContext, apply_envelope
from companion.guidance.planner import (
    Pose,
    SetpointContext,
    abort_top,
    at_pose,
    choose_dock_yaw,
    docked_pose,
    pose_distance,
    setpoint_for,
)
from companion.guidance.state_machine import (
    ACTIVE_STATES,
    GuidanceInputs,
    OperatorCommand,
    Transition,
    autopilot_problem,
    follow_approached,
    next_state,
    should_hand_back,
    should_request_offboard,
    target_problem,
    vehicle_is_finite,
)

__all__ = ["Guidance", "GuidanceMemory", "GuidanceOutput", "TickInputs", "guidance_step"]

_TRACKING = frozenset({ApproachState.POSITION_ADJUST, ApproachState.ALTITUDE_ADJUST, ApproachState.HOLD})
_ACCEPTING = _TRACKING | {ApproachState.HOVER_IDENTIFY}


@dataclass(frozen=True)
class TickInputs:
    """What the daemon observed since the last tick."""

    command: OperatorCommand = OperatorCommand.NONE
    autopilot: AutopilotStatus | None = None
    vehicle: VehicleState | None = None
    estimate: SleeveEstimate | None = None
    t_last_frame_ns: int | None = None
    offboard_denied: bool = False  # a COMMAND_ACK refusing our DO_SET_MODE(OFFBOARD) arrived
    offboard_accepted: bool = False  # a COMMAND_ACK accepting it arrived (PX4 is in OFFBOARD from now)


@dataclass(frozen=True)
class GuidanceMemory:
    """Everything guidance remembers between ticks. ``GuidanceMemory()`` is the start (IDLE)."""

    state: ApproachState = ApproachState.IDLE
    t_state_entered_ns: int = 0
    t_last_tick_ns: int | None = None
    arm_pose: Pose | None = None
    arm_mode: tuple[int, int] | None = None  # (main, sub) PX4 mode when armed
    offboard_reached: bool = False  # PX4 accepted our OFFBOARD request, or a heartbeat showed OFFBOARD
    offboard_seen: bool = False  # a heartbeat showed OFFBOARD
    t_offboard_requested_ns: int | None = None
    sleeve: SleeveEstimate | None = None  # the last usable estimate (what the plan and the envelope use)
    identified: SleeveEstimate | None = None  # the jump reference: the estimate when POSITION_ADJUST began,
    # since moved toward each usable estimate at most max_target_drift_mps (follow_approached)
    identified_first: SleeveEstimate | None = None  # the estimate when POSITION_ADJUST began (the drift origin)
    dock_yaw_rad: float | None = None  # heading chosen for this approach (follows the estimate, never flips)
    last_setpoint: Setpoint | None = None  # the last emitted (enveloped) setpoint
    t_target_lost_since_ns: int | None = None
    t_in_dock_tolerance_since_ns: int | None = None
    docked: bool = False  # latched once within tolerance for hold_time_s in HOLD
    abort_top: Pose | None = None
    t_abort_top_since_ns: int | None = None
    t_hand_back_requested_ns: int | None = None  # ABORT: when PX4 was asked to hold


@dataclass(frozen=True)
class GuidanceOutput:
    memory: GuidanceMemory
    transition: Transition  # transition.state is the state of this tick
    setpoint: Setpoint | None  # stream this (None: stream nothing)
    request_offboard: bool  # send MAV_CMD_DO_SET_MODE(OFFBOARD) now
    envelope_reason: str  # what the envelope changed in this setpoint ("" when nothing)
    notes: tuple[str, ...]  # further events worth a log line (target lost/regained, docked)
    request_hand_back: bool = False  # send MAV_CMD_DO_SET_MODE(AUTO_LOITER) now (and keep streaming)

    @property
    def state(self) -> ApproachState:
        return self.transition.state

    @property
    def docked(self) -> bool:
        return self.memory.docked


def _pose_within_tolerance(pose: Pose, goal: Pose, cfg: GuidanceConfig) -> bool:
    d, dyaw = pose_distance(pose, goal)
    return d <= cfg.position_tolerance_m and dyaw <= math.radians(cfg.yaw_tolerance_deg)


def _within_tolerance(v: VehicleState | None, goal: Pose, cfg: GuidanceConfig) -> bool:
    if v is None or not vehicle_is_finite(v):
        return False
    return _pose_within_tolerance(Pose(v.p_ned_m, v.yaw_rad), goal, cfg)


def _last_pose(sp: Setpoint | None) -> Pose | None:
    return None if sp is None else Pose(sp.p_ned_m, sp.yaw_rad)


def _reached(mem: GuidanceMemory, goal: Pose | None, v: VehicleState | None, cfg: GuidanceConfig) -> bool:
    """Both the command and the vehicle are within tolerance of ``goal``.

    Not "the command is exactly at the goal": a live estimate moves the goal a little every tick, and the
    braking command would then never quite arrive.
    """
    last = _last_pose(mem.last_setpoint)
    return (goal is not None and last is not None and _pose_within_tolerance(last, goal, cfg)
            and _within_tolerance(v, goal, cfg))


def guidance_step(mem: GuidanceMemory, tick: TickInputs, now_ns: int, cfg: GuidanceConfig,
                  feed_forward: bool = True) -> GuidanceOutput:
    """Advance guidance by one tick at ``now_ns``. Pure: no clock, no I/O."""
    notes: list[str] = []
    dt_s = 1.0 / cfg.rate_hz
    if mem.t_last_tick_ns is not None:
        dt_s = min(max((now_ns - mem.t_last_tick_ns) * 1e-9, 0.0), 2.0 / cfg.rate_hz)

    ap = tick.autopilot
    ap_fresh = autopilot_problem(ap, now_ns, cfg) is None
    active = mem.state in ACTIVE_STATES
    offboard_seen = mem.offboard_seen or (active and ap is not None and ap_fresh and ap.offboard)
    offboard_reached = mem.offboard_reached or offboard_seen or (active and tick.offboard_accepted)
    base = GuidanceInputs(
        t_state_entered_ns=mem.t_state_entered_ns, command=tick.command, autopilot=ap,
        vehicle=tick.vehicle, estimate=tick.estimate, t_last_frame_ns=tick.t_last_frame_ns,
        arm_p_ned_m=mem.arm_pose.p_ned_m if mem.arm_pose is not None else None,
        offboard_reached=offboard_reached, t_offboard_requested_ns=mem.t_offboard_requested_ns,
        offboard_denied=tick.offboard_denied, t_target_lost_since_ns=mem.t_target_lost_since_ns,
        t_abort_top_since_ns=mem.t_abort_top_since_ns, offboard_acked_only=offboard_reached and not offboard_seen,
        arm_mode=mem.arm_mode, approached=mem.identified if mem.state in _TRACKING else None,
        t_hand_back_requested_ns=mem.t_hand_back_requested_ns)

    # 1. the target: take a usable estimate as the new reference; track how long it has been lost
    problem = target_problem(base, now_ns, cfg)
    sleeve, dock_yaw = mem.sleeve, mem.dock_yaw_rad
    if mem.state in _ACCEPTING and problem is None and tick.estimate is not None:
        sleeve = tick.estimate
        if dock_yaw is None:
            v = tick.vehicle
            ref = mem.arm_pose.yaw_rad if mem.arm_pose is not None else 0.0
            if v is not None and vehicle_is_finite(v):
                ref = v.yaw_rad
            dock_yaw = choose_dock_yaw(sleeve.yaw_rad, ref)
        else:
            dock_yaw = choose_dock_yaw(sleeve.yaw_rad, dock_yaw)
    identified = mem.identified
    if mem.state in _TRACKING and problem is None and tick.estimate is not None and identified is not None:
        identified = follow_approached(identified, tick.estimate, dt_s, cfg, mem.identified_first)
    lost_since = None
    if mem.state in _TRACKING and problem is not None:
        lost_since = mem.t_target_lost_since_ns if mem.t_target_lost_since_ns is not None else now_ns
        if mem.t_target_lost_since_ns is None:
            notes.append(f"target lost ({problem}): holding")
    elif mem.state in _TRACKING and mem.t_target_lost_since_ns is not None:
        notes.append("target regained: resuming")

    mid = dock = None
    if sleeve is not None and dock_yaw is not None:
        mid = docked_pose(sleeve.p_ned_m, dock_yaw, cfg.dock_height_m + cfg.delta_m, cfg.dock_point_body_m)
        dock = docked_pose(sleeve.p_ned_m, dock_yaw, cfg.dock_height_m, cfg.dock_point_body_m)

    # 2. the state
    mid_reached = mem.state is ApproachState.POSITION_ADJUST and _reached(mem, mid, tick.vehicle, cfg)
    dock_reached = mem.state is ApproachState.ALTITUDE_ADJUST and _reached(mem, dock, tick.vehicle, cfg)
    sm_inputs = dataclasses.replace(base, t_target_lost_since_ns=lost_since, mid_reached=mid_reached,
                                    dock_reached=dock_reached)
    tr = next_state(mem.state, sm_inputs, now_ns, cfg)
    state = tr.state
    new = dataclasses.replace(mem, t_last_tick_ns=now_ns, offboard_reached=offboard_reached,
                              offboard_seen=offboard_seen, sleeve=sleeve, dock_yaw_rad=dock_yaw,
                              identified=identified, t_target_lost_since_ns=lost_since)
    if state is not mem.state:
        new = dataclasses.replace(new, state=state, t_state_entered_ns=now_ns)
        if state is ApproachState.IDLE:
            new = GuidanceMemory(t_state_entered_ns=now_ns, t_last_tick_ns=now_ns)
        elif mem.state is ApproachState.IDLE:  # armed: a fresh approach around the current pose
            v = tick.vehicle
            assert v is not None and ap is not None  # entry_refusal checked them
            new = GuidanceMemory(state=state, t_state_entered_ns=now_ns, t_last_tick_ns=now_ns,
                                 arm_pose=Pose(v.p_ned_m, v.yaw_rad), arm_mode=(ap.main_mode, ap.sub_mode))
        elif state is ApproachState.POSITION_ADJUST and mem.state is ApproachState.HOVER_IDENTIFY:
            new = dataclasses.replace(new, identified=sleeve, identified_first=sleeve)
        elif state is ApproachState.ABORT:
            assert new.arm_pose is not None
            hold = _last_pose(new.last_setpoint) or new.arm_pose
            sleeve_z = new.sleeve.p_ned_m[2] if new.sleeve is not None else None
            top = abort_top(hold, sleeve_z, new.arm_pose.p_ned_m[2], cfg)
            new = dataclasses.replace(new, abort_top=top, t_target_lost_since_ns=None)
        if state not in _TRACKING:
            new = dataclasses.replace(new, t_target_lost_since_ns=None)

    # 3. the setpoint, through the envelope
    setpoint: Setpoint | None = None
    env_reason = ""
    if state is not ApproachState.IDLE:
        assert new.arm_pose is not None
        ctx = SetpointContext(
            dt_s=dt_s,
            time_in_state_s=(now_ns - new.t_state_entered_ns) * 1e-9, hold=new.arm_pose,
            last=_last_pose(new.last_setpoint), mid=mid, dock=dock, abort_top=new.abort_top,
            target_lost=new.t_target_lost_since_ns is not None, feed_forward=feed_forward)
        candidate = setpoint_for(state, ctx, now_ns, cfg)
        env = apply_envelope(candidate, EnvelopeContext(
            cfg, new.arm_pose.p_ned_m, new.arm_pose.yaw_rad,
            new.sleeve.p_ned_m if new.sleeve is not None else None, new.last_setpoint, tick.vehicle))
        setpoint, env_reason = env.setpoint, env.reason
        new = dataclasses.replace(new, last_setpoint=setpoint)
        if env.modified:
            notes.append(f"envelope: {env.reason}")

    # 4. progress that the next tick's transition looks at
    if state is ApproachState.HOLD and dock is not None and setpoint is not None:
        # docked only while the sleeve is seen: a hold on a lost target is in tolerance of a stale estimate
        inside = (new.t_target_lost_since_ns is None
                  and _pose_within_tolerance(Pose(setpoint.p_ned_m, setpoint.yaw_rad), dock, cfg)
                  and _within_tolerance(tick.vehicle, dock, cfg))
        since = None
        if inside:
            since = now_ns if new.t_in_dock_tolerance_since_ns is None else new.t_in_dock_tolerance_since_ns
        new = dataclasses.replace(new, t_in_dock_tolerance_since_ns=since)
        if not new.docked and since is not None and (now_ns - since) * 1e-9 >= cfg.hold_time_s:
            new = dataclasses.replace(new, docked=True)
            notes.append(f"docked: within {cfg.position_tolerance_m:g} m and {cfg.yaw_tolerance_deg:g} deg "
                         f"for {cfg.hold_time_s:g} s")
    top_pose = new.abort_top
    if (state is ApproachState.ABORT and top_pose is not None and setpoint is not None
            and new.t_abort_top_since_ns is None
            and at_pose(Pose(setpoint.p_ned_m, setpoint.yaw_rad), top_pose)):
        new = dataclasses.replace(new, t_abort_top_since_ns=now_ns)

    req_inputs = dataclasses.replace(base, t_state_entered_ns=new.t_state_entered_ns,
                                     offboard_reached=new.offboard_reached,
                                     t_offboard_requested_ns=new.t_offboard_requested_ns)
    request = should_request_offboard(state, req_inputs, now_ns, cfg)
    if request:
        new = dataclasses.replace(new, t_offboard_requested_ns=now_ns)
    hand_back = setpoint is not None and should_hand_back(state, dataclasses.replace(
        base, t_abort_top_since_ns=new.t_abort_top_since_ns,
        t_hand_back_requested_ns=new.t_hand_back_requested_ns), now_ns, cfg)
    if hand_back:
        new = dataclasses.replace(new, t_hand_back_requested_ns=now_ns)
    return GuidanceOutput(new, tr, setpoint, request, env_reason, tuple(notes), hand_back)


class Guidance:
    """Holds the memory between ticks: ``out = g.tick(TickInputs(...), now_ns)``."""

    def __init__(self, cfg: GuidanceConfig, feed_forward: bool = True) -> None:
        self._cfg = cfg
        self._ff = feed_forward
        self._memory = GuidanceMemory()

    @property
    def memory(self) -> GuidanceMemory:
        return self._memory

    @property
    def state(self) -> ApproachState:
        return self._memory.state

    def tick(self, tick: TickInputs, now_ns: int) -> GuidanceOutput:
        out = guidance_step(self._memory, tick, now_ns, self._cfg, self._ff)
        self._memory = out.memory
        return out
