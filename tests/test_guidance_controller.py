"""The per-tick guidance: scripted approaches (loss, take-over, abort, OFFBOARD refused), and a property
over arbitrary input sequences (NaN/inf, jumps, missing estimates, yaw wrap): no setpoint leaves the envelope;
and after the estimate jumps to another sleeve, the vehicle only holds or climbs.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import GuidanceConfig
from companion.domain import ApproachState, AutopilotStatus, Setpoint, SleeveEstimate, VehicleState
from companion.geometry import quat_from_euler, wrap_half_pi
from companion.guidance import (
    EnvelopeContext,
    Guidance,
    GuidanceMemory,
    GuidanceOutput,
    OperatorCommand,
    TickInputs,
    envelope_bounds,
    guidance_step,
    inside_envelope,
)

S = ApproachState
CFG = GuidanceConfig()
DT_NS = round(1e9 / CFG.rate_hz)
POSCTL, OFFBOARD = 3, 6
AUTO, LOITER_SUB = 4, 3
START = (-12.5, 14.5, -15.5)
SLEEVE = (-14.5, 14.5, -11.1)
SLEEVE_YAW = -math.pi / 2  # 90 deg modulo pi


def estimate(
    now: int, p: tuple[float, float, float] = SLEEVE, yaw: float = SLEEVE_YAW, confident: bool = True
) -> SleeveEstimate:
    return SleeveEstimate(now, p, yaw, (0.01, 0.01, 0.01), 0.01, 20, now, confident)


@dataclass
class Flight:
    """A perfect vehicle that sits on its setpoint, and a PX4 that accepts OFFBOARD when asked and, with
    ``holds_when_asked``, switches to AUTO_LOITER when asked to hold."""

    cfg: GuidanceConfig = CFG
    p: tuple[float, float, float] = START
    yaw: float = math.radians(30.0)
    mode: int = POSCTL
    now: int = 0
    g: Guidance = field(init=False)
    log: list[GuidanceOutput] = field(default_factory=list)
    sub_mode: int = 0
    offboard_requests: int = 0
    deny_offboard: bool = False
    holds_when_asked: bool = True
    hold_requests: int = 0

    def __post_init__(self) -> None:
        self.g = Guidance(self.cfg)

    def tick(
        self,
        command: OperatorCommand = OperatorCommand.NONE,
        est: SleeveEstimate | str | None = "good",
        frames: bool = True,
    ) -> GuidanceOutput:
        now = self.now
        e = estimate(now) if est == "good" else est
        assert not isinstance(e, str)
        out = self.g.tick(
            TickInputs(
                command,
                AutopilotStatus(now, True, self.mode, self.sub_mode, "", 2),
                VehicleState(now, self.p, q_ned_frd=quat_from_euler(0, 0, self.yaw)),
                e,
                now if frames else None,
                self.deny_offboard and self.offboard_requests > 0,
            ),
            now,
        )
        if out.request_offboard:
            self.offboard_requests += 1
            if not self.deny_offboard:
                self.mode = OFFBOARD
        if out.request_hand_back:
            self.hold_requests += 1
            if self.holds_when_asked:
                self.mode, self.sub_mode = AUTO, LOITER_SUB
        if out.setpoint is not None:
            self.p, self.yaw = out.setpoint.p_ned_m, out.setpoint.yaw_rad
        self.log.append(out)
        self.now += DT_NS
        return out

    def until(self, state: ApproachState, max_ticks: int = 2000, **kw: object) -> GuidanceOutput:
        for _ in range(max_ticks):
            out = self.tick(**kw)  # type: ignore[arg-type]
            if out.state is state:
                return out
        raise AssertionError(f"never reached {state.name}; stuck in {self.g.state.name}")


def test_guidance_keeps_the_clearance_above_a_sleeve_estimate_that_rises_while_docked() -> None:
    """Docked, then the estimate rises 0.25 m (inside the jump limit): every setpoint stays min_clearance_m
    above the risen sleeve (a review's mutant that gave the envelope no sleeve flew to 0.80 m: the planner
    alone does not keep the clearance, the envelope in guidance_step does)."""
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    risen = (SLEEVE[0], SLEEVE[1], SLEEVE[2] - 0.25)
    heights = []
    for _ in range(100):
        out = f.tick(est=estimate(f.now, p=risen))
        assert out.setpoint is not None
        heights.append(risen[2] - out.setpoint.p_ned_m[2])
    assert min(heights) >= CFG.min_clearance_m - 1e-9, min(heights)


def test_guidance_armed_closer_than_the_clearance_climbs_to_it_at_once() -> None:
    """Armed 0.5 m above the sleeve (below the 0.9 m clearance): from the first setpoint with the sleeve
    known, none is closer than the clearance (the mutant above held 0.5 m)."""
    f = Flight(p=(SLEEVE[0], SLEEVE[1], SLEEVE[2] - 0.5))
    f.tick(OperatorCommand.ARM)
    heights = []
    for _ in range(100):
        out = f.tick()
        assert out.setpoint is not None and out.memory.sleeve is not None
        heights.append(SLEEVE[2] - out.setpoint.p_ned_m[2])
    assert min(heights) >= CFG.min_clearance_m - 1e-9, min(heights)


def test_after_a_pause_the_command_moves_no_faster_than_the_speed_limits() -> None:
    """Ticks late by a second (a stalled loop): the planner plans at most 2 / rate_hz of motion, so the next
    setpoint moves at most the speed limits over that, not a second's worth that the envelope would then
    have to cut (a review's mutant without the time-step cap passed every test)."""
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    for _ in range(10):
        f.tick()
    prev = f.log[-1].setpoint
    assert prev is not None
    f.now += 10**9
    out = f.tick()
    assert out.setpoint is not None and out.state is S.POSITION_ADJUST
    step = math.dist(out.setpoint.p_ned_m, prev.p_ned_m)
    assert 0.0 < step <= math.hypot(CFG.max_speed_h_mps, CFG.max_speed_v_mps) * 2.0 / CFG.rate_hz + 1e-9
    assert out.envelope_reason == ""


def test_docked_is_not_reported_while_the_sleeve_is_not_seen() -> None:
    """In HOLD, frames and estimates stop: the hold stays where it is, but the 2 s in tolerance that report
    success count only while the sleeve is seen (they used to run on, and success was announced with no
    camera frame since HOLD began)."""
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    assert not f.g.memory.docked
    for _ in range(round(3.0 * CFG.rate_hz)):
        out = f.tick(est=None, frames=False)
        if out.state is not S.HOLD:
            break
        assert not out.memory.docked
    f2 = Flight()
    f2.tick(OperatorCommand.ARM)
    f2.until(S.HOLD)
    for _ in range(round((CFG.hold_time_s + 0.5) * CFG.rate_hz)):
        f2.tick()
    assert f2.g.memory.docked  # the same hold with the sleeve in view is docked


def test_a_perfect_vehicle_is_guided_to_hold_and_reported_docked() -> None:
    f = Flight()
    assert f.tick(OperatorCommand.ARM).state is S.HOVER_IDENTIFY
    f.until(S.POSITION_ADJUST)
    f.until(S.ALTITUDE_ADJUST)
    assert not f.until(S.HOLD).docked
    for _ in range(round(CFG.hold_time_s * CFG.rate_hz) - 2):
        assert not f.tick().docked, "docked only after hold_time_s within tolerance"
    for _ in range(4):
        f.tick()
    assert f.g.memory.docked and any("docked" in n for o in f.log for n in o.notes)
    assert f.p[2] == SLEEVE[2] - CFG.dock_height_m and math.isclose(f.yaw, math.pi / 2)
    assert f.offboard_requests == 1
    changes = [o.transition.reason for o in f.log if o.transition.reason]
    assert len(changes) == 4


def test_offboard_is_requested_only_after_the_warmup_of_streaming() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    ticks = 1
    while not f.log[-1].request_offboard:
        assert f.log[-1].setpoint is not None, "the stream runs before OFFBOARD is requested"
        f.tick()
        ticks += 1
    assert (ticks - 1) * DT_NS >= CFG.offboard_warmup_s * 1e9


def test_offboard_refused_by_the_autopilot_ends_the_approach_and_stops_the_stream() -> None:
    f = Flight(deny_offboard=True)
    f.tick(OperatorCommand.ARM)
    out = f.until(S.IDLE)
    assert out.state is S.IDLE and "denied" in out.transition.reason
    assert out.setpoint is None
    assert all(f.tick().setpoint is None for _ in range(50)) and f.offboard_requests == 1


def test_pilot_take_over_ends_the_approach_at_once_and_never_asks_for_offboard_again() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    f.tick()
    f.mode = POSCTL  # the pilot flips the switch
    out = f.tick()
    assert out.state is S.IDLE and "left OFFBOARD" in out.transition.reason and out.setpoint is None
    for _ in range(200):  # the autopilot could take OFFBOARD again: we never ask, nor stream
        f.tick()
        assert out.state is S.IDLE and out.setpoint is None and not out.request_offboard
    assert f.offboard_requests == 1
    assert f.tick(OperatorCommand.ARM).state is S.HOVER_IDENTIFY  # a new arm starts afresh
    assert f.until(S.POSITION_ADJUST, max_ticks=100)
    assert f.offboard_requests == 2


def test_target_lost_mid_approach_holds_then_aborts_then_climbs_and_goes_idle() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    for _ in range(round(4.0 * CFG.rate_hz)):  # 4 s into the approach: below the abort height
        f.tick()
    frozen = f.log[-1].setpoint
    assert frozen is not None
    assert frozen.p_ned_m[2] > SLEEVE[2] - CFG.abort_climb_m, (
        "lost below the abort height, so ABORT must climb"
    )
    lost_at = f.now
    out = f.tick(est=None)
    assert any("target lost" in n for n in out.notes)
    while out.state is S.POSITION_ADJUST:
        assert out.setpoint is not None and out.setpoint.p_ned_m == frozen.p_ned_m, "holds while lost"
        out = f.tick(est=None)
    assert out.state is S.ABORT and "target lost" in out.transition.reason
    assert (f.now - DT_NS - lost_at) * 1e-9 >= CFG.target_lost_abort_s - 1e-9
    zs: list[float] = []
    while out.state is S.ABORT:
        assert out.setpoint is not None
        zs.append(out.setpoint.p_ned_m[2])
        assert out.setpoint.p_ned_m[:2] == frozen.p_ned_m[:2]
        out = f.tick(est=None)
    assert all(b <= a for a, b in itertools.pairwise(zs)), "ABORT never descends"
    assert min(zs) == SLEEVE[2] - CFG.abort_climb_m
    assert out.state is S.IDLE and out.setpoint is None
    hold_ticks = sum(1 for z in zs if z == zs[0])
    assert hold_ticks >= CFG.target_lost_hold_s * CFG.rate_hz


def test_a_brief_target_loss_is_ridden_through_by_holding_and_resuming() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    f.tick()
    for _ in range(10):
        assert f.tick(frames=False).state is S.POSITION_ADJUST
    out = f.tick()
    assert "target regained: resuming" in out.notes
    assert f.until(S.HOLD).state is S.HOLD


def test_an_operator_abort_while_docked_climbs_to_the_abort_height() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    out = f.tick(OperatorCommand.ABORT)
    assert out.state is S.ABORT and "operator abort" in out.transition.reason
    f.until(S.IDLE, est=None)
    assert f.p[2] == SLEEVE[2] - CFG.abort_climb_m


def _aborted_at_the_top(f: Flight) -> GuidanceOutput:
    """Dock, abort, and run until guidance asks PX4 to hold; returns that tick's output."""
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    f.tick(OperatorCommand.ABORT)
    for _ in range(round((CFG.target_lost_hold_s + CFG.abort_climb_m / CFG.max_speed_v_mps + CFG.abort_hold_s + 5)
                         * CFG.rate_hz)):
        out = f.tick(est=None)
        if out.request_hand_back:
            return out
        assert out.state is S.ABORT and out.setpoint is not None
    raise AssertionError("the hold was never requested")


def test_an_abort_asks_px4_to_hold_while_still_streaming_and_stops_once_it_holds() -> None:
    f = Flight()
    out = _aborted_at_the_top(f)
    assert out.state is S.ABORT and out.setpoint is not None, "the request goes out with the stream still on"
    assert f.p[2] == SLEEVE[2] - CFG.abort_climb_m
    top_since = f.g.memory.t_abort_top_since_ns
    assert top_since is not None and (f.now - DT_NS - top_since) * 1e-9 >= CFG.abort_hold_s - 1e-9
    end = f.tick(est=None)  # the next heartbeat shows AUTO_LOITER
    assert end.state is S.IDLE and "PX4 holds" in end.transition.reason and end.setpoint is None
    assert f.hold_requests == 1


def test_a_hold_request_px4_does_not_follow_keeps_the_top_streamed_until_the_timeout() -> None:
    f = Flight(holds_when_asked=False)
    out = _aborted_at_the_top(f)
    assert out.setpoint is not None
    top, t_asked = out.setpoint.p_ned_m, f.now - DT_NS
    streamed = []
    while (end := f.tick(est=None)).state is S.ABORT:
        assert end.setpoint is not None and end.setpoint.p_ned_m == top and not end.request_hand_back
        streamed.append(end)
    assert (f.now - DT_NS - t_asked) * 1e-9 > CFG.hand_back_timeout_s
    assert len(streamed) >= round(CFG.hand_back_timeout_s * CFG.rate_hz) - 1
    assert end.state is S.IDLE and "no heartbeat showed PX4 holding" in end.transition.reason
    assert end.setpoint is None
    assert f.hold_requests == 1


def test_an_abort_with_the_estimate_already_below_the_climb_height_does_not_descend() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    f.tick()
    z0 = f.p[2]  # still high, more than abort_climb_m above the sleeve
    assert z0 < SLEEVE[2] - CFG.abort_climb_m
    f.tick(OperatorCommand.ABORT)
    f.until(S.IDLE)
    assert max(o.setpoint.p_ned_m[2] for o in f.log if o.state is S.ABORT and o.setpoint) <= z0


def test_guidance_step_is_pure() -> None:
    mem = GuidanceMemory()
    tick = TickInputs(
        OperatorCommand.ARM,
        AutopilotStatus(0, True, POSCTL, 0, "", 2),
        VehicleState(0, START),
        estimate(0),
        0,
    )
    assert guidance_step(mem, tick, 0, CFG) == guidance_step(mem, tick, 0, CFG)
    assert mem == GuidanceMemory()


# ----------------------------------------------------------------------------------------------- property

finite_or_not = st.one_of(
    st.floats(-60, 60, allow_nan=False), st.sampled_from([math.nan, math.inf, -math.inf])
)
yaw_values = st.one_of(
    st.floats(-math.pi / 2, math.pi / 2, exclude_max=True),
    st.sampled_from([-math.pi / 2, math.pi / 2 - 1e-12, -math.pi / 2 + 1e-12, math.nan]),
)


@st.composite
def estimates(draw: st.DrawFn) -> tuple[str, tuple[float, float, float], float, bool]:
    kind = draw(st.sampled_from(["near", "jump", "bad", "none"]))
    if kind == "near":
        d = draw(st.tuples(*(st.floats(-0.3, 0.3),) * 3))
        p = (SLEEVE[0] + d[0], SLEEVE[1] + d[1], SLEEVE[2] + d[2])
    elif kind == "jump":
        d = draw(st.tuples(*(st.floats(-8, 8),) * 3))
        p = (SLEEVE[0] + d[0], SLEEVE[1] + d[1], SLEEVE[2] + d[2])
    else:
        p = draw(st.tuples(finite_or_not, finite_or_not, finite_or_not))
    if kind == "bad":
        return kind, p, draw(yaw_values), draw(st.booleans())
    return kind, p, draw(yaw_values.filter(lambda y: not math.isnan(y))), True


NOMINAL: dict[str, object] = {
    "vehicle": "follow",
    "jump": (0.0, 0.0, 0.0),
    "frames": True,
    "autopilot": "ok",
    "command": OperatorCommand.NONE,
    "dt_ns": DT_NS,
}


@st.composite
def disturbances(draw: st.DrawFn) -> dict[str, object]:
    """One tick where one thing (sometimes everything) is wrong."""
    wild = {
        "est": draw(estimates()),
        "vehicle": draw(st.sampled_from(["follow", "nan", "jump", "none"])),
        "jump": draw(st.tuples(*(st.floats(-30, 30),) * 3)),
        "frames": draw(st.booleans()),
        "autopilot": draw(st.sampled_from(["ok", "stale", "posctl", "disarmed"])),
        "command": draw(st.sampled_from([OperatorCommand.NONE, OperatorCommand.ARM, OperatorCommand.ABORT])),
        "dt_ns": draw(st.sampled_from([DT_NS, 0, DT_NS // 3, 7 * DT_NS, 40 * DT_NS])),
    }
    aspect = draw(
        st.sampled_from(["est", "est", "est", "vehicle", "frames", "autopilot", "command", "dt_ns", "all"])
    )
    if aspect == "all":
        return wild
    keep = {aspect, "jump"} if aspect == "vehicle" else {aspect}
    near = ("near", SLEEVE, SLEEVE_YAW, True)
    return dict(NOMINAL, est=near) | {k: v for k, v in wild.items() if k in keep}


def expand(script: list[tuple[int, int, dict[str, object]]]) -> list[dict[str, object]]:
    """(nominal ticks, repeats, disturbance) triples -> ticks. Nominal ticks reuse the last near estimate."""
    out: list[dict[str, object]] = []
    near: tuple[str, tuple[float, float, float], float, bool] = ("near", SLEEVE, SLEEVE_YAW, True)
    for n_nominal, repeats, bad in script:
        out.extend(dict(NOMINAL, est=near) for _ in range(n_nominal))
        out.extend([bad] * repeats)
        est = bad["est"]
        if est[0] == "near" and not math.isnan(est[2]):  # type: ignore[index]
            near = est  # type: ignore[assignment]
    return out


scripts = st.lists(st.tuples(st.integers(0, 300), st.integers(1, 4), disturbances()), min_size=1, max_size=8)


def _tick_inputs(t: dict[str, object], now: int, last: Setpoint | None, mode: int) -> TickInputs:
    est_t: tuple[str, tuple[float, float, float], float, bool] = t["est"]  # type: ignore[assignment]
    kind, p, yaw, confident = est_t
    est = None if kind == "none" else SleeveEstimate(now, p, yaw, (0.01,) * 3, 0.01, 5, now, confident)
    vp = START if last is None else last.p_ned_m
    vehicle: VehicleState | None = {
        "follow": VehicleState(now, vp, q_ned_frd=quat_from_euler(0, 0, last.yaw_rad if last else 0.5)),
        "nan": VehicleState(now, (math.nan, vp[1], vp[2])),
        "jump": VehicleState(now, t["jump"]),  # type: ignore[arg-type]
        "none": None,
    }[t["vehicle"]]  # type: ignore[index]
    ap_kind = t["autopilot"]
    ap = AutopilotStatus(
        now - (3 * 10**9 if ap_kind == "stale" else 0),
        ap_kind != "disarmed",
        POSCTL if ap_kind == "posctl" else mode,
        0,
        "",
        2,
    )
    return TickInputs(t["command"], ap, vehicle, est, now if t["frames"] else now - 10**9)  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scripts)
def test_no_emitted_setpoint_ever_leaves_the_envelope_or_steps(
    raw: list[tuple[int, int, dict[str, object]]],
) -> None:
    script = expand(raw)
    raw_ticks = {id(bad): bad for _, _, bad in raw}
    mem = GuidanceMemory()
    now = 10**12
    mode = POSCTL
    prev: Setpoint | None = None
    prev_zmax: float | None = None
    armed_once = False
    for i, t in enumerate(script):
        if i == 0 or (mem.state is S.IDLE and t is not raw_ticks.get(id(t))):
            t = dict(t, command=OperatorCommand.ARM)  # the operator re-arms after every end
        inputs = _tick_inputs(t, now, mem.last_setpoint, mode)
        out = guidance_step(mem, inputs, now, CFG)
        if out.request_offboard:
            assert out.state is S.HOVER_IDENTIFY and mem.t_offboard_requested_ns is None
            mode = OFFBOARD
        if out.request_hand_back:  # (this PX4 never follows it: the stream must end by the timeout)
            assert out.state is S.ABORT and out.setpoint is not None and mem.t_hand_back_requested_ns is None
        ap_in = inputs.autopilot
        if (mem.state is S.ABORT and out.state is S.IDLE and mem.offboard_seen and ap_in is not None
                and t["autopilot"] == "ok" and ap_in.offboard):
            asked = mem.t_hand_back_requested_ns  # PX4 follows us: the stream ends only at the timeout
            assert asked is not None and (now - asked) * 1e-9 > CFG.hand_back_timeout_s, out.transition.reason
        if out.state is S.IDLE:
            mode = POSCTL if t["command"] is not OperatorCommand.ARM else mode
            assert out.setpoint is None and not out.request_offboard
            prev = prev_zmax = None
        else:
            armed_once = True
            sp = out.setpoint
            m = out.memory
            assert sp is not None and m.arm_pose is not None
            ctx = EnvelopeContext(
                CFG,
                m.arm_pose.p_ned_m,
                m.arm_pose.yaw_rad,
                m.sleeve.p_ned_m if m.sleeve is not None else None,
            )
            assert inside_envelope(sp, ctx), (sp, ctx)
            assert all(math.isfinite(x) for x in (*sp.p_ned_m, sp.yaw_rad, *(sp.v_ned_mps or ())))
            zmax = envelope_bounds(ctx)[1]
            if prev is not None:
                shift = max(0.0, (prev_zmax if prev_zmax is not None else zmax) - zmax)
                assert math.dist(sp.p_ned_m, prev.p_ned_m) <= CFG.max_step_m + shift + 1e-9
                if mem.state is S.ABORT and out.state is S.ABORT:
                    assert sp.p_ned_m[2] <= prev.p_ned_m[2] + 1e-12, "ABORT never descends"
            prev, prev_zmax = sp, zmax
        mem = out.memory
        now += t["dt_ns"]  # type: ignore[operator]
    assert armed_once or script[0]["est"] is not None


def test_the_memory_is_reset_by_every_new_arm() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    f.tick(OperatorCommand.ABORT)
    f.until(S.IDLE, est=None)
    m = f.g.memory
    assert m == dataclasses.replace(
        GuidanceMemory(), t_state_entered_ns=m.t_state_entered_ns, t_last_tick_ns=m.t_last_tick_ns
    )


# ------------------------------------------------------------------ target jumps, OFFBOARD window, take-over


def _docked_flight() -> Flight:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.HOLD)
    return f


def test_a_jump_to_another_sleeve_while_docked_holds_then_aborts_and_never_follows_it() -> None:
    """The tracker re-locks onto a sleeve 1 m east and 3 m lower (another phase of a double circuit): the
    vehicle must not fly to it, and the envelope keeps its clearance to the sleeve it was docked on."""
    f = _docked_flight()
    docked = f.log[-1].setpoint
    assert docked is not None
    other = (SLEEVE[0], SLEEVE[1] + 1.0, SLEEVE[2] + 3.0)
    outs = []
    for _ in range(round((CFG.target_lost_abort_s + 2.0) * CFG.rate_hz)):
        outs.append(f.tick(est=estimate(f.now, p=other)))
    assert any("jumped" in n for o in outs for n in o.notes)
    assert S.ABORT in {o.state for o in outs}
    assert f.g.memory.sleeve is not None and f.g.memory.sleeve.p_ned_m == SLEEVE
    for o in outs:
        sp = o.setpoint
        assert sp is not None
        assert math.hypot(sp.p_ned_m[0] - docked.p_ned_m[0], sp.p_ned_m[1] - docked.p_ned_m[1]) < 1e-9
        assert sp.p_ned_m[2] <= docked.p_ned_m[2] + 1e-9, "never lower than the docked pose"


def test_a_small_refinement_of_the_estimate_is_still_followed() -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    moved = (SLEEVE[0] + 0.5 * CFG.max_target_jump_m, SLEEVE[1], SLEEVE[2])
    f.tick(est=estimate(f.now, p=moved))
    assert f.g.memory.sleeve is not None and f.g.memory.sleeve.p_ned_m == moved
    assert f.g.memory.t_target_lost_since_ns is None


jumps = st.tuples(
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 3.0),
    st.floats(-math.pi, math.pi),
).filter(lambda j: math.hypot(*j[:3]) > 1e-3)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([S.POSITION_ADJUST, S.ALTITUDE_ADJUST, S.HOLD]), jumps, st.booleans())
def test_after_any_jump_beyond_the_limits_the_vehicle_only_holds_or_climbs(
    state: ApproachState, jump: tuple[float, float, float, float, float], yaw_jump: bool
) -> None:
    f = Flight()
    f.tick(OperatorCommand.ARM)
    f.until(state)
    for _ in range(7):  # part way through the state
        f.tick()
    before = f.log[-1].setpoint
    assert before is not None
    ux, uy, uz, extra_m, dyaw = jump
    norm = math.hypot(ux, uy, uz)
    size = CFG.max_target_jump_m * 1.01 + extra_m
    p = (SLEEVE[0] + ux / norm * size, SLEEVE[1] + uy / norm * size, SLEEVE[2] + uz / norm * size)
    yaw = SLEEVE_YAW
    if yaw_jump:  # a yaw jump alone, beyond the limit (modulo pi)
        p = SLEEVE
        yaw = SLEEVE_YAW + math.copysign(math.radians(CFG.max_target_jump_deg * 1.05) + abs(dyaw) / 4, dyaw)
    for _ in range(round((CFG.target_lost_abort_s + 1.0) * CFG.rate_hz)):
        out = f.tick(est=estimate(f.now, p=p, yaw=yaw))
        sp = out.setpoint
        assert sp is not None
        assert math.hypot(sp.p_ned_m[0] - before.p_ned_m[0], sp.p_ned_m[1] - before.p_ned_m[1]) < 1e-9
        assert sp.p_ned_m[2] <= before.p_ned_m[2] + 1e-9
        assert math.isclose(sp.yaw_rad, before.yaw_rad, abs_tol=1e-9)
    assert f.g.state is S.ABORT


