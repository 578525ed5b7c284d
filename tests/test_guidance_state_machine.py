"""The approach state machine: every (state x event) pair, entry refusals, timing exactly at the limits."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import GuidanceConfig
from companion.domain import ApproachState, AutopilotStatus, SleeveEstimate, VehicleState
from companion.geometry import wrap_half_pi
from companion.guidance.state_machine import (
    OFFBOARD_ACCEPT_TIMEOUT_S,
    GuidanceInputs,
    OperatorCommand,
    drift_problem,
    entry_refusal,
    link_problem,
    next_state,
    should_hand_back,
    should_request_offboard,
    target_problem,
)

S = ApproachState
CFG = GuidanceConfig()
NOW = 100 * 10**9
SEC = 10**9
POSCTL, OFFBOARD = 3, 6
LOITER = AutopilotStatus(NOW, True, 4, 3, "AUTO_LOITER", 2, True)  # PX4 holding after our hand-back
ARM_P = (-12.5, 14.5, -15.5)
SLEEVE_P = (-14.5, 14.5, -11.1)


def ap(
    now: int = NOW, mode: int = OFFBOARD, armed: bool = True, landed: int = 2, connected: bool = True
) -> AutopilotStatus:
    return AutopilotStatus(
        now, armed, mode, 0, "OFFBOARD" if mode == OFFBOARD else "POSCTL", landed, connected
    )


def vehicle(now: int = NOW, p: tuple[float, float, float] = ARM_P) -> VehicleState:
    return VehicleState(now, p)


def estimate(
    now: int = NOW,
    confident: bool = True,
    p: tuple[float, float, float] = SLEEVE_P,
    yaw: float = -math.pi / 2,
) -> SleeveEstimate:
    return SleeveEstimate(now, p, yaw, (0.01, 0.01, 0.01), 0.01, 20, now, confident)


def nominal(state: ApproachState) -> GuidanceInputs:
    """Inputs under which ``state`` just carries on."""
    base = GuidanceInputs(
        t_state_entered_ns=NOW - SEC,
        autopilot=ap(),
        vehicle=vehicle(),
        t_last_frame_ns=NOW,
        arm_p_ned_m=ARM_P,
        offboard_reached=True,
        t_offboard_requested_ns=NOW - 2 * SEC,
    )
    if state is S.IDLE:
        return GuidanceInputs(
            t_state_entered_ns=NOW - SEC, autopilot=ap(mode=POSCTL), vehicle=vehicle(), t_last_frame_ns=NOW
        )
    if state is S.HOVER_IDENTIFY:
        return base  # waiting for an estimate, in OFFBOARD
    if state is S.ABORT:
        return dataclasses.replace(base, estimate=estimate())
    return dataclasses.replace(base, estimate=estimate())


def lost_for(seconds: float) -> dict[str, object]:
    return {"estimate": None, "t_target_lost_since_ns": NOW - round(seconds * SEC)}


EVENTS: dict[str, dict[str, object]] = {
    "nothing": {},
    "arm": {"command": OperatorCommand.ARM},
    "arm_on_ground": {"command": OperatorCommand.ARM, "autopilot": ap(landed=1)},
    "operator_abort": {"command": OperatorCommand.ABORT},
    "link_lost": {"autopilot": ap(now=NOW - round((CFG.heartbeat_timeout_s + 0.1) * SEC))},
    "link_disconnected": {"autopilot": ap(connected=False)},
    "vehicle_state_stale": {"vehicle": vehicle(now=NOW - 2 * SEC)},
    "left_offboard": {"autopilot": ap(mode=POSCTL)},
    "disarmed": {"autopilot": ap(armed=False)},
    "offboard_denied": {"offboard_reached": False, "offboard_denied": True, "autopilot": ap(mode=POSCTL)},
    "confident_estimate": {"estimate": estimate()},
    "target_lost_briefly": lost_for(1.0),
    "target_lost_long": lost_for(CFG.target_lost_abort_s),
    "estimate_unconfident_long": {
        "estimate": estimate(confident=False),
        "t_target_lost_since_ns": NOW - round(CFG.target_lost_abort_s * SEC),
    },
    "frames_stale_long": {
        "t_last_frame_ns": NOW - SEC,
        "t_target_lost_since_ns": NOW - round(CFG.target_lost_abort_s * SEC),
    },
    "identify_timeout": {"t_state_entered_ns": NOW - round((CFG.identify_timeout_s + 0.1) * SEC)},
    "mid_reached": {"mid_reached": True},
    "dock_reached": {"dock_reached": True},
    # reached, but the sleeve is not seen now: no descent, no hold on a stale estimate (a review's mutants
    # without the target check in these two transitions passed every test)
    "mid_reached_target_lost": {"mid_reached": True, **lost_for(1.0)},
    "dock_reached_target_lost": {"dock_reached": True, **lost_for(1.0)},
    "mid_reached_frames_stale": {"mid_reached": True, "t_last_frame_ns": NOW - SEC,
                                 "t_target_lost_since_ns": NOW - SEC},
    "abort_done": {"t_abort_top_since_ns": NOW - round(CFG.abort_hold_s * SEC)},
    "hold_requested": {"t_abort_top_since_ns": NOW - 5 * SEC, "t_hand_back_requested_ns": NOW - SEC},
    "px4_holds": {"t_hand_back_requested_ns": NOW - SEC, "autopilot": LOITER},
    "hold_request_timed_out": {"t_hand_back_requested_ns": NOW - round((CFG.hand_back_timeout_s + 0.1) * SEC)},
}

ID, HI, PA, AA, H, AB = S.IDLE, S.HOVER_IDENTIFY, S.POSITION_ADJUST, S.ALTITUDE_ADJUST, S.HOLD, S.ABORT
# rows: events; columns: IDLE, HOVER_IDENTIFY, POSITION_ADJUST, ALTITUDE_ADJUST, HOLD, ABORT
# fmt: off
TABLE: dict[str, tuple[ApproachState, ...]] = {
    "nothing":                   (ID, HI, PA, AA, H, AB),
    "arm":                       (HI, HI, PA, AA, H, AB),
    "arm_on_ground":             (ID, HI, PA, AA, H, AB),
    "operator_abort":            (ID, AB, AB, AB, AB, AB),
    "link_lost":                 (ID, AB, AB, AB, AB, AB),
    "link_disconnected":         (ID, AB, AB, AB, AB, AB),
    "vehicle_state_stale":       (ID, AB, AB, AB, AB, AB),
    "left_offboard":             (ID, ID, ID, ID, ID, ID),
    "disarmed":                  (ID, ID, ID, ID, ID, ID),
    "offboard_denied":           (ID, ID, ID, ID, ID, ID),
    "confident_estimate":        (ID, PA, PA, AA, H, AB),
    "target_lost_briefly":       (ID, HI, PA, AA, H, AB),
    "target_lost_long":          (ID, HI, AB, AB, AB, AB),
    "estimate_unconfident_long": (ID, HI, AB, AB, AB, AB),
    "frames_stale_long":         (ID, HI, AB, AB, AB, AB),
    "identify_timeout":          (ID, AB, PA, AA, H, AB),
    "mid_reached":               (ID, HI, AA, AA, H, AB),
    "dock_reached":              (ID, HI, PA, H, H, AB),
    "mid_reached_target_lost":   (ID, HI, PA, AA, H, AB),
    "dock_reached_target_lost":  (ID, HI, PA, AA, H, AB),
    "mid_reached_frames_stale":  (ID, HI, PA, AA, H, AB),
    "abort_done":                (ID, HI, PA, AA, H, AB),
    "hold_requested":            (ID, HI, PA, AA, H, AB),
    "px4_holds":                 (ID, ID, ID, ID, ID, ID),
    "hold_request_timed_out":    (ID, HI, PA, AA, H, ID),
}
# fmt: on
STATES = (ID, HI, PA, AA, H, AB)


def test_the_table_covers_every_event_and_every_state() -> None:
    assert set(TABLE) == set(EVENTS)
    assert all(len(row) == len(STATES) for row in TABLE.values())
    assert set(STATES) == set(ApproachState)


@pytest.mark.parametrize("event", sorted(EVENTS))
@pytest.mark.parametrize("state", STATES, ids=lambda s: s.name)
def test_each_state_answers_each_event_as_the_table_says(state: ApproachState, event: str) -> None:
    inputs = dataclasses.replace(nominal(state), **EVENTS[event])  # type: ignore[arg-type]
    expected = TABLE[event][STATES.index(state)]
    tr = next_state(state, inputs, NOW, CFG)
    assert tr.state is expected, tr.reason
    if tr.state is not state:
        assert tr.reason, "every state change carries a reason"


@pytest.mark.parametrize("state", STATES, ids=lambda s: s.name)
def test_the_nominal_inputs_change_nothing_and_say_nothing(state: ApproachState) -> None:
    assert next_state(state, nominal(state), NOW, CFG).reason == ""


@pytest.mark.parametrize("state", [HI, PA, AA, H], ids=lambda s: s.name)
def test_an_abort_before_offboard_was_reached_goes_to_idle_not_abort(state: ApproachState) -> None:
    inputs = dataclasses.replace(
        nominal(state),
        offboard_reached=False,
        autopilot=ap(mode=POSCTL),
        t_offboard_requested_ns=None,
        command=OperatorCommand.ABORT,
    )
    tr = next_state(state, inputs, NOW, CFG)
    assert tr.state is S.IDLE
    assert "before OFFBOARD" in tr.reason


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"autopilot": ap(armed=False)}, "not armed"),
        ({"autopilot": ap(landed=1)}, "not in air"),
        ({"autopilot": ap(landed=0)}, "not in air"),
        ({"autopilot": None}, "no heartbeat"),
        ({"autopilot": ap(connected=False)}, "lost"),
        ({"autopilot": ap(now=NOW - 3 * SEC)}, "heartbeat"),
        ({"vehicle": None}, "no vehicle position"),
        ({"vehicle": vehicle(p=(math.nan, 0.0, 0.0))}, "not finite"),
        ({"vehicle": VehicleState(NOW, ARM_P, (0.4, 0.0, 0.31))}, "moving at 0.51 m/s"),
    ],
)
def test_arming_is_refused_with_a_reason_when_entry_is_unsafe(change: dict[str, object], why: str) -> None:
    inputs = dataclasses.replace(nominal(S.IDLE), command=OperatorCommand.ARM, **change)  # type: ignore[arg-type]
    tr = next_state(S.IDLE, inputs, NOW, CFG)
    assert tr.state is S.IDLE
    assert tr.reason.startswith("arm refused") and why in tr.reason
    assert entry_refusal(inputs, NOW, CFG) is not None


def test_arming_is_accepted_when_armed_in_air_and_linked() -> None:
    inputs = dataclasses.replace(nominal(S.IDLE), command=OperatorCommand.ARM)
    assert entry_refusal(inputs, NOW, CFG) is None
    assert next_state(S.IDLE, inputs, NOW, CFG).state is S.HOVER_IDENTIFY


def test_the_link_is_lost_only_once_the_heartbeat_is_strictly_older_than_the_timeout() -> None:
    limit = round(CFG.heartbeat_timeout_s * SEC)
    at = dataclasses.replace(nominal(S.POSITION_ADJUST), autopilot=ap(now=NOW - limit))
    past = dataclasses.replace(at, autopilot=ap(now=NOW - limit - 1))
    assert link_problem(at, NOW, CFG) is None
    assert next_state(S.POSITION_ADJUST, at, NOW, CFG).state is S.POSITION_ADJUST
    assert link_problem(past, NOW, CFG) is not None
    assert next_state(S.POSITION_ADJUST, past, NOW, CFG).state is S.ABORT


def test_one_lost_heartbeat_of_px4_does_not_end_an_approach_a_lost_position_stream_does() -> None:
    """PX4 sends HEARTBEAT at 1 Hz: at the old 1.5 s limit one lost heartbeat (2 s between two) aborted."""
    one_lost = dataclasses.replace(nominal(S.POSITION_ADJUST), autopilot=ap(now=NOW - 2 * SEC + 10**7))
    assert link_problem(one_lost, NOW, CFG) is None
    assert next_state(S.POSITION_ADJUST, one_lost, NOW, CFG).state is S.POSITION_ADJUST
    positions_gone = dataclasses.replace(nominal(S.POSITION_ADJUST),
                                         vehicle=vehicle(now=NOW - round((CFG.link_timeout_s + 0.01) * SEC)))
    assert next_state(S.POSITION_ADJUST, positions_gone, NOW, CFG).state is S.ABORT


def test_frames_are_stale_only_once_strictly_older_than_frame_stale_s() -> None:
    limit = round(CFG.frame_stale_s * SEC)
    at = dataclasses.replace(nominal(S.HOLD), t_last_frame_ns=NOW - limit)
    assert target_problem(at, NOW, CFG) is None
    problem = target_problem(dataclasses.replace(at, t_last_frame_ns=NOW - limit - 1), NOW, CFG)
    assert problem is not None and "stale" in problem


def test_a_target_lost_just_under_the_abort_time_holds_and_at_the_abort_time_aborts() -> None:
    limit = round(CFG.target_lost_abort_s * SEC)
    under = dataclasses.replace(
        nominal(S.ALTITUDE_ADJUST), estimate=None, t_target_lost_since_ns=NOW - limit + 1
    )
    assert next_state(S.ALTITUDE_ADJUST, under, NOW, CFG).state is S.ALTITUDE_ADJUST
    at = dataclasses.replace(under, t_target_lost_since_ns=NOW - limit)
    tr = next_state(S.ALTITUDE_ADJUST, at, NOW, CFG)
    assert tr.state is S.ABORT and "target lost" in tr.reason


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"estimate": None}, "no sleeve estimate"),
        ({"estimate": estimate(confident=False)}, "not confident"),
        ({"estimate": estimate(p=(math.inf, 0.0, 0.0))}, "not finite"),
        ({"estimate": estimate(yaw=math.nan)}, "not finite"),
        ({"estimate": dataclasses.replace(estimate(), t_last_observation_ns=NOW - SEC)}, "not seen"),
        ({"estimate": estimate(p=(ARM_P[0] + CFG.max_radius_m + 1.0, ARM_P[1], SLEEVE_P[2]))}, "outside"),
        ({"estimate": estimate(p=(ARM_P[0], ARM_P[1], ARM_P[2] - CFG.max_radius_m))}, "outside"),
        ({"t_last_frame_ns": None}, "no camera frames"),
        ({"t_last_frame_ns": NOW + SEC // 5}, "camera frames stamped 0.20 s in the future"),
        ({"estimate": dataclasses.replace(estimate(), t_last_observation_ns=NOW + SEC)}, "in the future"),
    ],
)
def test_target_problems_are_named(change: dict[str, object], why: str) -> None:
    inputs = dataclasses.replace(nominal(S.POSITION_ADJUST), **change)  # type: ignore[arg-type]
    problem = target_problem(inputs, NOW, CFG)
    assert problem is not None and why in problem


def test_a_stamp_a_little_ahead_of_the_tick_is_not_a_problem() -> None:
    """A tick may read the clock just before the newest frame lands: 0.1 s ahead is still fresh."""
    base = nominal(S.POSITION_ADJUST)
    ahead = round(0.1 * SEC)
    e = dataclasses.replace(base.estimate, t_last_observation_ns=NOW + ahead)  # type: ignore[type-var]
    assert target_problem(dataclasses.replace(base, t_last_frame_ns=NOW + ahead, estimate=e), NOW, CFG) is None


def test_offboard_is_requested_once_after_the_warmup_and_not_before() -> None:
    start = GuidanceInputs(
        t_state_entered_ns=NOW, autopilot=ap(mode=POSCTL), vehicle=vehicle(), arm_p_ned_m=ARM_P
    )
    warm = round(CFG.offboard_warmup_s * SEC)
    assert not should_request_offboard(S.HOVER_IDENTIFY, start, NOW + warm - 1, CFG)
    later = dataclasses.replace(
        start, autopilot=ap(now=NOW + warm, mode=POSCTL), vehicle=vehicle(now=NOW + warm)
    )
    assert should_request_offboard(S.HOVER_IDENTIFY, later, NOW + warm, CFG)
    sent = dataclasses.replace(later, t_offboard_requested_ns=NOW + warm)
    assert not should_request_offboard(S.HOVER_IDENTIFY, sent, NOW + warm, CFG)
    for state in (ID, PA, AA, H, AB):
        assert not should_request_offboard(state, later, NOW + warm, CFG)


def test_offboard_not_entered_within_the_accept_timeout_ends_the_approach() -> None:
    limit = round(OFFBOARD_ACCEPT_TIMEOUT_S * SEC)
    inputs = dataclasses.replace(
        nominal(S.HOVER_IDENTIFY),
        offboard_reached=False,
        autopilot=ap(mode=POSCTL),
        t_offboard_requested_ns=NOW - limit,
    )
    assert next_state(S.HOVER_IDENTIFY, inputs, NOW, CFG).state is S.HOVER_IDENTIFY
    late = dataclasses.replace(inputs, t_offboard_requested_ns=NOW - limit - 1)
    tr = next_state(S.HOVER_IDENTIFY, late, NOW, CFG)
    assert tr.state is S.IDLE and "did not enter OFFBOARD" in tr.reason


def test_a_confident_estimate_does_not_start_the_approach_before_offboard() -> None:
    inputs = dataclasses.replace(
        nominal(S.HOVER_IDENTIFY),
        offboard_reached=False,
        autopilot=ap(mode=POSCTL),
        t_offboard_requested_ns=None,
        estimate=estimate(),
    )
    assert next_state(S.HOVER_IDENTIFY, inputs, NOW, CFG).state is S.HOVER_IDENTIFY


def test_an_offboard_ack_without_a_heartbeat_showing_offboard_does_not_start_the_approach() -> None:
    """PX4 acknowledged the OFFBOARD request, but its heartbeats still show POSCTL (the pilot switched back,
    or the mode has not changed yet): with a usable estimate, hover-identify waits; it moves on only once a
    heartbeat shows OFFBOARD (a review's mutant that trusted the ack alone moved the command 1.8 m)."""
    acked = dataclasses.replace(
        nominal(S.HOVER_IDENTIFY), offboard_reached=True, offboard_acked_only=True, autopilot=ap(mode=POSCTL),
        estimate=estimate(), t_offboard_requested_ns=NOW - SEC,
    )
    assert target_problem(acked, NOW, CFG) is None  # the estimate is usable: only OFFBOARD is missing
    assert next_state(S.HOVER_IDENTIFY, acked, NOW, CFG).state is S.HOVER_IDENTIFY
    shown = dataclasses.replace(acked, offboard_acked_only=False, autopilot=ap(mode=OFFBOARD))
    assert next_state(S.HOVER_IDENTIFY, shown, NOW, CFG).state is S.POSITION_ADJUST


def test_an_abort_in_progress_ignores_link_trouble_and_repeated_aborts() -> None:
    inputs = dataclasses.replace(
        nominal(S.ABORT), command=OperatorCommand.ABORT, vehicle=vehicle(now=NOW - 10 * SEC)
    )
    assert next_state(S.ABORT, inputs, NOW, CFG) == next_state(S.ABORT, nominal(S.ABORT), NOW, CFG)
    assert next_state(S.ABORT, inputs, NOW, CFG).state is S.ABORT


def test_the_hold_is_requested_once_exactly_abort_hold_s_after_the_top_and_only_in_abort() -> None:
    top = NOW - round(CFG.abort_hold_s * SEC)
    at_top = dataclasses.replace(nominal(S.ABORT), t_abort_top_since_ns=top)
    assert should_hand_back(S.ABORT, at_top, NOW, CFG)
    assert not should_hand_back(S.ABORT, at_top, NOW - 1, CFG)
    assert not should_hand_back(S.ABORT, nominal(S.ABORT), NOW, CFG), "the top not reached yet"
    asked = dataclasses.replace(at_top, t_hand_back_requested_ns=NOW - 1)
    assert not should_hand_back(S.ABORT, asked, NOW, CFG), "once per abort"
    for state in (ID, HI, PA, AA, H):
        assert not should_hand_back(state, dataclasses.replace(nominal(state), t_abort_top_since_ns=top), NOW, CFG)


def test_after_the_hold_request_the_stream_goes_on_until_px4_holds_or_the_timeout() -> None:
    asked = NOW - SEC
    waiting = dataclasses.replace(nominal(S.ABORT), t_abort_top_since_ns=NOW - 5 * SEC, t_hand_back_requested_ns=asked)
    assert next_state(S.ABORT, waiting, NOW, CFG) == next_state(S.ABORT, nominal(S.ABORT), NOW, CFG)
    # a heartbeat received after the request shows PX4 holding
    holds = dataclasses.replace(waiting, autopilot=dataclasses.replace(LOITER, t_ns=asked + 1))
    tr = next_state(S.ABORT, holds, NOW, CFG)
    assert tr.state is S.IDLE and tr.reason == "abort complete: PX4 holds (AUTO_LOITER), stopping the setpoint stream"
    # still in OFFBOARD: the timeout, strictly passed, ends the stream
    limit = asked + round(CFG.hand_back_timeout_s * SEC)
    assert next_state(S.ABORT, waiting, limit, CFG).state is S.ABORT
    tr = next_state(S.ABORT, dataclasses.replace(waiting, autopilot=ap(now=limit)), limit + 1, CFG)
    assert tr.state is S.IDLE and "no heartbeat showed PX4 holding" in tr.reason


def test_only_a_heartbeat_after_the_hold_request_showing_auto_loiter_counts_as_px4_holding() -> None:
    asked = NOW - SEC
    acked_only = dataclasses.replace(  # OFFBOARD known from PX4's ACK alone: the exits above do not fire
        nominal(S.ABORT), t_abort_top_since_ns=NOW - 5 * SEC, t_hand_back_requested_ns=asked,
        offboard_acked_only=True, t_offboard_requested_ns=NOW - round(0.5 * SEC), arm_mode=(4, 3))
    before = dataclasses.replace(acked_only, autopilot=dataclasses.replace(LOITER, t_ns=asked))
    assert next_state(S.ABORT, before, NOW, CFG).state is S.ABORT, "a heartbeat sent before the request"
    after = dataclasses.replace(acked_only, autopilot=dataclasses.replace(LOITER, t_ns=asked + 1))
    assert "PX4 holds (AUTO_LOITER)" in next_state(S.ABORT, after, NOW, CFG).reason
    # any other mode is not our hold: a pilot's switch ends the approach as a take-over
    pilot = dataclasses.replace(after, autopilot=ap(now=asked + 1, mode=POSCTL), offboard_acked_only=False)
    tr = next_state(S.ABORT, pilot, NOW, CFG)
    assert tr.state is S.IDLE and "left OFFBOARD" in tr.reason and "holds" not in tr.reason


def test_an_estimate_that_jumped_from_the_sleeve_being_approached_is_a_target_problem() -> None:
    base = dataclasses.replace(nominal(S.POSITION_ADJUST), approached=estimate())
    assert target_problem(base, NOW, CFG) is None
    lim = CFG.max_target_jump_m
    near = (SLEEVE_P[0] + 0.99 * lim, SLEEVE_P[1], SLEEVE_P[2])
    far = (SLEEVE_P[0], SLEEVE_P[1], SLEEVE_P[2] + 1.01 * lim)
    assert target_problem(dataclasses.replace(base, estimate=estimate(p=near)), NOW, CFG) is None
    problem = target_problem(dataclasses.replace(base, estimate=estimate(p=far)), NOW, CFG)
    assert problem is not None and "jumped" in problem
    turned = estimate(yaw=-math.pi / 2 + math.radians(CFG.max_target_jump_deg * 1.01))
    assert "jumped" in (target_problem(dataclasses.replace(base, estimate=turned), NOW, CFG) or "")
    # the same line modulo pi is no jump
    flipped = estimate(yaw=math.pi / 2)
    assert target_problem(dataclasses.replace(base, estimate=flipped), NOW, CFG) is None
    # without a sleeve being approached (hover-identify) any estimate may be taken
    assert target_problem(dataclasses.replace(base, approached=None, estimate=estimate(p=far)), NOW, CFG) is None


def test_a_sleeve_whose_docked_pose_lies_below_the_envelope_floor_is_a_target_problem() -> None:
    base = nominal(S.HOVER_IDENTIFY)
    floor_z = ARM_P[2] + CFG.max_radius_m
    at_floor = (ARM_P[0], ARM_P[1], floor_z + CFG.dock_height_m)  # docked exactly on the floor
    assert target_problem(dataclasses.replace(base, estimate=estimate(p=at_floor)), NOW, CFG) is None
    below = (ARM_P[0], ARM_P[1], floor_z + CFG.dock_height_m + 0.01)
    problem = target_problem(dataclasses.replace(base, estimate=estimate(p=below)), NOW, CFG)
    assert problem is not None and "envelope" in problem


def test_the_docking_points_horizontal_offset_counts_in_the_envelope_check() -> None:
    """The body origin sits the docking point's horizontal offset away from the sleeve, on any heading: a
    sleeve 0.1 m inside the radius with a 0.2 m offset puts the docked body outside it."""
    cfg = dataclasses.replace(CFG, dock_point_body_m=(0.2, 0.0, 0.0))
    base = nominal(S.HOVER_IDENTIFY)
    inside = (ARM_P[0] + CFG.max_radius_m - 0.1, ARM_P[1], SLEEVE_P[2])
    assert target_problem(dataclasses.replace(base, estimate=estimate(p=inside)), NOW, CFG) is None
    problem = target_problem(dataclasses.replace(base, estimate=estimate(p=inside)), NOW, cfg)
    assert problem is not None and "envelope" in problem


def test_arming_is_refused_in_modes_where_px4_does_not_hold_position_itself() -> None:
    base = nominal(S.IDLE)
    assert entry_refusal(base, NOW, CFG) is None
    for main, sub in ((4, 5), (4, 4), (1, 0), (2, 0), (6, 0), (7, 0)):
        status = AutopilotStatus(NOW, True, main, sub, f"mode {main}/{sub}", 2)
        refusal = entry_refusal(dataclasses.replace(base, autopilot=status), NOW, CFG)
        assert refusal is not None and "not POSCTL or AUTO_LOITER" in refusal


def test_the_offboard_accept_timeout_comes_from_the_configuration() -> None:
    cfg = dataclasses.replace(CFG, offboard_accept_timeout_s=1.0)
    inputs = dataclasses.replace(nominal(S.HOVER_IDENTIFY), offboard_reached=False, autopilot=ap(mode=POSCTL),
                                 t_offboard_requested_ns=NOW - SEC)
    assert next_state(S.HOVER_IDENTIFY, inputs, NOW, cfg).state is S.HOVER_IDENTIFY
    assert next_state(S.HOVER_IDENTIFY, inputs, NOW + 1, cfg).state is S.IDLE
    assert next_state(S.HOVER_IDENTIFY, inputs, NOW + 1, CFG).state is S.HOVER_IDENTIFY


def test_an_abort_with_offboard_requested_and_not_refused_goes_through_abort() -> None:
    pending = dataclasses.replace(nominal(S.HOVER_IDENTIFY), offboard_reached=False, autopilot=ap(mode=POSCTL),
                                  t_offboard_requested_ns=NOW - SEC // 2, command=OperatorCommand.ABORT)
    assert next_state(S.HOVER_IDENTIFY, pending, NOW, CFG).state is S.ABORT
    never = dataclasses.replace(pending, t_offboard_requested_ns=None)
    assert next_state(S.HOVER_IDENTIFY, never, NOW, CFG).state is S.IDLE
    refused = dataclasses.replace(pending, offboard_denied=True)
    assert next_state(S.HOVER_IDENTIFY, refused, NOW, CFG).state is S.IDLE


def test_before_offboard_is_requested_a_pilot_moving_the_vehicle_ends_the_approach() -> None:
    """HOVER_IDENTIFY streams the arming pose: OFFBOARD engaged after the pilot moved would pull it back."""
    start = GuidanceInputs(t_state_entered_ns=NOW - SEC // 2, autopilot=ap(mode=POSCTL), vehicle=vehicle(),
                           arm_p_ned_m=ARM_P, arm_mode=(POSCTL, 0), t_last_frame_ns=NOW)
    assert next_state(S.HOVER_IDENTIFY, start, NOW, CFG).state is S.HOVER_IDENTIFY
    edge = (ARM_P[0] + CFG.arm_max_drift_m, ARM_P[1], ARM_P[2])
    assert drift_problem(dataclasses.replace(start, vehicle=vehicle(p=edge)), CFG) is None  # exactly at the limit
    moved = dataclasses.replace(start, vehicle=vehicle(p=(ARM_P[0] + 1.2, ARM_P[1], ARM_P[2])))
    tr = next_state(S.HOVER_IDENTIFY, moved, NOW, CFG)
    assert tr.state is S.IDLE and "moved 1.20 m from the arming position" in tr.reason
    warm = NOW + round(CFG.offboard_warmup_s * SEC)
    far = (ARM_P[0] + 1.2, ARM_P[1], ARM_P[2])
    later = dataclasses.replace(moved, autopilot=ap(now=warm, mode=POSCTL), vehicle=vehicle(now=warm, p=far))
    assert not should_request_offboard(S.HOVER_IDENTIFY, later, warm, CFG)
    flying = dataclasses.replace(start, vehicle=VehicleState(NOW, ARM_P, (0.0, 0.6, 0.0)))
    tr = next_state(S.HOVER_IDENTIFY, flying, NOW, CFG)
    assert tr.state is S.IDLE and "moving at 0.60 m/s before OFFBOARD" in tr.reason
    # once OFFBOARD is requested, guidance is flying: movement is the approach, not the pilot
    requested = dataclasses.replace(moved, t_offboard_requested_ns=NOW - SEC // 4)
    assert next_state(S.HOVER_IDENTIFY, requested, NOW, CFG).state is S.HOVER_IDENTIFY


@settings(max_examples=300, deadline=None)
@given(dx=st.floats(-3, 3), dy=st.floats(-3, 3), dz=st.floats(-3, 3),
       v=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)),
       t_s=st.floats(0.0, 5.0))
def test_offboard_is_never_requested_away_from_the_arming_pose_or_while_moving(
        dx: float, dy: float, dz: float, v: tuple[float, float, float], t_s: float) -> None:
    now = NOW + round(t_s * SEC)
    p = (ARM_P[0] + dx, ARM_P[1] + dy, ARM_P[2] + dz)
    inputs = GuidanceInputs(t_state_entered_ns=NOW, autopilot=ap(now=now, mode=POSCTL),
                            vehicle=VehicleState(now, p, v), arm_p_ned_m=ARM_P, arm_mode=(POSCTL, 0),
                            t_last_frame_ns=now)
    steady = math.dist(p, ARM_P) <= CFG.arm_max_drift_m and math.hypot(*v) <= CFG.arm_max_speed_mps
    if should_request_offboard(S.HOVER_IDENTIFY, inputs, now, CFG):
        assert steady
    tr = next_state(S.HOVER_IDENTIFY, inputs, now, CFG)
    assert (tr.state is S.HOVER_IDENTIFY) == steady


@settings(max_examples=300, deadline=None)
@given(hb_age_s=st.floats(0.0, 1.4), mode=st.sampled_from([POSCTL, OFFBOARD, 2, 4]), warm_extra_s=st.floats(0, 3))
def test_offboard_is_requested_only_right_after_a_heartbeat_that_shows_the_arming_mode(
        hb_age_s: float, mode: int, warm_extra_s: float) -> None:
    """PX4 reports its mode at 1 Hz: a pilot's switch made after the last heartbeat is not known yet, and a
    request then undid it (the approach flew on in OFFBOARD). The request waits for the next heartbeat."""
    from companion.guidance.state_machine import mode_request_window_s

    now = NOW + round((CFG.offboard_warmup_s + warm_extra_s) * SEC)
    age_ns = round(hb_age_s * SEC)
    hb_age_s = age_ns * 1e-9  # the age the function sees
    inputs = GuidanceInputs(
        t_state_entered_ns=NOW, autopilot=ap(now=now - age_ns, mode=mode),
        vehicle=vehicle(now=now), arm_p_ned_m=ARM_P, arm_mode=(POSCTL, 0))
    asked = should_request_offboard(S.HOVER_IDENTIFY, inputs, now, CFG)
    assert asked == (hb_age_s <= mode_request_window_s(CFG) and mode == POSCTL)


@settings(max_examples=300, deadline=None)
@given(hb_age_s=st.floats(0.0, 3.0), mode=st.sampled_from([POSCTL, OFFBOARD, 2, 4]), connected=st.booleans())
def test_the_hand_back_goes_right_after_a_heartbeat_showing_offboard_or_blind_on_a_lost_link(
        hb_age_s: float, mode: int, connected: bool) -> None:
    """The AUTO_LOITER request raced a pilot's switch out of OFFBOARD the same way (and overrode it)."""
    from companion.guidance.state_machine import mode_request_window_s

    top = NOW - round(CFG.abort_hold_s * SEC)
    age_ns = round(hb_age_s * SEC)
    hb_age_s = age_ns * 1e-9  # the age the function sees
    inputs = dataclasses.replace(nominal(S.ABORT), t_abort_top_since_ns=top,
                                 autopilot=ap(now=NOW - age_ns, mode=mode, connected=connected))
    asked = should_hand_back(S.ABORT, inputs, NOW, CFG)
    lost = not connected or hb_age_s > CFG.heartbeat_timeout_s
    assert asked == (lost or (mode == OFFBOARD and hb_age_s <= mode_request_window_s(CFG)))


def test_the_mode_request_window_is_50_ms_or_a_tick_and_a_half() -> None:
    from companion.guidance.state_machine import mode_request_window_s

    assert mode_request_window_s(dataclasses.replace(CFG, rate_hz=50.0)) == 0.05
    assert mode_request_window_s(dataclasses.replace(CFG, rate_hz=2.5)) == 0.6
    now = NOW + round(CFG.offboard_warmup_s * SEC)
    for age_s, asked in ((0.04, True), (0.2, False)):  # the 50 Hz default: 50 ms
        inputs = GuidanceInputs(t_state_entered_ns=NOW, autopilot=ap(now=now - round(age_s * SEC), mode=POSCTL),
                                vehicle=vehicle(now=now), arm_p_ned_m=ARM_P, arm_mode=(POSCTL, 0))
        assert should_request_offboard(S.HOVER_IDENTIFY, inputs, now, CFG) is asked


def _sleeve_at(p: tuple[float, float, float], yaw: float) -> SleeveEstimate:
    return SleeveEstimate(0, p, yaw, (0.01, 0.01, 0.01), 0.01, 20, 0, True)


def test_follow_approached_moves_at_the_drift_rate_within_the_total_limits() -> None:
    from companion.guidance.state_machine import follow_approached

    origin = _sleeve_at((0.0, 0.0, -10.0), math.pi / 2 - 0.01)  # near the +-pi/2 wrap
    dt = 0.02
    # a step toward a far estimate: straight at it, max_target_drift_mps * dt long
    r = follow_approached(origin, _sleeve_at((3.0, 4.0, -10.0), origin.yaw_rad), dt, CFG, origin)
    assert r.p_ned_m == pytest.approx((0.6 * 0.05 * dt, 0.8 * 0.05 * dt, -10.0))
    # a near estimate is reached in one step
    near = _sleeve_at((0.0005, 0.0, -10.0), origin.yaw_rad)
    assert follow_approached(origin, near, dt, CFG, origin).p_ned_m == near.p_ned_m
    # yaw across the wrap: toward -pi/2 + 0.01 is 0.02 rad the short way, one step of max_target_drift_dps
    r = follow_approached(origin, _sleeve_at(origin.p_ned_m, -math.pi / 2 + 0.01), dt, CFG, origin)
    assert wrap_half_pi(r.yaw_rad - origin.yaw_rad) == pytest.approx(math.radians(CFG.max_target_drift_dps) * dt)
    # the totals: however long it follows, never beyond the limits from the origin
    ref = origin
    far = _sleeve_at((5.0, 5.0, -8.0), origin.yaw_rad + 0.5)
    for _ in range(20000):
        ref = follow_approached(ref, far, 0.05, CFG, origin)
    assert math.hypot(ref.p_ned_m[0], ref.p_ned_m[1]) == pytest.approx(CFG.max_target_drift_h_m)
    assert ref.p_ned_m[2] == pytest.approx(-10.0 + CFG.max_target_drift_v_m)
    assert abs(wrap_half_pi(ref.yaw_rad - origin.yaw_rad)) == pytest.approx(math.radians(CFG.max_target_drift_yaw_deg))
    # no time, no move; and without an origin the reference's own pose bounds it
    for still in (follow_approached(origin, far, 0.0, CFG, origin), follow_approached(origin, far, -1.0, CFG)):
        assert still.p_ned_m == origin.p_ned_m
        assert still.yaw_rad == pytest.approx(origin.yaw_rad, abs=1e-12)
