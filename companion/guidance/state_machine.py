"""The approach state machine (DESIGN.md "Approach states"): pure functions of the inputs and the time.

``next_state(state, inputs, now_ns, cfg) -> Transition`` picks the next state; every change carries a
reason the daemon logs and sends as STATUSTEXT. ``entry_refusal`` says why an arm command is refused,
``should_request_offboard`` when to send MAV_CMD_DO_SET_MODE(OFFBOARD), ``should_hand_back`` when to ask PX4
to hold (AUTO_LOITER) at the end of an abort, and ``link_problem`` /
``target_problem`` name what is wrong with the autopilot link or the target (None: nothing).

Timing rules (all ages are ``now_ns`` minus a timestamp; a limit is exceeded only when strictly passed,
except the target-lost abort, which fires once the loss has lasted ``target_lost_abort_s``):
- link lost: heartbeat older than ``heartbeat_timeout_s`` (2.5 s: one of PX4's 1 Hz heartbeats may be lost),
  vehicle position older than ``link_timeout_s``, or the link marked disconnected;
- target lost: no/non-finite/unconfident estimate, estimate or frames older than ``frame_stale_s``, an
  estimate whose waypoints would lie outside the envelope, or (once the vehicle flies to it) an estimate
  that jumped away from the sleeve being approached (see ``target_problem``);
- OFFBOARD: "reached" once PX4 acknowledged our DO_SET_MODE(OFFBOARD) as accepted or a heartbeat showed
  OFFBOARD; "left" only when a heartbeat shows another mode after one has shown OFFBOARD (PX4 sends the ACK
  just before its status, so a heartbeat right after the ACK may still show the old mode). Until a heartbeat
  shows OFFBOARD, one showing a mode other than the one armed in (and other than OFFBOARD) is a take-over
  (the pilot, or a PX4 failsafe such as RTL): the approach ends and OFFBOARD is not requested.
An abort goes to ABORT (climb clear, hold, hand back) once OFFBOARD was reached *or requested* (PX4 may be
in OFFBOARD before its 1 Hz heartbeat says so); only when OFFBOARD was never requested, or was refused,
does it go straight to IDLE: we were never in control, so there is nothing to climb and the stream stops.
The hand-back keeps the stream: after ``abort_hold_s`` at the top, guidance asks PX4 to hold (AUTO_LOITER)
and goes on streaming the top until a heartbeat received after that request shows PX4 in AUTO_LOITER
("abort complete: PX4 holds"; any other mode change ends it through the exits above), or until
``hand_back_timeout_s`` has passed (then the stream stops and, should PX4 still be in OFFBOARD, its own
offboard-loss failsafe acts): a mode change delayed by less than ``hand_back_timeout_s`` (lost commands,
resent meanwhile) no longer leaves PX4 in OFFBOARD without setpoints; a refused one still does.
The approach may be armed only while PX4 holds position itself (POSCTL or AUTO_LOITER, ``ARMABLE_MODES``)
and the vehicle hovers (slower than ``arm_max_speed_mps``); until OFFBOARD is requested it must stay within
``arm_max_drift_m`` of the arming position at that speed (``drift_problem``), else the approach ends: the
arming pose streamed in HOVER_IDENTIFY must never pull the vehicle back against the pilot.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import assert_never

from companion.config import GuidanceConfig
from companion.domain import ApproachState, AutopilotStatus, SleeveEstimate, Vec3, VehicleState
from companion.geometry import wrap_half_pi

__all__ = [
    "ACTIVE_STATES",
    "ARMABLE_MODES",
    "MAV_LANDED_STATE_IN_AIR",
    "OFFBOARD_ACCEPT_TIMEOUT_S",
    "GuidanceInputs",
    "OperatorCommand",
    "Transition",
    "autopilot_problem",
    "drift_problem",
    "entry_refusal",
    "estimate_is_finite",
    "follow_approached",
    "frames_problem",
    "link_problem",
    "next_state",
    "should_hand_back",
    "should_request_offboard",
    "target_lost_s",
    "target_problem",
    "vehicle_is_finite",
]

# The default of ``guidance.offboard_accept_timeout_s`` (kept for callers that imported the constant).
OFFBOARD_ACCEPT_TIMEOUT_S = 3.0
MAV_LANDED_STATE_IN_AIR = 2  # MAV_LANDED_STATE_IN_AIR
# (PX4 custom main mode, sub mode) the approach may be armed in: the vehicle holds its position by itself.
AUTO_LOITER_MODE = (4, 3)  # (px4.MainMode.AUTO, px4.AutoSubMode.LOITER): what the abort's hand-back asks for
ARMABLE_MODES = frozenset({(3, 0), AUTO_LOITER_MODE})  # POSCTL, AUTO_LOITER

ACTIVE_STATES = frozenset(s for s in ApproachState if s is not ApproachState.IDLE)


class OperatorCommand(enum.Enum):
    """The ground station's command event of this tick (MAV_CMD_USER_1 param1 = 1 arm, 0 abort)."""

    NONE = "none"
    ARM = "arm"
    ABORT = "abort"