@dataclass
class LaggingPx4:
    """PX4 switches to OFFBOARD the moment it is asked (``switches``), but we learn it from its 1 Hz heartbeat
    (each showing the mode when it was sent) or, with ``ack``, from the ACCEPTED COMMAND_ACK one tick later."""

    switches: bool = True
    ack: bool = False
    now: int = 10**10
    requested_at: int | None = None
    g: Guidance = field(default_factory=lambda: Guidance(CFG))
    p: tuple[float, float, float] = START

    def tick(self, command: OperatorCommand = OperatorCommand.NONE) -> GuidanceOutput:
        now = self.now
        t_hb = now - (now - 3 * 10**8) % 10**9  # heartbeats at .3 s past each second
        req = self.requested_at
        shown = OFFBOARD if self.switches and req is not None and t_hb > req else POSCTL  # sent after it
        accepted = self.ack and self.switches and req is not None and now - req == DT_NS
        out = self.g.tick(TickInputs(command, AutopilotStatus(t_hb, True, shown, 0, "", 2),
                                     VehicleState(now, self.p), None, now, offboard_accepted=accepted), now)
        if out.request_offboard:
            self.requested_at = now
        if out.setpoint is not None:
            self.p = out.setpoint.p_ned_m
        self.now += DT_NS
        return out

    def until_requested(self) -> None:
        self.tick(OperatorCommand.ARM)
        while self.requested_at is None:
            self.tick()
        # the request goes out right after a heartbeat (not over a pilot's switch it cannot have seen yet),
        # so the next one, the first that can show OFFBOARD, is most of a second off
        from companion.guidance.state_machine import mode_request_window_s

        assert (self.requested_at - 3 * 10**8) % 10**9 <= mode_request_window_s(CFG) * 1e9


