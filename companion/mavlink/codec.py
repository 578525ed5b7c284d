"""The pymavlink adapter: the only module that imports pymavlink.

We use the generated MAVLink 2 ``common`` dialect module directly (``pymavlink.dialects.v20.common``) instead
of ``pymavlink.mavutil``: mavutil chooses its dialect and wire version from environment variables
(``MAVLINK20``, ``MAVLINK_DIALECT``) when it is imported, the generated module does not need any and we set
nothing in ``os.environ``. The dialect module is imported when the first ``Codec`` is built, so importing
``companion.mavlink`` stays cheap. (The generated module reads ``MAV_IGNORE_CRC`` once at import; we never
set it.)

Framing is ours: a UDP datagram is scanned for MAVLink 1/2 start markers and each candidate frame is handed to
pymavlink's ``decode`` (CRC, signature, payload). A frame that fails CRC, or whose message id is not in the
dialect (pymavlink cannot check those), makes us resynchronise one byte after its marker, so garbage and
truncated frames cost nothing but the bytes they occupy and cannot hide a good frame behind them; a partial
frame at the end of a datagram is dropped (UDP never splits frames across datagrams). Messages outside the
``common`` dialect are therefore dropped (counted in ``unknown_frames``).
"""

from __future__ import annotations

import hashlib
import hmac
import importlib
import logging
import time
from collections.abc import Generator
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from companion.mavlink.signing import signing_timestamp_now

__all__ = ["FAILED_BUDGET_BYTES", "MAX_FAILED_CANDIDATES", "Codec", "CodecStats", "DecodedFrame", "failed_budget",
           "iter_frame_spans"]

MSG_ID_COMMAND_LONG = 76
MSG_ID_COMMAND_INT = 75
_MARKER_V1, _MARKER_V2 = 0xFE, 0xFD
_HEADER_V1, _HEADER_V2, _CRC_LEN, _SIG_LEN = 6, 10, 2, 13

_dialect: ModuleType | None = None
log = logging.getLogger(__name__)
# Candidates that turn out not to be frames (CRC/header errors, ids outside the dialect) tried per datagram
# or stream read of n bytes before the rest is dropped: MAX_FAILED_CANDIDATES + n // FAILED_BUDGET_BYTES,
# one per smallest possible frame (12 bytes). A read that is all frames of another dialect is still decoded
# whole, and a flood of start markers costs what valid frames of its size would (a try costs about a decode),
# not one try per byte.
MAX_FAILED_CANDIDATES = 32
FAILED_BUDGET_BYTES = 12


def failed_budget(n_bytes: int) -> int:
    return MAX_FAILED_CANDIDATES + n_bytes // FAILED_BUDGET_BYTES


def dialect() -> ModuleType:
    """``pymavlink.dialects.v20.common``, imported on first use (no environment variables involved)."""
    global _dialect
    if _dialect is None:
        _dialect = importlib.import_module("pymavlink.dialects.v20.common")
    return _dialect


def msg_unknown(msg: Any) -> bool:
    return type(msg).__name__ == "MAVLink_unknown"


def iter_frame_spans(buf: bytes | bytearray, start: int = 0) -> Generator[tuple[int, int], int | None, None]:
    """Candidate (offset, length) of frames in ``buf``: every start marker whose frame fits in the buffer.

    The caller reports back by ``send``-ing how far to skip: a decoded frame's length, or 1 to resynchronise.
    Plain iteration (no ``send``) yields every marker position.
    """
    n = len(buf)
    i = start
    while i < n:
        b = buf[i]
        if b == _MARKER_V2:
            if n - i < _HEADER_V2 + _CRC_LEN:
                return
            length = _HEADER_V2 + buf[i + 1] + _CRC_LEN + (_SIG_LEN if buf[i + 2] & 0x01 else 0)
        elif b == _MARKER_V1:
            if n - i < _HEADER_V1 + _CRC_LEN:
                return
            length = _HEADER_V1 + buf[i + 1] + _CRC_LEN
        else:
            i += 1
            continue
        if i + length > n:
            i += 1  # truncated (or a stray marker byte): look for the next marker
            continue
        skip = yield i, length
        i += skip if skip else 1


@dataclass
class CodecStats:
    """Counters of what the decoder saw (mutable on purpose: it is a tally, not a result)."""

    frames: int = 0
    bad_frames: int = 0  # CRC / header / payload errors (each candidate marker that failed)
    rejected_signature: int = 0  # frames refused by the signing policy
    unknown_frames: int = 0  # message ids not in the dialect (dropped)
    garbage_bytes: int = 0


@dataclass(frozen=True)
class DecodedFrame:
    msg: Any  # a pymavlink MAVLink_message
    raw: bytes
    src_system: int
    src_component: int
    msg_id: int
    signed_ok: bool