@dataclass(frozen=True)
class GuidanceInputs:
    """Everything ``next_state`` looks at. Timestamps are on the companion monotonic clock (ns).

    ``controller.guidance_step`` builds these from the daemon's per-tick inputs and its own memory.
    """

    t_state_entered_ns: int  # when the current state was entered (HOVER_IDENTIFY: when streaming began)
    command: OperatorCommand = OperatorCommand.NONE
    autopilot: AutopilotStatus | None = None
    vehicle: VehicleState | None = None
    estimate: SleeveEstimate | None = None
    t_last_frame_ns: int | None = None  # newest camera frame seen (None: none yet)
    arm_p_ned_m: Vec3 | None = None  # vehicle position when the approach was armed (envelope centre)
    offboard_reached: bool = False  # PX4 was in OFFBOARD at some point since this approach was armed
    t_offboard_requested_ns: int | None = None  # when DO_SET_MODE(OFFBOARD) was sent (None: not yet)
    offboard_denied: bool = False  # the autopilot answered that DO_SET_MODE with a refusal
    t_target_lost_since_ns: int | None = None  # first tick of the current target loss (None: not lost)
    mid_reached: bool = False  # commanded and vehicle pose at the mid waypoint, within tolerance
    dock_reached: bool = False  # commanded and vehicle pose at the docked pose, within tolerance
    t_abort_top_since_ns: int | None = None  # ABORT: when the climb reached its top (None: not yet)
    offboard_acked_only: bool = False  # reached through PX4's ACK alone: no heartbeat has shown OFFBOARD yet
    arm_mode: tuple[int, int] | None = None  # (main, sub) PX4 mode the approach was armed in
    approached: SleeveEstimate | None = None  # the sleeve identified when the vehicle began to fly to it
    t_hand_back_requested_ns: int | None = None  # ABORT: when PX4 was asked to hold (None: not yet)


@dataclass(frozen=True)
class Transition:
    """The state for this tick and why; ``reason`` is empty when nothing worth reporting happened."""

    state: ApproachState
    reason: str = ""


def _age_s(now_ns: int, t_ns: int) -> float:
    return (now_ns - t_ns) * 1e-9


# Frames and estimates are stamped on the same monotonic clock as ``now_ns``, at or before it (a tick may read
# the clock a little before the newest frame lands). Stamped further ahead than this, the stamp is wrong, and
# its age cannot say whether the data is fresh: bad data, so hold.
MAX_FUTURE_STAMP_S = 0.1


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def vehicle_is_finite(v: VehicleState) -> bool:
    return _finite(*v.p_ned_m, *v.v_ned_mps, *v.q_ned_frd) and any(abs(c) > 1e-9 for c in v.q_ned_frd)


def estimate_is_finite(e: SleeveEstimate) -> bool:
    return _finite(*e.p_ned_m, e.yaw_rad)