def test_an_abort_after_offboard_was_requested_but_before_the_heartbeat_shows_it_still_climbs_and_hands_back(
) -> None:
    px4 = LaggingPx4()
    px4.until_requested()
    out = px4.tick(OperatorCommand.ABORT)
    assert not px4.g.memory.offboard_reached, "the test needs the abort inside the window"
    assert out.state is S.ABORT and out.setpoint is not None, "PX4 may be in OFFBOARD already: keep streaming"
    for _ in range(round(1.1 * CFG.rate_hz)):
        assert px4.tick().state is S.ABORT
    assert px4.g.memory.offboard_reached
    # and it ends through ABORT -> IDLE (the daemon hands back to AUTO_LOITER on that transition)
    for _ in range(round((CFG.target_lost_hold_s + CFG.abort_climb_m / CFG.max_speed_v_mps + CFG.abort_hold_s + 5)
                         * CFG.rate_hz)):
        out = px4.tick()
        if out.state is S.IDLE:
            assert "abort complete" in out.transition.reason
            break
    else:
        raise AssertionError("the abort never completed")


def test_an_abort_when_offboard_was_requested_but_never_entered_ends_at_the_accept_timeout() -> None:
    px4 = LaggingPx4(switches=False)
    px4.until_requested()
    t_req = px4.requested_at
    assert t_req is not None
    assert px4.tick(OperatorCommand.ABORT).state is S.ABORT
    while px4.g.state is S.ABORT:
        out = px4.tick()
    assert out.state is S.IDLE and "did not enter OFFBOARD" in out.transition.reason
    assert (px4.now - DT_NS - t_req) * 1e-9 <= CFG.offboard_accept_timeout_s + 2 / CFG.rate_hz


