"""The per-tick guidance: scripted approaches (loss, take-over, abort, OFFBOARD refused), and a property
over arbitrary input sequences (NaN/inf, jumps, missing estimates, yaw wrap): no setpoint leaves the envelope.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import GuidanceConfig
from companion.domain import ApproachState, AutopilotStatus, Setpoint, SleeveEstimate, VehicleState
from companion.geometry import quat_from_euler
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
START = (-12.5, 14.5, -15.5)
SLEEVE = (-14.5, 14.5, -11.1)
SLEEVE_YAW = -math.pi / 2  # 90 deg modulo pi


def estimate(
    now: int, p: tuple[float, float, float] = SLEEVE, yaw: float = SLEEVE_YAW, confident: bool = True
) -> SleeveEstimate:
    return SleeveEstimate(now, p, yaw, (0.01, 0.01, 0.01), 0.01, 20, now, confident)


@dataclass
class Flight:
    """A perfect vehicle that sits on its setpoint, and a PX4 that accepts OFFBOARD when asked."""

    cfg: GuidanceConfig = CFG
    p: tuple[float, float, float] = START
    yaw: float = math.radians(30.0)
    mode: int = POSCTL
    now: int = 0
    g: Guidance = field(init=False)
    log: list[GuidanceOutput] = field(default_factory=list)
    offboard_requests: int = 0
    deny_offboard: bool = False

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
                AutopilotStatus(now, True, self.mode, 0, "", 2),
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
        out = guidance_step(mem, _tick_inputs(t, now, mem.last_setpoint, mode), now, CFG)
        if out.request_offboard:
            assert out.state is S.HOVER_IDENTIFY and mem.t_offboard_requested_ns is None
            mode = OFFBOARD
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
