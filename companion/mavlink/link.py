"""``MavLink``: the companion's asyncio MAVLink 2 link to PX4 and the ground station.

One object serves the daemon:

- the *main* URL (``MavlinkConfig.url``) carries the autopilot and, through mavlink-router, the ground
  station; the optional *gcs* URL (``MavlinkConfig.gcs_url``) is a direct ground-station link that only
  carries commands, their acknowledgements and our telemetry (HEARTBEAT, STATUSTEXT, NAMED_VALUE_FLOAT).
  Autopilot messages are read from the main URL only; setpoints and mode requests go out on the main URL only.
- URLs: ``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:`` and serial devices (see ``transport``).
- received messages are decoded in the event loop's receive callback; nothing there blocks.
- time: every ``t_ns`` is the injectable ``clock()`` (default ``time.monotonic_ns``) read when the datagram
  arrived; PX4's ``time_boot_ms`` is kept as ``last_time_boot_ms`` but not used for ``VehicleState.t_ns``.
  It orders the samples: a LOCAL_POSITION_NED or ATTITUDE_QUATERNION older than the last one of its kind
  (reordered or duplicated on the way) is dropped (``stats.samples_out_of_order``); a step back of more than
  10 s is taken as an autopilot restart (``stats.autopilot_restarts``: the states from before are dropped).
  A state's attitude is the ATTITUDE_QUATERNION with the same ``time_boot_ms`` when it follows at once (as
  the simulator sends them), else the latest one received before the position. A position is only recorded
  with a real attitude: before the first ATTITUDE_QUATERNION, or when the last one is older than
  ``MAX_ATTITUDE_AGE_S`` (0.2 s, the daemon's pose-age limit; PX4's onboard link streams it at 50 Hz),
  positions are not recorded (``stats.positions_without_attitude``), so the vehicle state goes stale and
  guidance holds, instead of flying on a made-up or frozen heading and tilt.
  Deadlines (command acknowledgement timeouts, heartbeat period) run on the event loop's real time.

Commands (MAV_CMD_USER_1 addressed to our system and component): the command handler set with
``set_command_handler`` decides; the link answers COMMAND_ACK (plus STATUSTEXT with the reason when refused),
answers protocol retries and network duplicates with the same ACK without asking again, and puts accepted
commands into ``link.commands``. Arm and abort are only accepted from ``gcs_system_ids`` (DESIGN.md). With
``signing_key_file``, our frames are signed and COMMAND_LONG / COMMAND_INT without a valid signature are
dropped before they reach us.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from companion.config import MavlinkConfig
from companion.domain import ApproachState, AutopilotStatus, Setpoint, VehicleState
from companion.errors import LinkError
from companion.geometry import quat_normalize
from companion.mavlink.codec import Codec, DecodedFrame
from companion.mavlink.commands import ApproachCommand, CommandDecision, RetryCache
from companion.mavlink.history import StateHistory
from companion.mavlink.px4 import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    TYPE_MASK_POSITION_VELOCITY_YAW,
    TYPE_MASK_POSITION_YAW,
    MainMode,
    MavAutopilot,
    MavCmd,
    MavFrame,
    MavResult,
    MavSeverity,
    MavState,
    MavType,
    decode_custom_mode,
    encode_custom_mode,
    mode_name,
)
from companion.mavlink.signing import load_signing_key, signing_timestamp_now
from companion.mavlink.transport import Addr, StreamDecoder, make_transport

__all__ = ["ApproachCommand", "Clock", "CommandHandler", "CommandQueue", "LinkStats", "MavLink"]

log = logging.getLogger(__name__)

# A position is paired with the latest attitude only when that is at most this old: a state's age is its
# position's, so an older attitude would pass the daemon's 0.2 s pose-age check with a stale heading and tilt
# (up to 45 deg of yaw at 30 deg/s over the 1.5 s heartbeat timeout this used to be).
MAX_ATTITUDE_AGE_S = 0.2

# PX4's ``time_boot_ms`` of LOCAL_POSITION_NED / ATTITUDE_QUATERNION only grows. A sample at or before the
# last one (a datagram reordered or duplicated on the way) is older than what we hold and is dropped: stamped
# with its arrival time it would pass as the current pose. A step back of more than this is the autopilot
# restarting (or the 49-day wrap): the history before it is dropped and the samples are taken again.
AUTOPILOT_RESTART_BACKSTEP_MS = 10_000

Clock = Callable[[], int]
CommandHandler = Callable[[ApproachCommand], tuple[int, str | None]]


def _default_handler(cmd: ApproachCommand) -> tuple[int, str | None]:
    # Fail safe until the daemon installs its handler: abort is always fine, arming is not.
    if cmd.arm:
        return int(MavResult.TEMPORARILY_REJECTED), "companion not ready"
    return int(MavResult.ACCEPTED), None


class CommandQueue:
    """Accepted approach commands, oldest first; ``async for cmd in link.commands``.

    Bounded (``maxsize``); when full the oldest command is dropped and counted in ``dropped``.
    """

    def __init__(self, maxsize: int = 8) -> None:
        self._q: asyncio.Queue[ApproachCommand] = asyncio.Queue(maxsize)
        self.dropped = 0

    def put(self, cmd: ApproachCommand) -> None:
        if self._q.full():
            self._q.get_nowait()
            self.dropped += 1
        self._q.put_nowait(cmd)

    async def get(self) -> ApproachCommand:
        return await self._q.get()

    def get_nowait(self) -> ApproachCommand | None:
        try:
            return self._q.get_nowait()
        except asyncio.QueueEmpty:
            return None

    def qsize(self) -> int:
        return self._q.qsize()

    def __aiter__(self) -> CommandQueue:
        return self

    async def __anext__(self) -> ApproachCommand:
        return await self._q.get()


@dataclass
class LinkStats:
    """Tallies for logs and tests (mutable on purpose)."""

    setpoints_sent: int = 0
    heartbeats_sent: int = 0
    autopilot_heartbeats: int = 0
    commands_received: int = 0
    command_repeats: int = 0
    commands_ignored: int = 0
    positions_without_attitude: int = 0  # LOCAL_POSITION_NED not recorded: no fresh ATTITUDE_QUATERNION
    samples_out_of_order: int = 0  # LOCAL_POSITION_NED / ATTITUDE_QUATERNION older than the last (dropped)
    autopilot_restarts: int = 0  # time_boot_ms stepped back by more than AUTOPILOT_RESTART_BACKSTEP_MS


class _Port:
    """One transport with its codec; ``role`` is "main" or "gcs"."""

    def __init__(self, role: str, url: str, codec: Codec, link: MavLink) -> None:
        self.role = role
        self.codec = codec
        self.transport = make_transport(url, self._datagram, self._new_peer, baud=link.config.baud)
        # TCP and serial deliver pieces of a byte stream: reassemble frames split across reads
        self._stream = StreamDecoder(codec) if self.transport.stream else None
        self._link = link

    def _new_peer(self, addr: Addr) -> None:
        if self._stream is not None:
            self._stream.reset(addr)  # a new connection: drop a partial frame left by the old one
        # Introduce ourselves at once rather than at the next 1 Hz heartbeat.
        self.transport.send(self._link._heartbeat_frame(self.codec), addr)

    def _datagram(self, data: bytes, addr: Addr) -> None:
        now_ns = self._link._clock()
        frames = self._stream.feed(data, addr) if self._stream is not None else self.codec.decode(data)
        for frame in frames:
            try:
                self._link._handle(self, frame, addr, now_ns)
            except Exception:  # a bad field must never take the link down
                log.exception("mavlink: error handling %s from %d/%d", frame.msg.get_type(),
                              frame.src_system, frame.src_component)


class MavLink:
    """The companion's MAVLink link (async context manager). See the module docstring."""

    def __init__(self, config: MavlinkConfig | None = None, *, url: str | None = None,
                 gcs_url: str | None = None, clock: Clock = time.monotonic_ns, history_len: int = 100,
                 heartbeat_period_s: float = 1.0, command_queue_size: int = 8) -> None:
        cfg = config or MavlinkConfig()
        self.config = cfg
        self._clock = clock
        self._t0_ns = clock()
        self._heartbeat_period_s = heartbeat_period_s
        self._main_url = url or cfg.url
        self._gcs_url = gcs_url if gcs_url is not None else cfg.gcs_url
        self._key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        self._ports: list[_Port] = []
        self._approach_state = ApproachState.IDLE
        self._history = StateHistory(history_len)
        self._q_ned_frd: tuple[float, float, float, float] | None = None  # None until the first attitude
        self._q_t_ns = 0  # when it arrived
        self._pending: VehicleState | None = None  # the last position waiting for its attitude (same time_boot_ms)
        self._hb: tuple[int, int, int, bool] | None = None  # (t_ns, base_mode, custom_mode, armed)
        self._landed_state = 0
        self.last_time_boot_ms: int | None = None
        self._lpn_time_boot_ms = -1
        self._att_time_boot_ms = -1
        self._history_len = history_len
        self._handler: CommandHandler = _default_handler
        self._retries = RetryCache()
        self._ack_waiters: dict[int, list[asyncio.Future[int | None]]] = {}
        self._hb_task: asyncio.Task[None] | None = None
        self.commands = CommandQueue(command_queue_size)
        self.stats = LinkStats()
        self.autopilot_texts: list[tuple[int, int, str]] = []  # (t_ns, severity, text), last 50

    @classmethod
    def from_url(cls, url: str, **kwargs: Any) -> MavLink:
        return cls(MavlinkConfig(url=url), **kwargs)

    # ---------------------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        if self._ports:
            return
        urls = [("main", self._main_url)] + ([("gcs", self._gcs_url)] if self._gcs_url else [])
        replay_table: dict[tuple[int, int, int], int] = {}  # one for both ports: a replay on the other is one too
        try:
            for link_id, (role, url) in enumerate(urls):
                codec = Codec(self.config.system_id, self.config.component_id, signing_key=self._key,
                              signing_timestamp=signing_timestamp_now(), link_id=link_id,
                              signing_streams=replay_table)
                port = _Port(role, url, codec, self)
                await port.transport.open()
                self._ports.append(port)
        except LinkError:
            self._close_ports()
            raise
        log.info("mavlink: %s as %d/%d%s", ", ".join(f"{r} {u}" for r, u in urls), self.config.system_id,
                 self.config.component_id, " (signing on)" if self._key else "")
        self._hb_task = asyncio.create_task(self._heartbeat_loop(), name="mavlink-heartbeat")

    async def close(self) -> None:
        task, self._hb_task = self._hb_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for futs in self._ack_waiters.values():
            for fut in futs:
                if not fut.done():
                    fut.set_result(None)  # waiting callers see "no answer"
        self._ack_waiters.clear()
        self._close_ports()

    def _close_ports(self) -> None:
        for p in self._ports:
            p.transport.close()
        self._ports.clear()

    async def __aenter__(self) -> MavLink:
        await self.start()
        return self

    async def __aexit__(self, et: type[BaseException] | None, e: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.close()

    def local_port(self, role: str = "main") -> int:
        """The local port of the main or gcs transport (udpin/tcpin with port 0); LinkError for serial."""
        for p in self._ports:
            if p.role == role:
                return p.transport.local_port
        raise LinkError(f"mavlink: no open {role} link")

    @property
    def decode_stats(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self._ports:
            for k, v in vars(p.codec.stats).items():
                out[k] = out.get(k, 0) + v
        return out

    # ------------------------------------------------------------------------------------------ reading

    def autopilot_status(self, now_ns: int | None = None) -> AutopilotStatus | None:
        """What the autopilot last said; None before its first heartbeat. ``connected`` goes False once no
        heartbeat arrived for ``heartbeat_timeout_s`` (at ``now_ns``, default the clock)."""
        if self._hb is None:
            return None
        now = self._clock() if now_ns is None else now_ns
        t_ns, _base, custom, armed = self._hb
        main, sub = decode_custom_mode(custom)
        connected = (now - t_ns) <= self.config.heartbeat_timeout_s * 1e9
        return AutopilotStatus(t_ns, armed, main, sub, mode_name(main, sub), self._landed_state, connected)

    def vehicle_state_latest(self) -> VehicleState | None:
        return self._history.latest()

    def vehicle_state_at(self, t_ns: int, max_age_s: float | None = None) -> VehicleState | None:
        """Interpolated state at ``t_ns`` (see ``StateHistory.at``: newest state if later, None if older).
        With ``max_age_s``: None also when ``t_ns`` is more than that after the newest state, or falls in a
        gap between two states longer than that."""
        return self._history.at(t_ns, None if max_age_s is None else round(max_age_s * 1e9))

    # ------------------------------------------------------------------------------------------ writing

    def set_approach_state(self, state: ApproachState) -> None:
        """Our HEARTBEAT's custom_mode from now on (sent at once when it changes)."""
        changed = state != self._approach_state
        self._approach_state = ApproachState(state)
        if changed and self._ports:
            self._send_heartbeat()

    def set_command_handler(self, fn: CommandHandler) -> None:
        """``fn(cmd) -> (MAV_RESULT, reason or None)``; called in the event loop, must not block."""
        self._handler = fn

    def _time_boot_ms(self) -> int:
        return max(0, (self._clock() - self._t0_ns) // 1_000_000)

    def _send(self, data_fn: Callable[[Codec], bytes], roles: tuple[str, ...] = ("main", "gcs"),
              addr: Addr | None = None) -> None:
        for p in self._ports:
            if p.role in roles:
                p.transport.send(data_fn(p.codec), addr)

    def _main(self) -> _Port:
        if not self._ports:
            raise LinkError("mavlink: link not started")
        return self._ports[0]

    async def send_setpoint(self, sp: Setpoint) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED: position + yaw (+ velocity feed-forward)."""
        values = (*sp.p_ned_m, sp.yaw_rad, *(sp.v_ned_mps or ()))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"setpoint has non-finite values: {sp}")
        v = sp.v_ned_mps if sp.v_ned_mps is not None else (0.0, 0.0, 0.0)
        mask = TYPE_MASK_POSITION_VELOCITY_YAW if sp.v_ned_mps is not None else TYPE_MASK_POSITION_YAW
        c = self.config
        data = self._main().codec.set_position_target_local_ned(
            self._time_boot_ms(), c.autopilot_system_id, c.autopilot_component_id, int(MavFrame.LOCAL_NED),
            mask, sp.p_ned_m, v, sp.yaw_rad)
        self._main().transport.send(data)
        self.stats.setpoints_sent += 1

    async def send_statustext(self, text: str, severity: int = MavSeverity.INFO) -> None:
        """STATUSTEXT on every link (truncated to 50 bytes)."""
        self._send(lambda c: c.statustext(int(severity), text))

    async def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT on every link (name truncated to 10 characters)."""
        t = self._time_boot_ms()
        self._send(lambda c: c.named_value_float(t, name, float(value)))

    async def request_offboard(self, timeout_s: float = 1.0) -> bool:
        """Ask PX4 for OFFBOARD; True when it acknowledges ACCEPTED. Stream setpoints first (> 2 Hz).
        (``request_mode_result(MainMode.OFFBOARD)`` tells a refusal from silence.)"""
        return await self.request_mode(int(MainMode.OFFBOARD), 0, timeout_s)

    async def request_mode(self, main_mode: int, sub_mode: int = 0, timeout_s: float = 1.0,
                           resend_s: float = 0.05) -> bool:
        """``request_mode_result`` reduced to: True only for MAV_RESULT_ACCEPTED (False: refused or silent)."""
        return await self.request_mode_result(main_mode, sub_mode, timeout_s, resend_s) == MavResult.ACCEPTED

    async def request_mode_result(self, main_mode: int, sub_mode: int = 0, timeout_s: float = 1.0,
                                  resend_s: float = 0.05) -> int | None:
        """MAV_CMD_DO_SET_MODE(param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 = sub).

        Without an ACK it is resent (incremented confirmation) only on evidence that it did not take effect and
        that nobody else changed the mode: a heartbeat newer than the last send that still shows the mode and
        arming at the request (or OFFBOARD while armed: only our own request puts PX4 there). Checked every
        ``resend_s``, so a resend follows such a heartbeat within ``resend_s``; at 1 Hz heartbeats that is at
        most one resend a second. Any other heartbeat (the mode asked for, or a pilot's switch) ends the
        resending for good: a resend must never undo a pilot's switch, and PX4's state is unknown between
        heartbeats (an earlier send may have switched it, a pilot may have switched since). OFFBOARD is never
        resent: a lost request ends the approach (guidance's ``offboard_accept_timeout_s``), which is safe,
        while a resend that lands after a pilot's switch (their heartbeat not yet here) would undo it.
        Returns the final MAV_RESULT (IN_PROGRESS keeps waiting), or None when no ACK came.
        """
        hb0 = self._hb
        target = encode_custom_mode(main_mode, sub_mode)
        latest_send_hb = [hb0]  # the heartbeat that was the newest when we last sent
        stopped = [main_mode == MainMode.OFFBOARD]

        def resend_ok() -> bool:
            hb = self._hb
            if stopped[0] or hb is None or hb is latest_send_hb[0]:
                return False  # no heartbeat since the last send: what PX4 did with it is not known yet
            ours = decode_custom_mode(hb[2])[0] == MainMode.OFFBOARD and bool(hb[3])
            unchanged = hb0 is not None and hb[2] == hb0[2] and hb[3] == hb0[3]
            if hb[2] == target or not (ours or unchanged):
                stopped[0] = True  # taken effect, or someone else changed the mode or arming: never again
                return False
            latest_send_hb[0] = hb
            return True

        result = await self._command_autopilot(int(MavCmd.DO_SET_MODE),
                                               (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main_mode),
                                                float(sub_mode)), timeout_s, resend_s, resend_ok)
        name = mode_name(main_mode, sub_mode)
        if result is None:
            log.warning("mavlink: no COMMAND_ACK for mode %s within %.1f s", name, timeout_s)
        elif result != MavResult.ACCEPTED:
            log.warning("mavlink: autopilot refused mode %s: %s", name, _result_name(result))
        return result

    async def _command_autopilot(self, command: int, params: tuple[float, ...], timeout_s: float,
                                 resend_s: float, resend_ok: Callable[[], bool] = lambda: True) -> int | None:
        main = self._main()
        c = self.config
        fut: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        self._ack_waiters.setdefault(command, []).append(fut)  # concurrent callers all get the next ACK
        confirmation = 0
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s

        def send() -> None:
            main.transport.send(main.codec.command_long(c.autopilot_system_id, c.autopilot_component_id,
                                                        command, confirmation, params))

        try:
            send()
            while True:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    return None
                try:
                    return await asyncio.wait_for(asyncio.shield(fut), min(resend_s, remaining))
                except TimeoutError:
                    if fut.done():
                        return fut.result()
                    if loop.time() >= deadline:
                        return None
                    if resend_ok():  # else keep waiting for the ACK of what was sent, but send no more
                        confirmation += 1
                        send()
        finally:
            waiters = self._ack_waiters.get(command, [])
            if fut in waiters:
                waiters.remove(fut)
            if not waiters:
                self._ack_waiters.pop(command, None)

    # ---------------------------------------------------------------------------------------- heartbeat

    def _heartbeat_frame(self, codec: Codec) -> bytes:
        state = self._approach_state
        status = MavState.STANDBY if state == ApproachState.IDLE else MavState.ACTIVE
        return codec.heartbeat(int(MavType.ONBOARD_CONTROLLER), int(MavAutopilot.INVALID),
                               MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(state), int(status))

    def _send_heartbeat(self) -> None:
        self._send(self._heartbeat_frame)
        self.stats.heartbeats_sent += 1

    async def _heartbeat_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            self._send_heartbeat()
            next_t += self._heartbeat_period_s
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    # ---------------------------------------------------------------------------------------- receiving

    def _handle(self, port: _Port, f: DecodedFrame, addr: Addr, now_ns: int) -> None:
        c = self.config
        msg = f.msg
        mtype = msg.get_type()
        from_autopilot = (port.role == "main" and f.src_system == c.autopilot_system_id
                          and (c.autopilot_component_id == 0 or f.src_component == c.autopilot_component_id))
        if mtype == "COMMAND_LONG":
            self._on_command(port, f, addr, now_ns)
        elif not from_autopilot:
            return
        elif mtype == "HEARTBEAT":
            if msg.autopilot == MavAutopilot.INVALID:
                return
            armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            self._hb = (now_ns, int(msg.base_mode), int(msg.custom_mode), armed)
            self.stats.autopilot_heartbeats += 1
        elif mtype == "LOCAL_POSITION_NED":
            tb = int(msg.time_boot_ms)
            if not self._in_order(tb, self._lpn_time_boot_ms, strictly=True):
                return
            self.last_time_boot_ms = self._lpn_time_boot_ms = tb
            p = (float(msg.x), float(msg.y), float(msg.z))
            v = (float(msg.vx), float(msg.vy), float(msg.vz))
            q = self._q_ned_frd
            if q is None or now_ns - self._q_t_ns > MAX_ATTITUDE_AGE_S * 1e9:
                # no attitude, or a stale one: keep the position until its own attitude arrives
                self._pending = VehicleState(now_ns, p, v)
                self.stats.positions_without_attitude += 1
                if self.stats.positions_without_attitude == 1:
                    log.warning("mavlink: LOCAL_POSITION_NED without a fresh ATTITUDE_QUATERNION: "
                                "positions are not used until the attitude streams")
                return
            self._pending = None
            self._history.append(VehicleState(now_ns, p, v, q))
        elif mtype == "ATTITUDE_QUATERNION":
            tb = int(msg.time_boot_ms)
            if not self._in_order(tb, self._att_time_boot_ms, strictly=False):
                return
            try:
                q_new = quat_normalize((msg.q1, msg.q2, msg.q3, msg.q4))
            except ValueError:
                return
            self._q_ned_frd, self._att_time_boot_ms = q_new, tb
            self._q_t_ns = now_ns
            same_sample = tb == self._lpn_time_boot_ms
            pending, self._pending = self._pending, None
            if pending is not None:
                if same_sample:  # the position that waited for this attitude
                    self._history.append(dataclasses.replace(pending, q_ned_frd=self._q_ned_frd))
                return
            last = self._history.latest()
            if last is not None and same_sample:
                # the attitude sampled with the position just received (same autopilot timestamp)
                self._history.replace_latest(dataclasses.replace(last, q_ned_frd=self._q_ned_frd))
        elif mtype == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif mtype == "COMMAND_ACK":
            if msg.target_system not in (0, c.system_id):
                return
            if msg.target_component not in (0, c.component_id):
                return
            if msg.result == MavResult.IN_PROGRESS:
                return
            for fut in self._ack_waiters.get(int(msg.command), []):
                if not fut.done():
                    fut.set_result(int(msg.result))
        elif mtype == "STATUSTEXT":
            text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.autopilot_texts.append((now_ns, int(msg.severity), text))
            del self.autopilot_texts[:-50]
            log.info("autopilot: %s", text)

    def _in_order(self, tb_ms: int, last_ms: int, *, strictly: bool) -> bool:
        """Whether an autopilot sample stamped ``tb_ms`` is newer than the last one of its kind (``last_ms``,
        -1: none yet); equal counts as newer unless ``strictly``. A large step back is an autopilot restart:
        everything held from before it is dropped and the sample is taken."""
        if last_ms < 0 or tb_ms > last_ms or (tb_ms == last_ms and not strictly):
            return True
        if last_ms - tb_ms > AUTOPILOT_RESTART_BACKSTEP_MS:
            self.stats.autopilot_restarts += 1
            log.warning("mavlink: autopilot time_boot_ms went back from %d to %d ms: autopilot restarted? "
                        "the vehicle states from before are dropped", last_ms, tb_ms)
            self._history = StateHistory(self._history_len)
            self._pending = None
            self._q_ned_frd, self._q_t_ns = None, 0
            self._lpn_time_boot_ms = self._att_time_boot_ms = -1
            return True
        self.stats.samples_out_of_order += 1
        if self.stats.samples_out_of_order == 1:
            log.warning("mavlink: an autopilot sample older than the last one (time_boot_ms %d after %d) was "
                        "dropped: datagrams reordered or duplicated on the way", tb_ms, last_ms)
        return False

    def _on_command(self, port: _Port, f: DecodedFrame, addr: Addr, now_ns: int) -> None:
        c = self.config
        msg = f.msg
        if msg.target_system not in (0, c.system_id) or msg.target_component != c.component_id:
            self.stats.commands_ignored += 1
            return
        self.stats.commands_received += 1
        command = int(msg.command)
        params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                  float(msg.param5), float(msg.param6), float(msg.param7))
        key = (f.src_system, f.src_component, command)
        # An abort is never answered from the retry cache: acting on one again only stops the approach, while
        # a cached answer could refuse it (an arm between an abort and its repeat makes the repeat
        # "superseded") or repeat an old answer given before another station armed. Retries and network
        # duplicates of an abort reach the handler again; the daemon's abort is idempotent.
        is_abort = command == MavCmd.USER_1 and params[0] == 0.0
        cached = None if is_abort else self._retries.lookup(key, params, int(msg.confirmation), now_ns)
        if cached is not None:
            self.stats.command_repeats += 1
            self._ack(port, addr, command, cached, f)
            return
        decision = self._decide(command, params, f, now_ns)
        self._retries.remember(key, params, int(msg.confirmation), now_ns, decision)
        self._ack(port, addr, command, decision, f)
        if decision.reason and decision.result != MavResult.ACCEPTED:
            text = f"{'arm' if params[0] >= 0.5 else 'abort'} refused: {decision.reason}"
            port.transport.send(port.codec.statustext(int(MavSeverity.WARNING), text))

    def _decide(self, command: int, params: tuple[float, ...], f: DecodedFrame,
                now_ns: int) -> CommandDecision:
        if command != MavCmd.USER_1:
            return CommandDecision(int(MavResult.UNSUPPORTED))
        p1 = params[0]
        if p1 not in (0.0, 1.0):
            return CommandDecision(int(MavResult.DENIED), f"param1 must be 1 (arm) or 0 (abort), got {p1:g}")
        arm = p1 == 1.0
        if f.src_system not in self.config.gcs_system_ids:  # DESIGN.md: only the configured ground stations
            return CommandDecision(int(MavResult.DENIED), f"system {f.src_system} may not {'arm' if arm else 'abort'}")
        cmd = ApproachCommand(arm, f.src_system, f.src_component, now_ns, f.signed_ok)
        try:
            result, reason = self._handler(cmd)
        except Exception as err:
            log.exception("mavlink: command handler failed")
            return CommandDecision(int(MavResult.FAILED), f"internal error: {type(err).__name__}")
        if result == MavResult.ACCEPTED:
            self.commands.put(cmd)
        log.info("mavlink: %s from %d/%d: %s%s", "arm" if arm else "abort", f.src_system, f.src_component,
                 _result_name(result), f" ({reason})" if reason else "")
        return CommandDecision(int(result), reason)

    def _ack(self, port: _Port, addr: Addr, command: int, d: CommandDecision, f: DecodedFrame) -> None:
        port.transport.send(port.codec.command_ack(command, d.result, f.src_system, f.src_component), addr)


def _result_name(result: int) -> str:
    try:
        return MavResult(result).name
    except ValueError:
        return str(result)