def test_an_accepted_ack_counts_as_offboard_and_the_heartbeat_sent_before_the_switch_does_not_end_it() -> None:
    px4 = LaggingPx4(ack=True)
    px4.until_requested()
    out = px4.tick()  # the ACK arrives; the last heartbeat (sent before the switch) still shows POSCTL
    assert px4.g.memory.offboard_reached and out.state is S.HOVER_IDENTIFY
    for _ in range(5):
        assert px4.tick().state is S.HOVER_IDENTIFY
    assert px4.tick(OperatorCommand.ABORT).state is S.ABORT


def test_an_ack_never_confirmed_by_a_heartbeat_ends_the_approach_at_the_accept_timeout() -> None:
    """Accepted, but the pilot switched back before a heartbeat showed OFFBOARD (indistinguishable from the
    ACK-before-status race for a moment): nothing moves (POSITION_ADJUST needs a heartbeat showing OFFBOARD),
    and once the heartbeats had the time to show it, the approach ends."""
    px4 = LaggingPx4(ack=True)
    px4.until_requested()
    t_req = px4.requested_at
    assert t_req is not None
    px4.tick()
    px4.switches = False  # from the next heartbeat on, PX4 shows POSCTL
    start = px4.p
    while px4.g.state is S.HOVER_IDENTIFY:
        out = px4.tick()
        assert px4.p == start
    assert out.state is S.IDLE and "did not enter OFFBOARD" in out.transition.reason
    assert (px4.now - DT_NS - t_req) * 1e-9 <= CFG.offboard_accept_timeout_s + 2 / CFG.rate_hz