class Codec:
    """Encodes and decodes MAVLink 2 for one local identity (system id, component id).

    With ``signing_key``, outgoing frames are signed and the message ids in ``require_signed`` (by default
    COMMAND_LONG and COMMAND_INT) are only accepted with a valid signature; everything else is accepted
    signed or not (telemetry from an autopilot that does not sign).
    """

    def __init__(self, system_id: int, component_id: int, *, signing_key: bytes | None = None,
                 signing_timestamp: int = 0, link_id: int = 0,
                 require_signed: frozenset[int] = frozenset({MSG_ID_COMMAND_LONG, MSG_ID_COMMAND_INT}),
                 signing_streams: dict[tuple[int, int, int], int] | None = None, signing_clock: bool = True,
                 ) -> None:
        """``signing_streams``: the replay table (last timestamp per (link id, system, component) of each
        signed sender), shared by the codecs of one identity's ports so that a signed frame seen on one port
        is a replay on the other too. With ``signing_clock`` our own signing timestamp follows the wall clock
        (MAVLink signing: 10 us units since 2015), so that pymavlink's one-minute window for a new stream means
        one minute; without it, it only counts frames from ``signing_timestamp`` (a test's stale sender)."""
        d = dialect()
        self._d = d
        self._mav = d.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = False
        self.system_id = system_id
        self.component_id = component_id
        self.stats = CodecStats()
        self._require_signed = require_signed
        self._signing_clock = signing_clock
        self._last_clock_warning = -1e9
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("signing key must be 32 bytes")
            s = self._mav.signing
            s.secret_key = bytes(signing_key)
            s.sign_outgoing = True
            s.link_id = link_id
            s.timestamp = signing_timestamp
            s.allow_unsigned_callback = self._allow_unsigned
            if signing_streams is not None:
                s.stream_timestamps = signing_streams

    @property
    def signing(self) -> bool:
        return self._mav.signing.secret_key is not None

    def _decode_frame(self, frame: bytearray, streams: dict[Any, int] | None) -> Any:
        """pymavlink's decode; with ``streams`` (a forged frame), its signing streams are restored after it:
        a forged telemetry frame may still pass as unsigned, but must not move the sender's stream."""
        try:
            return self._mav.decode(frame)
        finally:
            if streams is not None:
                self._mav.signing.stream_timestamps.clear()
                self._mav.signing.stream_timestamps.update(streams)

    def _forged(self, frame: bytearray) -> bool:
        """A MAVLink 2 frame that carries a signature which is not ours (only when signing is on)."""
        key = self._mav.signing.secret_key
        if key is None or len(frame) < 10 or frame[0] != 0xFD or not frame[2] & 0x01:
            return False
        expected = hashlib.sha256(bytes(key) + bytes(frame[:-6])).digest()[:6]
        return not hmac.compare_digest(expected, bytes(frame[-6:]))

    def _explain_refusal(self, frame: bytearray) -> None:
        """Log (at most every 10 s) a correctly signed frame refused as too old for a new stream: pymavlink
        accepts a new sender at most one minute behind our timestamp, so a ground station whose clock is
        behind ours has every command dropped without an ACK."""
        s = self._mav.signing
        if len(frame) < 23 or frame[0] != 0xFD or not frame[2] & 0x01 or self._forged(frame):
            return
        ts = int.from_bytes(bytes(frame[-12:-6]), "little")
        behind_s = (s.timestamp - ts) * 1e-5
        now = time.monotonic()
        if behind_s > 60.0 and now - self._last_clock_warning >= 10.0:
            self._last_clock_warning = now
            log.warning("mavlink: a signed frame from system %d was refused: its timestamp is %.0f s behind ours "
                        "(check the ground station's clock; MAVLink signing allows 60 s for a new sender)",
                        frame[5], behind_s)

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        return msg_id not in self._require_signed

    # ------------------------------------------------------------------------------------------ encoding

    def _follow_the_clock(self) -> None:
        s = self._mav.signing
        if s.secret_key is not None and self._signing_clock:
            s.timestamp = max(s.timestamp, signing_timestamp_now())

    def _pack(self, msg: Any) -> bytes:
        self._follow_the_clock()
        buf = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def heartbeat(self, mav_type: int, autopilot: int, base_mode: int, custom_mode: int,
                  system_status: int) -> bytes:
        return self._pack(self._mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode,
                                                     system_status))

    def command_long(self, target_system: int, target_component: int, command: int, confirmation: int,
                     params: tuple[float, ...]) -> bytes:
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        return self._pack(self._mav.command_long_encode(target_system, target_component, command,
                                                        confirmation & 0xFF, *p))

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> bytes:
        msg = self._mav.command_ack_encode(command, result, 0, 0, target_system, target_component)
        return self._pack(msg)

    def set_position_target_local_ned(self, time_boot_ms: int, target_system: int, target_component: int,
                                      frame: int, type_mask: int, p: tuple[float, float, float],
                                      v: tuple[float, float, float], yaw_rad: float) -> bytes:
        return self._pack(self._mav.set_position_target_local_ned_encode(
            time_boot_ms & 0xFFFFFFFF, target_system, target_component, frame, type_mask,
            p[0], p[1], p[2], v[0], v[1], v[2], 0.0, 0.0, 0.0, yaw_rad, 0.0))

    def statustext(self, severity: int, text: str) -> bytes:
        raw = text.encode("utf-8", "replace")[:50]
        return self._pack(self._mav.statustext_encode(severity, raw))

    def named_value_float(self, time_boot_ms: int, name: str, value: float) -> bytes:
        raw = name.encode("ascii", "replace")[:10]
        return self._pack(self._mav.named_value_float_encode(time_boot_ms & 0xFFFFFFFF, raw, value))

    def local_position_ned(self, time_boot_ms: int, p: tuple[float, float, float],
                           v: tuple[float, float, float]) -> bytes:
        return self._pack(self._mav.local_position_ned_encode(time_boot_ms & 0xFFFFFFFF, *p, *v))

    def attitude_quaternion(self, time_boot_ms: int, q: tuple[float, float, float, float],
                            rates: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
        return self._pack(self._mav.attitude_quaternion_encode(time_boot_ms & 0xFFFFFFFF, *q, *rates))

    def extended_sys_state(self, vtol_state: int, landed_state: int) -> bytes:
        return self._pack(self._mav.extended_sys_state_encode(vtol_state, landed_state))

    # ------------------------------------------------------------------------------------------ decoding

    def try_frame(self, frame: bytes | bytearray) -> tuple[DecodedFrame | None, bool]:
        """Decode one candidate: exactly the bytes of ``frame``, starting at its marker. Counts the outcome.

        Returns (the frame or None, whether to skip the candidate whole): True for a decoded frame and for a
        frame refused for its signature (a whole frame, as a datagram's would be); False to resynchronise one
        byte after the marker (CRC, header or payload errors, message ids not in the dialect: nothing proves
        such bytes were a frame, and a real one may start inside them).
        """
        buf = bytearray(frame)
        forged = self._forged(buf)
        if forged and len(buf) >= 10 and (buf[7] | buf[8] << 8 | buf[9] << 16) in self._require_signed:
            # refused here, before pymavlink: its check records the sender's signing timestamp before it
            # verifies the signature, so one forged frame with a future timestamp would make the real ground
            # station's signed commands look like replays
            self.stats.rejected_signature += 1
            return None, True
        streams = dict(self._mav.signing.stream_timestamps) if forged else None
        self._follow_the_clock()
        try:
            msg = self._decode_frame(buf, streams)
        except self._d.MAVError as err:
            if "signature" in str(getattr(err, "message", err)):
                self.stats.rejected_signature += 1
                self._explain_refusal(buf)
                return None, True
            self.stats.bad_frames += 1
            return None, False
        except Exception:  # pymavlink raises plain errors on some malformed payloads
            self.stats.bad_frames += 1
            return None, False
        if msg_unknown(msg):
            self.stats.unknown_frames += 1
            return None, False
        self.stats.frames += 1
        hdr = msg.get_header()
        return DecodedFrame(msg, bytes(buf), hdr.srcSystem, hdr.srcComponent, hdr.msgId,
                            bool(getattr(msg, "_signed", False))), True

    def decode(self, data: bytes | bytearray) -> list[DecodedFrame]:
        """Every valid frame in one datagram; garbage, truncated and refused frames are counted, skipped.

        At most ``failed_budget(len(data))`` candidates that are not frames are tried per datagram; the rest of
        a datagram that has more (a flood of start markers) is counted as garbage, so that garbage costs no more
        than valid traffic of the same size (a flood of either still costs what its bytes cost).
        """
        out: list[DecodedFrame] = []
        gen = iter_frame_spans(data)
        last_end = 0
        failed = 0
        budget = failed_budget(len(data))
        try:
            off, length = next(gen)
            while True:
                if off > last_end:
                    self.stats.garbage_bytes += off - last_end
                f, whole = self.try_frame(data[off:off + length])
                if f is not None:
                    out.append(f)
                elif not whole:
                    failed += 1
                    if failed > budget:
                        last_end = max(last_end, off + 1)  # this marker counted as a bad frame already
                        break
                skip = length if whole else 1
                last_end = off + skip if whole else max(last_end, off + 1)
                off, length = gen.send(skip)
        except StopIteration:
            pass
        if len(data) > last_end:
            self.stats.garbage_bytes += len(data) - last_end
        return out
