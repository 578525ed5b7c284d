"""A kinematic PX4-like multicopter and its MAVLink endpoint.

``KinematicVehicle`` is pure dynamics (no I/O, no clock): ``step(dt_s)`` advances a position controller with
limits on horizontal/vertical speed and acceleration and on yaw rate, a first-order velocity lag with a small
integrator (so steady wind is rejected), wind (mean + Ornstein-Uhlenbeck gusts acting through drag) and
attitude from the commanded acceleration (thrust along body -z). ``true_pose()`` is the truth for the
synthetic camera; ``estimate()`` is what the autopilot publishes: truth + the estimator's error
(``EstimateError``: a wandering position bias and a heading error) + seeded white position noise. The vehicle
flies its estimate, as PX4 does: it holds its *estimated* position on the target, so its true position is
the target less the bias.

``VehicleEndpoint`` speaks MAVLink 2 as system 1 component 1 (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4), armed
and in air, with the PX4 modes POSCTL, AUTO_LOITER and OFFBOARD:

- OFFBOARD (DO_SET_MODE main 6) is accepted only while setpoints stream faster than 2 Hz (at least 3 in the
  last second and the newest within 0.5 s; stricter than PX4, which asks for one newer than COM_OF_LOSS_T),
  else COMMAND_ACK TEMPORARILY_REJECTED (as PX4's commander answers a mode it cannot enter);
- in OFFBOARD, 1.0 s (COM_OF_LOSS_T) without a setpoint falls back to ``offboard_loss_mode``, holding where
  the vehicle is: POSCTL by default (PX4's default COM_OBL_RC_ACT 0, Position mode), AUTO_LOITER for
  COM_OBL_RC_ACT 5 (Hold);
- ``pilot_set_mode()`` simulates the pilot switching modes on the RC;
- publishes LOCAL_POSITION_NED + ATTITUDE_QUATERNION at 50 Hz, HEARTBEAT and EXTENDED_SYS_STATE at 1 Hz on
  a fixed schedule (as PX4: a mode change shows in the next scheduled heartbeat, up to 1 s later), with the
  base_mode flags PX4 derives from the mode (POSCTL: manual input + stabilize; AUTO: auto + guided +
  stabilize; OFFBOARD: stabilize);
- with several URLs it forwards frames between them (as PX4 / mavlink-router do), so a ground station on one
  URL reaches the companion on another.

Time: real time with ``run()``; or lock-step, where the caller advances sim time with ``await advance(dt_s)``
and reads it with ``now_ns()`` (hand ``endpoint.now_ns`` to ``MavLink(clock=...)`` so both share it). All of
the endpoint's rules (stream rate, offboard loss, publish schedule) run on that time.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType

import numpy as np
import numpy.typing as npt

from companion.domain import Quat, Vec3
from companion.geometry import quat_from_euler, quat_from_matrix, quat_multiply, wrap_pi
from companion.mavlink.codec import Codec, DecodedFrame
from companion.mavlink.px4 import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_VTOL_STATE_MC,
    TYPE_MASK_VELOCITY_IGNORE,
    TYPE_MASK_YAW_IGNORE,
    AutoSubMode,
    LandedState,
    MainMode,
    MavAutopilot,
    MavCmd,
    MavComponent,
    MavResult,
    MavSeverity,
    MavState,
    MavType,
    encode_custom_mode,
    mode_name,
)
from companion.mavlink.transport import Addr, UdpTransport
from companion.sim.scenario import EstimateErrorSpec, Run

__all__ = ["EstimateError", "KinematicVehicle", "Target", "VehicleEndpoint", "VehicleLimits", "VehicleTruth",
           "WindModel", "step_dynamics", "vehicle_for_run"]

log = logging.getLogger(__name__)
F64 = npt.NDArray[np.float64]
GRAVITY_MPS2 = 9.80665
MAX_SUBSTEP_S = 0.01


@dataclass(frozen=True)
class VehicleLimits:
    max_speed_h_mps: float = 2.0
    max_speed_v_mps: float = 1.0
    max_accel_h_mps2: float = 2.5
    max_accel_v_mps2: float = 2.0
    max_yaw_rate_rad_s: float = math.radians(60.0)
    position_gain_per_s: float = 1.0  # PX4 MPC_XY_P / MPC_Z_P ~ 1
    velocity_tau_s: float = 0.25  # first-order lag of the velocity loop
    velocity_integral_per_s: float = 1.0  # rejects steady wind
    yaw_gain_per_s: float = 2.0
    yaw_tau_s: float = 0.1
    drag_per_s: float = 0.4  # acceleration per m/s of air-relative velocity


@dataclass(frozen=True)
class WindModel:
    mean_mps: Vec3 = (0.0, 0.0, 0.0)
    gust_mps: float = 0.0  # one-sigma of the horizontal gust (vertical: 30 %)
    gust_tau_s: float = 2.0


EstimateError = EstimateErrorSpec  # the estimator's error the vehicle publishes and flies (one class for both)


@dataclass(frozen=True)
class Target:
    """What the vehicle's position controller tracks. ``p_ned_m`` None: velocity control with ``v_ned_mps``;
    ``yaw_rad`` None: keep the current heading."""

    p_ned_m: Vec3 | None
    yaw_rad: float | None
    v_ned_mps: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class VehicleTruth:
    t_s: float
    p_ned_m: Vec3
    v_ned_mps: Vec3
    a_ned_mps2: Vec3  # commanded (thrust) acceleration, gravity excluded
    yaw_rad: float
    yaw_rate_rad_s: float
    q_ned_frd: Quat
    integral: Vec3 = (0.0, 0.0, 0.0)


def _vec(a: F64) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


def _clamp_hv(a: F64, max_h: float, max_v: float) -> F64:
    out = a.copy()
    h = math.hypot(out[0], out[1])
    if h > max_h:
        out[:2] *= max_h / h
    out[2] = min(max_v, max(-max_v, out[2]))
    return out


def attitude_from_accel(a_ned_mps2: F64, yaw_rad: float) -> Quat:
    """Attitude whose thrust (body -z) produces ``a_ned_mps2`` against gravity, with heading ``yaw_rad``."""
    z_b = np.array([0.0, 0.0, GRAVITY_MPS2]) - a_ned_mps2
    z_b = z_b / np.linalg.norm(z_b)
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b = y_b / np.linalg.norm(y_b)
    x_b = np.cross(y_b, z_b)
    return quat_from_matrix(np.column_stack([x_b, y_b, z_b]))


def step_dynamics(s: VehicleTruth, target: Target, lim: VehicleLimits, wind_mps: F64,
                  dt_s: float) -> VehicleTruth:
    """One integration step (dt_s <= 10 ms recommended). Pure."""
    p = np.asarray(s.p_ned_m)
    v = np.asarray(s.v_ned_mps)
    integ = np.asarray(s.integral)
    v_ff = np.asarray(target.v_ned_mps, dtype=np.float64)
    v_cmd = lim.position_gain_per_s * (np.asarray(target.p_ned_m) - p) + v_ff if target.p_ned_m is not None else v_ff
    v_cmd = _clamp_hv(v_cmd, lim.max_speed_h_mps, lim.max_speed_v_mps)
    err_v = v_cmd - v
    a_raw = err_v / lim.velocity_tau_s + lim.velocity_integral_per_s * integ / lim.velocity_tau_s
    a_ctrl = _clamp_hv(a_raw, lim.max_accel_h_mps2, lim.max_accel_v_mps2)
    if np.allclose(a_ctrl, a_raw):  # anti-windup: integrate only while the acceleration is not saturated
        integ = np.clip(integ + err_v * dt_s, -2.0, 2.0)
    a_drag = lim.drag_per_s * (wind_mps - v)
    v_new = _clamp_hv(v + (a_ctrl + a_drag) * dt_s, lim.max_speed_h_mps, lim.max_speed_v_mps)
    p_new = p + 0.5 * (v + v_new) * dt_s
    yaw_sp = s.yaw_rad if target.yaw_rad is None else target.yaw_rad
    rate_cmd = min(lim.max_yaw_rate_rad_s, max(-lim.max_yaw_rate_rad_s,
                                                lim.yaw_gain_per_s * wrap_pi(yaw_sp - s.yaw_rad)))
    rate = s.yaw_rate_rad_s + (rate_cmd - s.yaw_rate_rad_s) * min(1.0, dt_s / lim.yaw_tau_s)
    rate = min(lim.max_yaw_rate_rad_s, max(-lim.max_yaw_rate_rad_s, rate))
    yaw = wrap_pi(s.yaw_rad + rate * dt_s)
    q = attitude_from_accel(a_ctrl, yaw)
    return VehicleTruth(s.t_s + dt_s, _vec(p_new), _vec(v_new), _vec(a_ctrl), yaw, rate, q, _vec(integ))


class KinematicVehicle:
    """Seeded, deterministic kinematic multicopter (see the module docstring)."""

    def __init__(self, p_ned_m: Vec3, yaw_rad: float = 0.0, *, limits: VehicleLimits | None = None,
                 wind: WindModel | None = None, position_noise_m: float = 0.0, seed: int = 0,
                 estimate_error: EstimateError | None = None) -> None:
        self.limits = limits or VehicleLimits()
        self.wind = wind or WindModel()
        self.position_noise_m = position_noise_m
        self.estimate_error = estimate_error or EstimateError()
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng([seed, 1])
        self._err_rng = np.random.default_rng([seed, 2])
        self._gust = np.zeros(3)
        ee = self.estimate_error
        self._bias_sigma = np.array([ee.horizontal_m, ee.horizontal_m, ee.vertical_m], dtype=np.float64)
        self._bias_raw = self._bias_sigma * self._err_rng.standard_normal(3)  # the process's stationary spread
        self._bias = self._bias_raw.copy()
        self._yaw_bias = math.radians(ee.yaw_deg) * float(self._err_rng.standard_normal())
        q = attitude_from_accel(np.zeros(3), yaw_rad)
        self._s = VehicleTruth(0.0, p_ned_m, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), wrap_pi(yaw_rad), 0.0, q)
        self.hold_here()

    @property
    def t_s(self) -> float:
        return self._s.t_s

    def set_target(self, target: Target) -> None:
        self.target = target

    def hold_here(self) -> None:
        """Hold the current (estimated) position and heading (what PX4's POSCTL / AUTO_LOITER do on entry)."""
        self.target = Target(_vec(np.asarray(self._s.p_ned_m) + self._bias), self.estimated_yaw_rad())

    @property
    def position_bias_m(self) -> Vec3:
        """The estimator's position error now (estimate - truth, without the white noise)."""
        return _vec(self._bias)

    @property
    def yaw_bias_rad(self) -> float:
        """The estimator's heading error (estimate - truth)."""
        return self._yaw_bias

    def estimated_yaw_rad(self) -> float:
        return wrap_pi(self._s.yaw_rad + self._yaw_bias)

    def _true_target(self) -> Target:
        """The target in the true frame: the controller drives the estimate onto the target."""
        t = self.target
        p = None if t.p_ned_m is None else _vec(np.asarray(t.p_ned_m) - self._bias)
        yaw = None if t.yaw_rad is None else wrap_pi(t.yaw_rad - self._yaw_bias)
        return Target(p, yaw, t.v_ned_mps)

    def wind_now(self) -> F64:
        return np.asarray(self.wind.mean_mps, dtype=np.float64) + self._gust

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds (split into steps of at most 10 ms)."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
        h = dt_s / n
        for _ in range(n):
            if self.wind.gust_mps > 0.0 and h > 0.0:
                tau = self.wind.gust_tau_s
                sigma = self.wind.gust_mps * np.array([1.0, 1.0, 0.3])
                kick = sigma * math.sqrt(2.0 * h / tau) * self._rng.standard_normal(3)
                self._gust += -self._gust * (h / tau) + kick
            if h > 0.0 and self._bias_sigma.any():
                tau_b = self.estimate_error.tau_s
                self._bias_raw += (-self._bias_raw * (h / tau_b) + self._bias_sigma * math.sqrt(2.0 * h / tau_b)
                                   * self._err_rng.standard_normal(3))
                lag = self.estimate_error.smoothing_s
                self._bias += (self._bias_raw - self._bias) * (min(1.0, h / lag) if lag > 0.0 else 1.0)
            self._s = step_dynamics(self._s, self._true_target(), self.limits, self.wind_now(), h)

    def truth(self) -> VehicleTruth:
        return self._s

    def true_pose(self) -> tuple[Vec3, Quat]:
        """(p_ned_m, q_ned_frd) of the real vehicle, for the synthetic camera."""
        return self._s.p_ned_m, self._s.q_ned_frd

    def estimated_attitude(self) -> Quat:
        """The published attitude: the true one turned by the heading error about the vertical."""
        if self._yaw_bias == 0.0:
            return self._s.q_ned_frd
        return quat_multiply(quat_from_euler(0.0, 0.0, self._yaw_bias), self._s.q_ned_frd)

    def estimate(self) -> tuple[Vec3, Vec3, Quat]:
        """(p_ned_m, v_ned_mps, q_ned_frd) as the autopilot publishes them: the estimator's error (the
        velocity with the rate of the smoothed bias), and position with seeded white noise."""
        p = np.asarray(self._s.p_ned_m) + self._bias
        if self.position_noise_m > 0.0:
            p = p + self._noise_rng.normal(0.0, self.position_noise_m, 3)
        v = np.asarray(self._s.v_ned_mps)
        lag = self.estimate_error.smoothing_s
        if lag > 0.0:
            v = v + (self._bias_raw - self._bias) / lag  # the estimate moves with its bias (its rate)
        return _vec(p), _vec(v), self.estimated_attitude()


# ------------------------------------------------------------------------------------------------ endpoint

@dataclass
class EndpointStats:
    setpoints: int = 0
    setpoints_ignored: int = 0
    forwarded: int = 0
    offboard_losses: int = 0


@dataclass(frozen=True)
class ModeChange:
    t_ns: int
    main_mode: int
    sub_mode: int
    reason: str


@dataclass
class _Port:
    transport: UdpTransport
    codec: Codec
    index: int


class VehicleEndpoint:
    """The vehicle's MAVLink side (async context manager). See the module docstring."""

    def __init__(self, vehicle: KinematicVehicle, urls: str | Sequence[str], *, system_id: int = 1,
                 component_id: int = 1, lockstep: bool = False, publish_hz: float = 50.0,
                 heartbeat_hz: float = 1.0, offboard_loss_s: float = 1.0, offboard_min_rate_hz: float = 2.0,
                 initial_mode: tuple[int, int] = (int(MainMode.POSCTL), 0),
                 offboard_loss_mode: tuple[int, int] = (int(MainMode.POSCTL), 0),
                 attitude_hz: float | None = None) -> None:
        """``attitude_hz``: None publishes ATTITUDE_QUATERNION with each LOCAL_POSITION_NED (the same
        time_boot_ms); a rate gives it its own schedule and timestamps, as PX4's onboard streams do (e.g.
        positions at 30 Hz, attitude at 50 Hz), so the link pairs a position with the latest attitude."""
        self.vehicle = vehicle
        self._loss_mode = (int(offboard_loss_mode[0]), int(offboard_loss_mode[1]))
        self._urls = [urls] if isinstance(urls, str) else list(urls)
        if not self._urls:
            raise ValueError("VehicleEndpoint needs at least one URL")
        self.system_id = system_id
        self.component_id = component_id
        self.lockstep = lockstep
        self._pub_ns = int(1e9 / publish_hz)
        self._att_ns = None if attitude_hz is None else int(1e9 / attitude_hz)
        self._hb_ns = int(1e9 / heartbeat_hz)
        self._loss_ns = int(offboard_loss_s * 1e9)
        self._min_rate_hz = offboard_min_rate_hz
        self._ports: list[_Port] = []
        self._t_ns = 0 if lockstep else time.monotonic_ns()
        self._t0_ns = self._t_ns
        self._next_pub_ns = self._t_ns
        self._next_att_ns = self._t_ns
        self._next_hb_ns = self._t_ns
        self._mode = initial_mode
        self._setpoint_times: deque[int] = deque(maxlen=64)
        self._last_target: Target | None = None
        self._run_task: asyncio.Task[None] | None = None
        self.stats = EndpointStats()
        self.mode_log: list[ModeChange] = [ModeChange(self._t_ns, *initial_mode, "initial")]
        self.texts_received: list[tuple[int, int, int, str]] = []  # (t_ns, src_system, src_component, text)
        self.companion_custom_mode: int | None = None  # last HEARTBEAT custom_mode from component 191
        vehicle.hold_here()

    # ---------------------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        if self._ports:
            return
        try:
            for i, url in enumerate(self._urls):
                codec = Codec(self.system_id, self.component_id)
                port = _Port(UdpTransport(url, self._receiver(i), self._new_peer_hook(i)), codec, i)
                await port.transport.open()
                self._ports.append(port)
        except Exception:
            await self.close()
            raise
        if not self.lockstep:
            self._t_ns = time.monotonic_ns()
            self._next_pub_ns = self._next_att_ns = self._next_hb_ns = self._t_ns
            self._run_task = asyncio.create_task(self._run_realtime(), name="vehicle-sim")
        self._publish_due()

    async def close(self) -> None:
        task, self._run_task = self._run_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for p in self._ports:
            p.transport.close()
        self._ports.clear()

    async def __aenter__(self) -> VehicleEndpoint:
        await self.start()
        return self

    async def __aexit__(self, et: type[BaseException] | None, e: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.close()

    def local_port(self, index: int = 0) -> int:
        return self._ports[index].transport.local_port

    def now_ns(self) -> int:
        """The endpoint's time: sim time in lock-step, ``time.monotonic_ns()`` otherwise."""
        return self._t_ns if self.lockstep else time.monotonic_ns()

    # ------------------------------------------------------------------------------------------- modes

    @property
    def mode(self) -> tuple[int, int]:
        return self._mode

    @property
    def mode_name(self) -> str:
        return mode_name(*self._mode)

    def pilot_set_mode(self, main_mode: int, sub_mode: int = 0) -> None:
        """The pilot flips the mode switch: takes effect at once, whatever the setpoint stream."""
        self._set_mode(main_mode, sub_mode, "pilot")

    def _set_mode(self, main_mode: int, sub_mode: int, reason: str) -> None:
        new = (int(main_mode), int(sub_mode))
        if new == self._mode:
            return
        self._mode = new
        self.mode_log.append(ModeChange(self._t_ns, *new, reason))
        if new[0] == MainMode.OFFBOARD and self._last_target is not None:
            self.vehicle.set_target(self._last_target)
        else:
            self.vehicle.hold_here()
        log.info("vehicle-sim: mode %s (%s)", mode_name(*new), reason)

    def stream_ok(self, now_ns: int | None = None) -> bool:
        """Setpoints stream faster than ``offboard_min_rate_hz``: > rate setpoints in the last second and the
        newest within half a second."""
        now = self._t_ns if now_ns is None else now_ns
        recent = [t for t in self._setpoint_times if now - t <= 1_000_000_000]
        return len(recent) > self._min_rate_hz and bool(recent) and now - recent[-1] <= 500_000_000

    # -------------------------------------------------------------------------------------------- time

    async def advance(self, dt_s: float) -> None:
        """Lock-step: advance sim time by ``dt_s`` (dynamics, publishing, offboard-loss), then yield once."""
        if not self.lockstep:
            raise RuntimeError("advance() is for lock-step endpoints; real-time ones run by themselves")
        self._advance(round(dt_s * 1e9))
        await asyncio.sleep(0)

    def _advance(self, dt_ns: int) -> None:
        end = self._t_ns + dt_ns
        while self._t_ns < end:
            nxt = min(end, self._next_pub_ns, self._next_hb_ns, self._t_ns + int(MAX_SUBSTEP_S * 1e9),
                      *(() if self._att_ns is None else (self._next_att_ns,)))
            if nxt <= self._t_ns:
                nxt = min(end, self._t_ns + int(MAX_SUBSTEP_S * 1e9))
            self.vehicle.step((nxt - self._t_ns) * 1e-9)
            self._t_ns = nxt
            self._check_offboard_loss()
            self._publish_due()

    async def _run_realtime(self) -> None:
        loop = asyncio.get_running_loop()
        period_s = MAX_SUBSTEP_S
        next_wake = loop.time()
        last_ns = time.monotonic_ns()
        while True:
            next_wake += period_s
            await asyncio.sleep(max(0.0, next_wake - loop.time()))
            now_ns = time.monotonic_ns()
            # after a stall of the event loop (the daemon's, which this shares in `companion sim`) the whole
            # time is flown, as PX4 keeps flying its last setpoint meanwhile: _advance splits it into
            # MAX_SUBSTEP_S steps (a 200 ms cap here hid the first second of any daemon stall)
            dt_ns = min(now_ns - last_ns, 10_000_000_000)
            last_ns = now_ns
            self._t_ns = now_ns - dt_ns
            self._advance(dt_ns)
            if loop.time() - next_wake > 1.0:
                next_wake = loop.time()

    def _check_offboard_loss(self) -> None:
        if self._mode[0] != MainMode.OFFBOARD:
            return
        last = self._setpoint_times[-1] if self._setpoint_times else -(1 << 62)
        if self._t_ns - last > self._loss_ns:
            self.stats.offboard_losses += 1
            self._set_mode(*self._loss_mode, "offboard lost")
            self._statustext(MavSeverity.WARNING, f"Failsafe: offboard lost, {mode_name(*self._loss_mode)}")

    # ---------------------------------------------------------------------------------------- publishing

    def _time_boot_ms(self) -> int:
        return (self._t_ns - self._t0_ns) // 1_000_000

    def _broadcast(self, make: Callable[[Codec], bytes]) -> None:
        for p in self._ports:
            p.transport.send(make(p.codec))

    def _publish_due(self) -> None:
        if not self._ports:
            return
        if self._t_ns >= self._next_pub_ns:
            p, v, q = self.vehicle.estimate()
            rates = (0.0, 0.0, self.vehicle.truth().yaw_rate_rad_s)
            tb = self._time_boot_ms()
            self._broadcast(lambda c: c.local_position_ned(tb, p, v))
            if self._att_ns is None:
                self._broadcast(lambda c: c.attitude_quaternion(tb, q, rates))
            self._next_pub_ns += self._pub_ns
            if self._next_pub_ns <= self._t_ns:
                self._next_pub_ns = self._t_ns + self._pub_ns
        if self._att_ns is not None and self._t_ns >= self._next_att_ns:
            truth = self.vehicle.truth()  # (estimate() would draw position noise)
            q_att, rates_att = self.vehicle.estimated_attitude(), (0.0, 0.0, truth.yaw_rate_rad_s)
            tb_att = self._time_boot_ms()
            self._broadcast(lambda c: c.attitude_quaternion(tb_att, q_att, rates_att))
            self._next_att_ns += self._att_ns
            if self._next_att_ns <= self._t_ns:
                self._next_att_ns = self._t_ns + self._att_ns
        if self._t_ns >= self._next_hb_ns:
            self._send_heartbeat()
            self._broadcast(lambda c: c.extended_sys_state(MAV_VTOL_STATE_MC, int(LandedState.IN_AIR)))
            self._next_hb_ns += self._hb_ns
            if self._next_hb_ns <= self._t_ns:
                self._next_hb_ns = self._t_ns + self._hb_ns

    def _base_mode(self) -> int:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_SAFETY_ARMED | 16  # stabilize
        if self._mode[0] == MainMode.POSCTL:
            base |= 64  # manual input
        elif self._mode[0] == MainMode.AUTO:
            base |= 4 | 8  # auto, guided (OFFBOARD sets neither in PX4)
        return base

    def _heartbeat_frame(self, codec: Codec) -> bytes:
        return codec.heartbeat(int(MavType.QUADROTOR), int(MavAutopilot.PX4), self._base_mode(),
                               encode_custom_mode(*self._mode), int(MavState.ACTIVE))

    def _send_heartbeat(self) -> None:
        self._broadcast(self._heartbeat_frame)

    def _statustext(self, severity: int, text: str) -> None:
        self._broadcast(lambda c: c.statustext(int(severity), text))

    # ----------------------------------------------------------------------------------------- receiving

    def _new_peer_hook(self, index: int) -> Callable[[Addr], None]:
        def hook(addr: Addr) -> None:
            p = self._ports[index]
            p.transport.send(self._heartbeat_frame(p.codec), addr)
        return hook

    def _receiver(self, index: int) -> Callable[[bytes, Addr], None]:
        return lambda data, addr: self._datagram(index, data, addr)

    def _datagram(self, index: int, data: bytes, addr: Addr) -> None:
        port = self._ports[index] if index < len(self._ports) else None
        if port is None:
            return
        for f in port.codec.decode(data):
            try:
                self._handle(port, f, addr)
            except Exception:
                log.exception("vehicle-sim: error handling %s", f.msg.get_type())

    def _handle(self, port: _Port, f: DecodedFrame, addr: Addr) -> None:
        msg = f.msg
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        for_us = ts is None or (ts in (0, self.system_id) and (tc is None or tc in (0, self.component_id)))
        exactly_us = ts == self.system_id and tc == self.component_id
        if len(self._ports) > 1 and not exactly_us:
            for other in self._ports:
                if other is not port:
                    other.transport.send(f.raw)
                    self.stats.forwarded += 1
        if not for_us:
            return
        mtype = msg.get_type()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif mtype == "COMMAND_LONG":
            self._on_command(port, f, addr)
        elif mtype == "HEARTBEAT" and f.src_component == MavComponent.ONBOARD_COMPUTER:
            self.companion_custom_mode = int(msg.custom_mode)
        elif mtype == "STATUSTEXT":
            text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.texts_received.append((self._t_ns, f.src_system, f.src_component, text))
            del self.texts_received[:-100]

    def _on_setpoint(self, msg: object) -> None:
        m = msg  # pymavlink message
        if getattr(m, "coordinate_frame", None) != 1:  # MAV_FRAME_LOCAL_NED only
            self.stats.setpoints_ignored += 1
            return
        mask = int(m.type_mask)  # type: ignore[attr-defined]
        vals = [float(getattr(m, k)) for k in ("x", "y", "z", "vx", "vy", "vz", "yaw")]
        if not all(math.isfinite(x) for x in vals):
            self.stats.setpoints_ignored += 1
            return
        x, y, z, vx, vy, vz, yaw = vals
        use_p = mask & 0x7 == 0
        use_v = mask & TYPE_MASK_VELOCITY_IGNORE == 0
        use_yaw = mask & TYPE_MASK_YAW_IGNORE == 0
        if not use_p and not use_v:
            self.stats.setpoints_ignored += 1
            return
        self._last_target = Target((x, y, z) if use_p else None, yaw if use_yaw else None,
                                   (vx, vy, vz) if use_v else (0.0, 0.0, 0.0))
        self._setpoint_times.append(self._t_ns if self.lockstep else time.monotonic_ns())
        self.stats.setpoints += 1
        if self._mode[0] == MainMode.OFFBOARD:
            self.vehicle.set_target(self._last_target)

    def _on_command(self, port: _Port, f: DecodedFrame, addr: Addr) -> None:
        msg = f.msg
        if msg.target_component not in (0, self.component_id):
            return
        cmd = int(msg.command)
        result = MavResult.UNSUPPORTED
        if cmd == MavCmd.DO_SET_MODE:
            result = self._on_set_mode(int(msg.param1), int(msg.param2), int(msg.param3))
        elif cmd == MavCmd.COMPONENT_ARM_DISARM:
            result = MavResult.ACCEPTED if msg.param1 == 1.0 else MavResult.DENIED  # always armed, in air
        port.transport.send(port.codec.command_ack(cmd, int(result), f.src_system, f.src_component), addr)

    def _on_set_mode(self, base_mode: int, main_mode: int, sub_mode: int) -> MavResult:
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MavResult.DENIED
        if main_mode == MainMode.OFFBOARD:
            if self._mode[0] != MainMode.OFFBOARD and not self.stream_ok():
                self._statustext(MavSeverity.WARNING, "Offboard denied: no setpoint stream")
                return MavResult.TEMPORARILY_REJECTED
            self._set_mode(main_mode, 0, "command")
            return MavResult.ACCEPTED
        if (main_mode, sub_mode) in ((MainMode.POSCTL, 0), (MainMode.AUTO, AutoSubMode.LOITER)):
            self._set_mode(main_mode, sub_mode, "command")
            return MavResult.ACCEPTED
        return MavResult.TEMPORARILY_REJECTED


def vehicle_for_run(run: Run, limits: VehicleLimits | None = None) -> KinematicVehicle:
    """A vehicle at a scenario run's start pose, with its wind, estimator error, position noise and seed."""
    return KinematicVehicle(run.start.position_ned_m, math.radians(run.start.yaw_deg), limits=limits,
                            wind=WindModel(run.wind.mean_mps, run.wind.gust_mps),
                            position_noise_m=run.position_noise_m, seed=run.seed,
                            estimate_error=run.estimate_error)