def test_a_mode_change_during_the_warmup_is_a_take_over_and_offboard_is_never_requested() -> None:
    g = Guidance(CFG)
    now = 0
    out = g.tick(TickInputs(OperatorCommand.ARM, AutopilotStatus(now, True, POSCTL, 0, "", 2),
                            VehicleState(now, START), None, now), now)
    assert out.state is S.HOVER_IDENTIFY
    now += DT_NS
    out = g.tick(TickInputs(OperatorCommand.NONE, AutopilotStatus(now, True, 4, 5, "AUTO_RTL", 2),
                            VehicleState(now, START), None, now), now)
    assert out.state is S.IDLE and "switched to AUTO_RTL" in out.transition.reason
    assert out.setpoint is None and not out.request_offboard


def test_arming_is_refused_unless_px4_holds_position_itself() -> None:
    for main, sub, ok in ((3, 0, True), (4, 3, True), (4, 5, False), (2, 0, False), (6, 0, False), (4, 4, False)):
        g = Guidance(CFG)
        out = g.tick(TickInputs(OperatorCommand.ARM, AutopilotStatus(0, True, main, sub, f"m{main}.{sub}", 2),
                                VehicleState(0, START), None, 0), 0)
        assert (out.state is S.HOVER_IDENTIFY) is ok, (main, sub, out.transition.reason)
        if not ok:
            assert "not POSCTL or AUTO_LOITER" in out.transition.reason