def autopilot_problem(ap: AutopilotStatus | None, now_ns: int, cfg: GuidanceConfig) -> str | None:
    """What is wrong with the autopilot's heartbeat (none, disconnected, older than ``heartbeat_timeout_s``),
    or None."""
    if ap is None:
        return "no heartbeat from the autopilot"
    if not ap.connected:
        return "link to the autopilot lost"
    age = _age_s(now_ns, ap.t_ns)
    if age > cfg.heartbeat_timeout_s:
        return f"no autopilot heartbeat for {age:.1f} s"
    return None


def link_problem(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> str | None:
    """What is wrong with the autopilot link or the vehicle state, or None."""
    problem = autopilot_problem(inputs.autopilot, now_ns, cfg)
    if problem is not None:
        return problem
    v = inputs.vehicle
    if v is None:
        return "no vehicle position from the autopilot"
    if not vehicle_is_finite(v):
        return "vehicle position not finite"
    age = _age_s(now_ns, v.t_ns)
    if age > cfg.link_timeout_s:
        return f"no vehicle position for {age:.1f} s"
    return None


def frames_problem(t_last_frame_ns: int | None, now_ns: int, cfg: GuidanceConfig) -> str | None:
    """Why the camera frames cannot be relied on now (none yet, older than ``frame_stale_s``, or stamped more
    than ``MAX_FUTURE_STAMP_S`` ahead of ``now_ns``), or None."""
    if t_last_frame_ns is None:
        return "no camera frames"
    frame_age = _age_s(now_ns, t_last_frame_ns)
    if frame_age < -MAX_FUTURE_STAMP_S:
        return f"camera frames stamped {-frame_age:.2f} s in the future"
    if frame_age > cfg.frame_stale_s:
        return f"camera frames stale ({frame_age:.2f} s old)"
    return None


def target_problem(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> str | None:
    """Why the sleeve estimate cannot be flown to now, or None.

    An estimate is usable when it is finite, confident, seen within ``frame_stale_s``, the camera frames are
    fresh, (once armed) its waypoints lie inside the envelope: the body origin (the sleeve less the docking
    point's horizontal offset, whatever the heading) within ``max_radius_m`` of the arming position
    horizontally, the mid waypoint not more than ``max_radius_m`` above it and the docked pose not more than
    that below it; and (once the vehicle flies to the sleeve) it lies within ``max_target_jump_m`` and
    ``max_target_jump_deg`` of the sleeve identified then (``approached``, which since follows usable
    estimates no faster than ``max_target_drift_mps`` / ``max_target_drift_dps`` and no further than
    ``max_target_drift_h_m`` / ``_v_m`` / ``_yaw_deg`` in all: ``follow_approached``): another sleeve, or
    an estimate walking away faster or further than the drift of PX4's position estimate, is never
    followed.
    """
    problem = frames_problem(inputs.t_last_frame_ns, now_ns, cfg)
    if problem is not None:
        return problem
    e = inputs.estimate
    if e is None:
        return "no sleeve estimate"
    if not estimate_is_finite(e):
        return "sleeve estimate not finite"
    if not e.confident:
        return "sleeve estimate not confident"
    seen_age = e.age_s(now_ns)
    if seen_age < -MAX_FUTURE_STAMP_S:
        return f"sleeve estimate stamped {-seen_age:.2f} s in the future"
    if seen_age > cfg.frame_stale_s:
        return f"sleeve not seen for {seen_age:.2f} s"
    arm = inputs.arm_p_ned_m
    if arm is not None:
        # the waypoints' body origin: the sleeve minus the rotated docking point, raised by the height
        dp = cfg.dock_point_body_m
        dh = math.hypot(e.p_ned_m[0] - arm[0], e.p_ned_m[1] - arm[1]) + math.hypot(dp[0], dp[1])
        z_mid = e.p_ned_m[2] - dp[2] - cfg.dock_height_m - cfg.delta_m
        z_dock = e.p_ned_m[2] - dp[2] - cfg.dock_height_m
        if dh > cfg.max_radius_m or z_mid < arm[2] - cfg.max_radius_m or z_dock > arm[2] + cfg.max_radius_m:
            return f"sleeve estimate outside the {cfg.max_radius_m:g} m envelope around the arming position"
    ref = inputs.approached
    if ref is not None:
        jump_m = math.dist(e.p_ned_m, ref.p_ned_m)
        jump_deg = math.degrees(abs(wrap_half_pi(e.yaw_rad - ref.yaw_rad)))
        if not (jump_m <= cfg.max_target_jump_m and jump_deg <= cfg.max_target_jump_deg):
            return (f"sleeve estimate jumped {jump_m:.2f} m / {jump_deg:.0f} deg from the sleeve being "
                    "approached")
    return None


def follow_approached(ref: SleeveEstimate, estimate: SleeveEstimate, dt_s: float, cfg: GuidanceConfig,
                      origin: SleeveEstimate | None = None) -> SleeveEstimate:
    """The sleeve being approached (the jump reference), moved toward a usable ``estimate`` by at most
    ``max_target_drift_mps * dt_s`` (straight toward it) and ``max_target_drift_dps * dt_s`` in yaw, and
    kept within ``max_target_drift_h_m`` horizontally, ``max_target_drift_v_m`` vertically and
    ``max_target_drift_yaw_deg`` of ``origin`` (the sleeve as identified; None: ``ref``'s own pose is the
    origin, so it cannot move beyond the limits from there).

    PX4's position estimate drifts (a GNSS fix wanders by decimetres a minute), and the sleeve, fixed in the
    world, drifts with it in the local frame: a reference fixed at identification would call that drift a
    jump and abort a good approach, or hold on a frozen reference while the vehicle flies its drifting
    estimate (the ``estimator`` scenario). The reference follows slow drift only: a jump to another sleeve
    outruns it; while the target is lost (the caller moves it only for a usable estimate) it does not move;
    and in all it moves no further than the limits, so a slowly walking estimate (a sinking one above all)
    is followed that far and no further, and beyond it by ``max_target_jump_m`` at most before the target
    counts as lost."""
    dt = max(0.0, dt_s)
    o = origin if origin is not None else ref
    step_m = cfg.max_target_drift_mps * dt
    d = [e - r for e, r in zip(estimate.p_ned_m, ref.p_ned_m, strict=True)]
    dist = math.sqrt(sum(x * x for x in d))
    k = 1.0 if dist <= step_m else step_m / dist
    p = [ref.p_ned_m[i] + k * d[i] for i in range(3)]
    # the total limits, from the origin
    dn, de = p[0] - o.p_ned_m[0], p[1] - o.p_ned_m[1]
    dh = math.hypot(dn, de)
    if dh > cfg.max_target_drift_h_m:
        f = cfg.max_target_drift_h_m / dh
        p[0], p[1] = o.p_ned_m[0] + dn * f, o.p_ned_m[1] + de * f
    lim_v = cfg.max_target_drift_v_m
    p[2] = min(o.p_ned_m[2] + lim_v, max(o.p_ned_m[2] - lim_v, p[2]))
    step_rad = math.radians(cfg.max_target_drift_dps) * dt
    dyaw = wrap_half_pi(estimate.yaw_rad - ref.yaw_rad)
    yaw = wrap_half_pi(ref.yaw_rad + max(-step_rad, min(step_rad, dyaw)))
    lim_yaw = math.radians(cfg.max_target_drift_yaw_deg)
    off = wrap_half_pi(yaw - o.yaw_rad)
    if abs(off) > lim_yaw:
        yaw = wrap_half_pi(o.yaw_rad + math.copysign(lim_yaw, off))
    return dataclasses.replace(ref, p_ned_m=(p[0], p[1], p[2]), yaw_rad=yaw)


def target_lost_s(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> float:
    """How long the target has been lost (0 when it is usable now)."""
    if target_problem(inputs, now_ns, cfg) is None:
        return 0.0
    if inputs.t_target_lost_since_ns is None:
        return 0.0
    return max(0.0, _age_s(now_ns, inputs.t_target_lost_since_ns))


def entry_refusal(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> str | None:
    """Why an arm command must be refused now (the daemon answers DENIED with this text), or None."""
    problem = link_problem(inputs, now_ns, cfg)
    if problem is not None:
        return problem
    ap = inputs.autopilot
    assert ap is not None  # link_problem checked it
    if not ap.armed:
        return "vehicle not armed"
    if ap.landed_state != MAV_LANDED_STATE_IN_AIR:
        return f"vehicle not in air (landed state {ap.landed_state})"
    if (ap.main_mode, ap.sub_mode) not in ARMABLE_MODES:
        return f"autopilot in {ap.mode_name or ap.main_mode}, not POSCTL or AUTO_LOITER"
    assert inputs.vehicle is not None  # link_problem checked it
    speed = _too_fast_mps(inputs.vehicle, cfg)
    if speed is not None:
        return f"vehicle moving at {speed:.2f} m/s (arm in a steady hover, below {cfg.arm_max_speed_mps:g} m/s)"
    return None


def _too_fast_mps(v: VehicleState, cfg: GuidanceConfig) -> float | None:
    """The vehicle's speed when it is above ``arm_max_speed_mps`` (no steady hover), else None."""
    speed = math.hypot(*v.v_ned_mps)
    return speed if speed > cfg.arm_max_speed_mps else None


def drift_problem(inputs: GuidanceInputs, cfg: GuidanceConfig) -> str | None:
    """Before OFFBOARD: why the vehicle is no longer the steady hover the approach was armed in, or None.

    HOVER_IDENTIFY streams the arming pose; OFFBOARD engaged far from it, or while the pilot flies, would
    pull the vehicle back against the pilot. A vehicle without a finite state is left to ``link_problem``.
    """
    v, arm = inputs.vehicle, inputs.arm_p_ned_m
    if v is None or arm is None or not vehicle_is_finite(v):
        return None
    drift_m = math.dist(v.p_ned_m, arm)
    if drift_m > cfg.arm_max_drift_m:
        return f"vehicle moved {drift_m:.2f} m from the arming position before OFFBOARD"
    speed = _too_fast_mps(v, cfg)
    if speed is not None:
        return f"vehicle moving at {speed:.2f} m/s before OFFBOARD"
    return None


def mode_request_window_s(cfg: GuidanceConfig) -> float:
    """How fresh PX4's last heartbeat must be for a mode request: the mode a pilot picked after it is not
    known yet (PX4 reports its mode at 1 Hz), and a request sent then would undo the pilot's switch. So
    requests go right after a heartbeat: within 50 ms of it, or a tick and a half at a slower rate."""
    return max(0.05, 1.5 / cfg.rate_hz)


def _fresh_heartbeat_shows(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig,
                           mode: tuple[int, int] | None) -> bool:
    ap = inputs.autopilot
    return (ap is not None and ap.connected and 0.0 <= _age_s(now_ns, ap.t_ns) <= mode_request_window_s(cfg)
            and (mode is None or (ap.main_mode, ap.sub_mode) == mode))


def should_request_offboard(state: ApproachState, inputs: GuidanceInputs, now_ns: int,
                            cfg: GuidanceConfig) -> bool:
    """Send DO_SET_MODE(OFFBOARD) now? Once per approach, after ``offboard_warmup_s`` of streaming, and only
    right after a heartbeat that still shows the mode the approach was armed in (``mode_request_window_s``)."""
    return (state is ApproachState.HOVER_IDENTIFY and not inputs.offboard_reached
            and inputs.t_offboard_requested_ns is None
            and _age_s(now_ns, inputs.t_state_entered_ns) >= cfg.offboard_warmup_s
            and link_problem(inputs, now_ns, cfg) is None and drift_problem(inputs, cfg) is None
            and _fresh_heartbeat_shows(inputs, now_ns, cfg, inputs.arm_mode))


def should_hand_back(state: ApproachState, inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> bool:
    """Ask PX4 to hold (DO_SET_MODE AUTO_LOITER) now? Once per abort, ``abort_hold_s`` after reaching the top,
    right after a heartbeat that shows OFFBOARD (``mode_request_window_s``: not over a pilot's fresh switch);
    with the autopilot link lost, blind (PX4 may still hear us)."""
    top = inputs.t_abort_top_since_ns
    if not (state is ApproachState.ABORT and top is not None and inputs.t_hand_back_requested_ns is None
            and _age_s(now_ns, top) >= cfg.abort_hold_s):
        return False
    ap = inputs.autopilot
    if autopilot_problem(ap, now_ns, cfg) is not None:
        return True
    return ap is not None and ap.offboard and _fresh_heartbeat_shows(inputs, now_ns, cfg, None)


def _maybe_in_offboard(inputs: GuidanceInputs) -> bool:
    """PX4 is, or may already be, in OFFBOARD: reached, or requested and not refused."""
    return inputs.offboard_reached or (inputs.t_offboard_requested_ns is not None and not inputs.offboard_denied)


def _abort(inputs: GuidanceInputs, reason: str) -> Transition:
    if _maybe_in_offboard(inputs):
        return Transition(ApproachState.ABORT, f"abort: {reason}")
    return Transition(ApproachState.IDLE, f"approach ended before OFFBOARD: {reason}")


def _common_exit(state: ApproachState, inputs: GuidanceInputs, now_ns: int,
                 cfg: GuidanceConfig) -> Transition | None:
    """Exits shared by every active state, in priority order."""
    ap = inputs.autopilot
    ap_fresh = autopilot_problem(ap, now_ns, cfg) is None
    seen = inputs.offboard_reached and not inputs.offboard_acked_only  # a heartbeat has shown OFFBOARD
    if ap_fresh and ap is not None:
        mode = ap.mode_name or str(ap.main_mode)
        asked = inputs.t_hand_back_requested_ns
        if (state is ApproachState.ABORT and asked is not None and ap.t_ns > asked
                and (ap.main_mode, ap.sub_mode) == AUTO_LOITER_MODE):
            return Transition(ApproachState.IDLE, f"abort complete: PX4 holds ({mode}), stopping the setpoint "
                                                  "stream")
        if seen and not ap.offboard:
            return Transition(ApproachState.IDLE, f"autopilot left OFFBOARD (now {mode}): approach ended, "
                                                  "re-arm to start again")
        if not ap.armed:
            return Transition(ApproachState.IDLE, "vehicle disarmed: approach ended")
        if not seen and not ap.offboard:
            now_mode = (ap.main_mode, ap.sub_mode)
            taken = now_mode != inputs.arm_mode if inputs.arm_mode is not None else now_mode not in ARMABLE_MODES
            if taken:
                return Transition(ApproachState.IDLE, f"autopilot switched to {mode} before OFFBOARD: "
                                                      "approach ended")
    if not inputs.offboard_reached and inputs.offboard_denied:
        return Transition(ApproachState.IDLE, "autopilot denied OFFBOARD: approach ended")
    if (not seen and inputs.t_offboard_requested_ns is not None
            and _age_s(now_ns, inputs.t_offboard_requested_ns) > cfg.offboard_accept_timeout_s):
        return Transition(ApproachState.IDLE, f"autopilot did not enter OFFBOARD within "
                                              f"{cfg.offboard_accept_timeout_s:g} s: approach ended")
    if state is ApproachState.ABORT:
        return None  # an abort in progress carries on through operator aborts and link trouble
    if inputs.command is OperatorCommand.ABORT:
        return _abort(inputs, "operator abort")
    problem = link_problem(inputs, now_ns, cfg)
    if problem is not None:
        return _abort(inputs, problem)
    return None


def _lost_abort(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> Transition | None:
    lost = target_lost_s(inputs, now_ns, cfg)
    if lost >= cfg.target_lost_abort_s:
        problem = target_problem(inputs, now_ns, cfg)
        return _abort(inputs, f"target lost for {lost:.1f} s ({problem})")
    return None


def _adjust_timeout(inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig, what: str) -> Transition | None:
    if _age_s(now_ns, inputs.t_state_entered_ns) > cfg.adjust_timeout_s:
        return _abort(inputs, f"{what} not reached within {cfg.adjust_timeout_s:g} s")
    return None


def next_state(state: ApproachState, inputs: GuidanceInputs, now_ns: int, cfg: GuidanceConfig) -> Transition:
    """The state for this tick. Pure: the same arguments always give the same answer."""
    if state is not ApproachState.IDLE:
        common = _common_exit(state, inputs, now_ns, cfg)
        if common is not None:
            return common
    stay = Transition(state)
    match state:
        case ApproachState.IDLE:
            if inputs.command is not OperatorCommand.ARM:
                return stay
            refusal = entry_refusal(inputs, now_ns, cfg)
            if refusal is not None:
                return Transition(ApproachState.IDLE, f"arm refused: {refusal}")
            return Transition(ApproachState.HOVER_IDENTIFY, "approach armed: hovering to identify the sleeve")
        case ApproachState.HOVER_IDENTIFY:
            if not inputs.offboard_reached and inputs.t_offboard_requested_ns is None:
                drift = drift_problem(inputs, cfg)
                if drift is not None:
                    return Transition(ApproachState.IDLE, f"{drift} (pilot input?): approach ended")
            waited = _age_s(now_ns, inputs.t_state_entered_ns)
            problem = target_problem(inputs, now_ns, cfg)
            ap = inputs.autopilot
            if problem is None and inputs.offboard_reached and ap is not None and ap.offboard:
                e = inputs.estimate
                assert e is not None
                return Transition(ApproachState.POSITION_ADJUST,
                                  f"sleeve identified at ({e.p_ned_m[0]:.2f}, {e.p_ned_m[1]:.2f}, "
                                  f"{e.p_ned_m[2]:.2f}) yaw {math.degrees(e.yaw_rad):.1f} deg: "
                                  "flying to the mid waypoint")
            if waited > cfg.identify_timeout_s:
                return _abort(inputs, f"no usable sleeve estimate within {cfg.identify_timeout_s:g} s "
                                      f"({problem or 'OFFBOARD not reached'})")
            return stay
        case ApproachState.POSITION_ADJUST:
            lost = _lost_abort(inputs, now_ns, cfg)
            if lost is not None:
                return lost
            if inputs.mid_reached and target_problem(inputs, now_ns, cfg) is None:
                return Transition(ApproachState.ALTITUDE_ADJUST,
                                  "mid waypoint reached: descending to dock height")
            return _adjust_timeout(inputs, now_ns, cfg, "mid waypoint") or stay
        case ApproachState.ALTITUDE_ADJUST:
            lost = _lost_abort(inputs, now_ns, cfg)
            if lost is not None:
                return lost
            if inputs.dock_reached and target_problem(inputs, now_ns, cfg) is None:
                return Transition(ApproachState.HOLD, "docking height reached: holding the docked pose")
            return _adjust_timeout(inputs, now_ns, cfg, "docking height") or stay
        case ApproachState.HOLD:
            lost = _lost_abort(inputs, now_ns, cfg)
            return lost if lost is not None else stay
        case ApproachState.ABORT:
            asked = inputs.t_hand_back_requested_ns
            if asked is not None and _age_s(now_ns, asked) > cfg.hand_back_timeout_s:
                return Transition(ApproachState.IDLE,
                                  f"abort complete: no heartbeat showed PX4 holding {cfg.hand_back_timeout_s:g} s "
                                  "after the hold request, stopping the setpoint stream")
            return stay
        case _:
            assert_never(state)
