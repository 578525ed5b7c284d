"""Guidance: the approach state machine, the eq. 14 waypoint planner and the safety envelope. All pure.

Time is always an argument (``now_ns``, companion monotonic clock); nothing here does I/O or asyncio.

Per tick (the daemon's loop, at ``cfg.guidance.rate_hz``)::

    from companion.guidance import GuidanceMemory, TickInputs, OperatorCommand, guidance_step
    mem = GuidanceMemory()                                   # IDLE
    out = guidance_step(mem, TickInputs(command=OperatorCommand.ARM,   # or NONE / ABORT, this tick's event
                                        autopilot=status,            # AutopilotStatus | None
                                        vehicle=vehicle_state,       # VehicleState | None
                                        estimate=tracker_estimate,   # SleeveEstimate | None
                                        t_last_frame_ns=t_frame,     # newest camera frame, None: none yet
                                        offboard_denied=False),      # ACK refused our DO_SET_MODE(OFFBOARD)
                        now_ns, cfg.guidance)
    mem = out.memory                      # keep for the next tick (or use the ``Guidance`` holder)
    out.state / out.transition.reason     # state of this tick; non-empty reason -> log + STATUSTEXT
    out.setpoint                          # Setpoint to stream (SET_POSITION_TARGET_LOCAL_NED); None: stop
    out.request_offboard                  # True once per approach: send MAV_CMD_DO_SET_MODE(OFFBOARD) now
    out.request_hand_back                 # True once per abort: send DO_SET_MODE(AUTO_LOITER), keep streaming
    out.docked, out.notes, out.envelope_reason

Arm command acknowledgement: in IDLE, ARM is accepted iff ``out.state is HOVER_IDENTIFY`` (else DENIED with
``out.transition.reason``, "arm refused: ..."); in any other state answer TEMPORARILY_REJECTED.

Lower-level pieces (each usable alone):
- ``state_machine``: ``next_state(state, GuidanceInputs, now_ns, cfg) -> Transition(state, reason)``,
  ``entry_refusal``, ``should_request_offboard``, ``link_problem``, ``target_problem``, ``OperatorCommand``.
- ``planner``: ``Pose``, ``Limits``, ``docked_pose``, ``choose_dock_yaw``, ``step_toward`` (one eq. 14 tick),
  ``plan_waypoints`` (the whole eq. 14 list), ``abort_top``, ``setpoint_for(state, SetpointContext, now_ns,
  cfg) -> Setpoint | None``.
- ``envelope``: ``apply_envelope(candidate, EnvelopeContext) -> EnvelopeResult(setpoint, modified, reason)``,
  ``envelope_bounds``, ``inside_envelope``.

Behaviour in short: IDLE -ARM-> HOVER_IDENTIFY (refused unless armed, in air, link fresh, and PX4 in POSCTL or
AUTO_LOITER) holds the arming pose while streaming; after ``offboard_warmup_s`` it asks for OFFBOARD (denied, or
not entered within ``offboard_accept_timeout_s`` -> IDLE; any other mode change before OFFBOARD, e.g. the pilot
or an RTL failsafe -> IDLE); with OFFBOARD and a usable estimate -> POSITION_ADJUST (eq. 14 to the mid
waypoint, heading along the sleeve, the nearer of the two) -> ALTITUDE_ADJUST (down to dock height) -> HOLD
(``docked`` latches after ``hold_time_s`` within tolerance). A lost target freezes the command, and so does an
estimate that jumped more than ``max_target_jump_m`` / ``max_target_jump_deg`` from the sleeve being flown to
(another sleeve, never followed); lost for ``target_lost_abort_s`` -> ABORT; a waypoint not reached within
``adjust_timeout_s``, link lost (``heartbeat_timeout_s`` / ``link_timeout_s``) or operator abort -> ABORT. ABORT holds
``target_lost_hold_s``, climbs to ``abort_climb_m`` above the last estimate (never descends), holds
``abort_hold_s``, then asks PX4 to hold (``out.request_hand_back``: the daemon sends DO_SET_MODE AUTO_LOITER) and
keeps streaming the top until a heartbeat shows PX4 in AUTO_LOITER or ``hand_back_timeout_s`` has passed,
then IDLE (stream stops). Leaving OFFBOARD once
reached (a PX4 ACK accepting it, or a heartbeat showing it), or disarming -> IDLE at once; a new ARM is needed
to start again. An abort before OFFBOARD was requested (or after PX4 refused it) goes to IDLE instead of ABORT.
"""

from companion.guidance.controller import Guidance, GuidanceMemory, GuidanceOutput, TickInputs, guidance_step
from companion.guidance.envelope import (
    EnvelopeContext,
    EnvelopeResult,
    apply_envelope,
    envelope_bounds,
    inside_envelope,
)
from companion.guidance.planner import (
    Limits,
    Pose,
    SetpointContext,
    Step,
    abort_top,
    choose_dock_yaw,
    docked_pose,
    plan_waypoints,
    setpoint_for,
    step_toward,
)
from companion.guidance.state_machine import (
    OFFBOARD_ACCEPT_TIMEOUT_S,
    GuidanceInputs,
    OperatorCommand,
    Transition,
    entry_refusal,
    frames_problem,
    link_problem,
    next_state,
    should_hand_back,
    should_request_offboard,
    target_problem,
)

__all__ = [
    "OFFBOARD_ACCEPT_TIMEOUT_S",
    "EnvelopeContext",
    "EnvelopeResult",
    "Guidance",
    "GuidanceInputs",
    "GuidanceMemory",
    "GuidanceOutput",
    "Limits",
    "OperatorCommand",
    "Pose",
    "SetpointContext",
    "Step",
    "TickInputs",
    "Transition",
    "abort_top",
    "apply_envelope",
    "choose_dock_yaw",
    "docked_pose",
    "entry_refusal",
    "envelope_bounds",
    "frames_problem",
    "guidance_step",
    "inside_envelope",
    "link_problem",
    "next_state",
    "plan_waypoints",
    "setpoint_for",
    "should_hand_back",
    "should_request_offboard",
    "step_toward",
    "target_problem",
]