def test_a_sleeve_below_the_envelope_floor_is_not_flown_to_and_the_approach_ends() -> None:
    cfg = dataclasses.replace(CFG, max_radius_m=3.0)
    low = (START[0] - 1.0, START[1], START[2] + 5.0)  # 5 m below the arming height: dock 4 m below > 3 m
    f = Flight(cfg=cfg)
    f.tick(OperatorCommand.ARM)
    for _ in range(round((cfg.identify_timeout_s + 1.0) * cfg.rate_hz)):
        out = f.tick(est=estimate(f.now, p=low))
        if out.state is not S.HOVER_IDENTIFY:
            break
    assert out.state is S.ABORT and "outside the 3 m envelope" in out.transition.reason


def test_an_adjustment_that_never_arrives_aborts_at_the_adjust_timeout() -> None:
    cfg = dataclasses.replace(CFG, adjust_timeout_s=5.0)
    f = Flight(cfg=cfg)
    f.tick(OperatorCommand.ARM)
    f.until(S.POSITION_ADJUST)
    for _ in range(round(6.0 * cfg.rate_hz)):  # a vehicle that never gets there: it stays 5 m off
        out = f.g.tick(TickInputs(OperatorCommand.NONE, AutopilotStatus(f.now, True, OFFBOARD, 0, "", 2),
                                  VehicleState(f.now, (START[0] + 5.0, START[1], START[2])), estimate(f.now),
                                  f.now), f.now)
        f.now += DT_NS
        if out.state is not S.POSITION_ADJUST:
            break
    assert out.state is S.ABORT and "mid waypoint not reached within 5 s" in out.transition.reason


