"""A minimal ground-station client: arm / abort the approach and watch the companion's state.

It speaks the MAVLink command protocol: COMMAND_LONG MAV_CMD_USER_1 (param1 = 1 arm, 0 abort) to component
191, resent with ``confirmation`` incremented when no COMMAND_ACK arrives within the per-attempt timeout.
It sends its own HEARTBEAT (MAV_TYPE_GCS) at 1 Hz so that a ``udpin`` peer learns where to answer.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass
from types import TracebackType

from companion.domain import ApproachState
from companion.errors import LinkError
from companion.mavlink.codec import Codec, DecodedFrame
from companion.mavlink.px4 import MavAutopilot, MavCmd, MavComponent, MavState, MavType
from companion.mavlink.signing import signing_timestamp_now
from companion.mavlink.transport import Addr, UdpTransport

__all__ = ["CommandOutcome", "CompanionSeen", "GcsClient"]


@dataclass(frozen=True)
class CommandOutcome:
    result: int | None  # MAV_RESULT, None when nothing answered
    attempts: int
    elapsed_s: float
    reason: str | None = None  # STATUSTEXT the companion sent with a refusal


@dataclass(frozen=True)
class CompanionSeen:
    t_ns: int
    state: ApproachState | None  # None when custom_mode is not a known approach state
    custom_mode: int
    system_status: int


def _check_id(what: str, value: int) -> None:
    """A MAVLink system or component id of ours or of the peer we address: one byte, and not 0 (broadcast)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise LinkError(f"{what} {value!r}: expected 1..255 (a MAVLink id is one byte; 0 is broadcast)")


def _check_seconds(what: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise LinkError(f"{what} {value!r}: expected a finite number of seconds > 0")


class GcsClient:
    """Ground-station side of the approach protocol (async context manager)."""

    def __init__(self, url: str, *, system_id: int = 255,
                 component_id: int = int(MavComponent.MISSIONPLANNER), signing_key: bytes | None = None,
                 companion_component: int = int(MavComponent.ONBOARD_COMPUTER),
                 heartbeat_period_s: float = 1.0) -> None:
        _check_id("system id", system_id)
        _check_id("component id", component_id)
        _check_id("companion component id", companion_component)
        _check_seconds("heartbeat period", heartbeat_period_s)
        self._codec = Codec(system_id, component_id, signing_key=signing_key,
                            signing_timestamp=signing_timestamp_now() if signing_key else 0)
        self._transport = UdpTransport(url, self._datagram)
        self._companion_component = companion_component
        self._hb_period_s = heartbeat_period_s
        self._hb_task: asyncio.Task[None] | None = None
        self._acks: asyncio.Queue[tuple[int, int, int]] = asyncio.Queue()  # (src_system, command, result)
        self.companion: CompanionSeen | None = None
        self.companion_event = asyncio.Event()
        self.texts: list[tuple[int, int, str]] = []  # (t_ns, severity, text) from the companion
        self.system_id = system_id

    async def start(self) -> None:
        await self._transport.open()
        self._hb_task = asyncio.create_task(self._heartbeat_loop(), name="gcs-heartbeat")

    async def close(self) -> None:
        task, self._hb_task = self._hb_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._transport.close()

    async def __aenter__(self) -> GcsClient:
        await self.start()
        return self

    async def __aexit__(self, et: type[BaseException] | None, e: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.close()

    async def _heartbeat_loop(self) -> None:
        while True:
            self._transport.send(self._codec.heartbeat(int(MavType.GCS), int(MavAutopilot.INVALID), 0, 0,
                                                       int(MavState.ACTIVE)))
            await asyncio.sleep(self._hb_period_s)

    def _datagram(self, data: bytes, addr: Addr) -> None:
        for f in self._codec.decode(data):
            self._handle(f)

    def _handle(self, f: DecodedFrame) -> None:
        msg = f.msg
        mtype = msg.get_type()
        if f.src_component != self._companion_component:
            return
        now = time.monotonic_ns()
        if mtype == "HEARTBEAT":
            cm = int(msg.custom_mode)
            try:
                state: ApproachState | None = ApproachState(cm)
            except ValueError:
                state = None
            self.companion = CompanionSeen(now, state, cm, int(msg.system_status))
            self.companion_event.set()
        elif mtype == "COMMAND_ACK":
            if msg.target_system in (0, self.system_id):
                self._acks.put_nowait((f.src_system, int(msg.command), int(msg.result)))
        elif mtype == "STATUSTEXT":
            text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.texts.append((now, int(msg.severity), text))

    async def send_approach(self, arm: bool, *, target_system: int = 1, timeout_s: float = 1.0,
                            retries: int = 3) -> CommandOutcome:
        """Arm (True) or abort (False); ``retries`` resends after the first attempt, ``timeout_s`` each."""
        _check_id("target system id", target_system)
        _check_seconds("timeout", timeout_s)
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise LinkError(f"retries {retries!r}: expected a whole number >= 0")
        t0 = time.monotonic()
        n_texts = len(self.texts)
        while not self._acks.empty():
            self._acks.get_nowait()
        for attempt in range(retries + 1):
            frame = self._codec.command_long(target_system, self._companion_component, int(MavCmd.USER_1),
                                             attempt, (1.0 if arm else 0.0,))
            self._transport.send(frame)
            deadline = time.monotonic() + timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                try:
                    src, command, result = await asyncio.wait_for(self._acks.get(), remaining)
                except TimeoutError:
                    break
                if src == target_system and command == MavCmd.USER_1:
                    await asyncio.sleep(0.05)  # the STATUSTEXT with the reason follows the ACK
                    texts = [t for _, _, t in self.texts[n_texts:] if "refused" in t]
                    return CommandOutcome(result, attempt + 1, time.monotonic() - t0,
                                          texts[-1] if texts else None)
        return CommandOutcome(None, retries + 1, time.monotonic() - t0)

    async def wait_companion(self, timeout_s: float) -> CompanionSeen | None:
        """The next companion heartbeat (or the one already seen), None after ``timeout_s``."""
        if self.companion is not None:
            return self.companion
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.companion_event.wait(), timeout_s)
        return self.companion