def test_a_heartbeat_right_after_the_ack_still_showing_the_old_mode_is_not_a_take_over() -> None:
    """PX4 publishes the ACK a few ms before its new status: the next heartbeat may still show POSCTL."""
    g = Guidance(CFG)
    now = 0

    def tick(mode: int, accepted: bool = False, cmd: OperatorCommand = OperatorCommand.NONE) -> GuidanceOutput:
        nonlocal now
        out = g.tick(TickInputs(cmd, AutopilotStatus(now, True, mode, 0, "", 2), VehicleState(now, START), None,
                                now, offboard_accepted=accepted), now)
        now += DT_NS
        return out

    tick(POSCTL, cmd=OperatorCommand.ARM)
    while not tick(POSCTL).request_offboard:
        pass
    assert tick(POSCTL, accepted=True).state is S.HOVER_IDENTIFY  # ACK
    for _ in range(3):
        assert tick(POSCTL).state is S.HOVER_IDENTIFY  # heartbeats sent before the switch, arriving now
    assert tick(OFFBOARD).state is S.HOVER_IDENTIFY and g.memory.offboard_seen
    out = tick(POSCTL)  # now it is real: the pilot switched back
    assert out.state is S.IDLE and "left OFFBOARD" in out.transition.reason


def test_an_estimate_walking_away_in_small_steps_is_followed_no_further_than_the_jump_and_drift_limits() -> None:
    """1 m/s of walking is no drift of PX4's estimate: the reference follows it at max_target_drift_mps only,
    so the vehicle holds once the estimate is max_target_jump_m past that (and aborts later)."""
    f = _docked_flight()
    docked = f.log[-1].setpoint
    assert docked is not None
    t0 = f.now
    states = []
    for k in range(1, 41):  # 0.1 m further east every 5 ticks: 4 m in all
        p = (SLEEVE[0], SLEEVE[1] + 0.1 * (k // 5 + 1), SLEEVE[2])
        for _ in range(5):
            out = f.tick(est=estimate(f.now, p=p))
            states.append(out.state)
            sp = out.setpoint
            assert sp is not None
            drift = CFG.max_target_drift_mps * (f.now - t0) * 1e-9
            assert sp.p_ned_m[1] - docked.p_ned_m[1] <= CFG.max_target_jump_m + drift + 1e-9
    assert f.g.memory.sleeve is not None
    assert math.dist(f.g.memory.sleeve.p_ned_m, SLEEVE) <= CFG.max_target_jump_m + drift + 1e-9
    assert any("jumped" in n for o in f.log for n in o.notes)
    # and with no drift allowed the old rule holds exactly
    cfg0 = dataclasses.replace(CFG, max_target_drift_mps=0.0)
    g = Flight(cfg=cfg0)
    g.tick(OperatorCommand.ARM)
    g.until(S.HOLD)
    for k in range(1, 41):
        p = (SLEEVE[0], SLEEVE[1] + 0.1 * (k // 5 + 1), SLEEVE[2])
        for _ in range(5):
            g.tick(est=estimate(g.now, p=p))
    assert g.g.memory.sleeve is not None
    assert math.dist(g.g.memory.sleeve.p_ned_m, SLEEVE) <= CFG.max_target_jump_m + 1e-9


# ------------------------------------------------------------------ drift of PX4's position estimate


def test_a_slow_drift_of_the_estimate_is_followed_while_docked_and_never_taken_for_a_jump() -> None:
    """PX4's GNSS position estimate wanders: the sleeve, fixed in the world, moves in the local frame at a few
    cm/s. A reference fixed at identification called 0.3 m of that a jump and aborted a good hold (the
    ``estimator`` scenario's GNSS runs)."""
    f = _docked_flight()
    rate = 0.8 * CFG.max_target_drift_mps
    t0 = f.now
    p = SLEEVE
    for _ in range(round(18.0 * CFG.rate_hz)):  # 18 s: 0.72 m of drift, over twice the jump limit
        dt = (f.now - t0) * 1e-9
        p = (SLEEVE[0] + rate * dt * 0.6, SLEEVE[1] + rate * dt * 0.8, SLEEVE[2])
        out = f.tick(est=estimate(f.now, p=p))
        assert out.state is S.HOLD, out.transition.reason
        assert not any("lost" in n for n in out.notes)
    assert f.g.memory.sleeve is not None and f.g.memory.sleeve.p_ned_m == p
    sp = f.log[-1].setpoint
    assert sp is not None
    assert math.hypot(sp.p_ned_m[0] - p[0], sp.p_ned_m[1] - p[1]) < 0.02  # still docked over the sleeve


KINDS = st.sampled_from(["ok", "ok", "ok", "none", "nan", "unconfident"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-0.3, 0.3),
                          st.floats(-0.4, 0.4), KINDS, st.integers(1, 3)), min_size=1, max_size=60))
def test_the_jump_reference_moves_no_faster_or_further_than_the_drift_limits_and_not_while_the_target_is_lost(
    offsets: list[tuple[float, float, float, float, str, int]]
) -> None:
    f = _docked_flight()
    origin = f.g.memory.identified_first
    assert origin is not None
    for dx, dy, dz, dyaw, kind, ticks in offsets:
        before = f.g.memory.identified
        assert before is not None
        t_prev = f.g.memory.t_last_tick_ns
        est = estimate(f.now, p=(SLEEVE[0] + dx, SLEEVE[1] + dy, SLEEVE[2] + dz), yaw=SLEEVE_YAW + dyaw,
                       confident=kind != "unconfident")
        if kind == "nan":
            est = dataclasses.replace(est, p_ned_m=(math.nan, est.p_ned_m[1], est.p_ned_m[2]))
        seen = kind == "ok"
        f.now += (ticks - 1) * DT_NS  # irregular tick spacing
        out = f.tick(est=None if kind == "none" else est)
        after = out.memory.identified
        if out.state not in (S.POSITION_ADJUST, S.ALTITUDE_ADJUST, S.HOLD):
            break
        assert after is not None and t_prev is not None
        dt = min((out.memory.t_last_tick_ns - t_prev) * 1e-9, 2.0 / CFG.rate_hz)  # type: ignore[operator]
        moved = math.dist(after.p_ned_m, before.p_ned_m)
        turned = abs(wrap_half_pi(after.yaw_rad - before.yaw_rad))
        assert moved <= CFG.max_target_drift_mps * dt + 1e-12
        assert turned <= math.radians(CFG.max_target_drift_dps) * dt + 1e-12
        if not seen or any("lost" in n for n in out.notes) or out.memory.t_target_lost_since_ns is not None:
            assert after == before  # a lost target never moves the reference
        assert math.hypot(after.p_ned_m[0] - origin.p_ned_m[0],
                          after.p_ned_m[1] - origin.p_ned_m[1]) <= CFG.max_target_drift_h_m + 1e-9
        assert abs(after.p_ned_m[2] - origin.p_ned_m[2]) <= CFG.max_target_drift_v_m + 1e-9
        assert abs(wrap_half_pi(after.yaw_rad - origin.yaw_rad)) <= math.radians(CFG.max_target_drift_yaw_deg) + 1e-9


def _docked_under(est_at: Callable[[int, float], SleeveEstimate], check: Callable[[Setpoint], None],
                  seconds: float = 60.0) -> list[GuidanceOutput]:
    """Dock, then feed ``est_at(now_ns, seconds since docking)`` each tick for ``seconds`` (until the
    approach ends), calling ``check`` on every setpoint; the outputs."""
    f = _docked_flight()
    t0 = f.now
    outs = []
    for _ in range(round(seconds * CFG.rate_hz)):
        out = f.tick(est=est_at(f.now, (f.now - t0) * 1e-9))
        outs.append(out)
        if out.state is S.IDLE:
            break  # aborted and handed back
        assert out.setpoint is not None
        check(out.setpoint)
    return outs


@pytest.mark.parametrize(("v_mps", "axis"), [((0.0, 0.0, 0.045), "down"), ((0.0, 0.045, 0.0), "east")])
def test_a_slowly_walking_estimate_is_followed_no_further_than_the_total_drift_limits_then_aborts(
    v_mps: tuple[float, float, float], axis: str
) -> None:
    """An estimate sinking (or sliding) at 0.045 m/s, under the drift rate: followed without a limit in all,
    the commanded height above the real sleeve went from 1.0 m to 0.10 m in 20 s and below it after 30 s."""
    docked = _docked_flight().log[-1].setpoint
    assert docked is not None

    def check(sp: Setpoint) -> None:
        # above the real sleeve by at least the docking height less the two allowances
        assert SLEEVE[2] - sp.p_ned_m[2] >= (CFG.dock_height_m - CFG.max_target_drift_v_m
                                              - CFG.max_target_jump_m - 1e-6)
        assert math.hypot(sp.p_ned_m[0] - docked.p_ned_m[0], sp.p_ned_m[1] - docked.p_ned_m[1]) <= (
            CFG.max_target_drift_h_m + CFG.max_target_jump_m + 1e-6)

    outs = _docked_under(lambda now, t: estimate(now, p=(SLEEVE[0] + v_mps[0] * t, SLEEVE[1] + v_mps[1] * t,
                                                         SLEEVE[2] + v_mps[2] * t)), check)
    assert any("jumped" in n for o in outs for n in o.notes)
    assert S.ABORT in {o.state for o in outs}


def test_a_slowly_turning_estimate_is_followed_no_further_than_the_total_yaw_limit() -> None:
    def check(sp: Setpoint) -> None:
        # from the sleeve's yaw as identified (the docking heading is along the sleeve, modulo pi)
        assert math.degrees(abs(wrap_half_pi(sp.yaw_rad - SLEEVE_YAW))) <= (
            CFG.max_target_drift_yaw_deg + CFG.max_target_jump_deg + 0.01)  # + a tick of turn

    outs = _docked_under(lambda now, t: estimate(now, yaw=SLEEVE_YAW + math.radians(0.45) * t), check)
    assert S.ABORT in {o.state for o in outs}
