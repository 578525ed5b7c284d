"""MAVLink frames from byte streams (TCP, serial), where one read may hold part of a frame or several."""

from __future__ import annotations

import dataclasses
import re
from collections import OrderedDict

from companion.mavlink.codec import Codec, CodecStats, DecodedFrame
from companion.mavlink.urls import MAX_PEERS, Addr

__all__ = ["StreamDecoder"]


_MARKER = re.compile(b"[\xfd\xfe]")  # MAVLink 2 / MAVLink 1 start markers
_HEADER_V1, _HEADER_V2, _CRC_LEN, _SIG_LEN = 6, 10, 2, 13


def _frame_len(buf: bytes, i: int) -> int | None:
    """Length of the candidate frame at marker ``i``; None while its header is incomplete."""
    if buf[i] == 0xFD:
        if len(buf) - i < 3:
            return None
        return _HEADER_V2 + buf[i + 1] + _CRC_LEN + (_SIG_LEN if buf[i + 2] & 0x01 else 0)
    if len(buf) - i < 2:
        return None
    return _HEADER_V1 + buf[i + 1] + _CRC_LEN


class StreamDecoder:
    """MAVLink frames from byte streams (TCP, serial): one buffer per ``addr``, at most ``MAX_PEERS``.

    It scans for start markers as ``Codec.decode`` does in a datagram, hands each candidate frame alone to
    the codec (CRC, signature, dialect), skips a valid frame whole and resynchronises one byte after a bad
    marker; a candidate that is not complete yet waits for the next read instead of being dropped. So frames
    split across reads at any byte are decoded once, garbage or a stray marker cannot hide the frames after
    it, and the codec's counters mean what they mean for datagrams (see ``_decode_candidate``).
    """

    def __init__(self, codec: Codec, max_streams: int = MAX_PEERS) -> None:
        self.codec = codec
        # per stream: the bytes of an incomplete frame, and frames already decoded inside them (by offset)
        self._buffers: OrderedDict[Addr, tuple[bytes, dict[int, DecodedFrame]]] = OrderedDict()
        self._max_streams = max_streams

    def reset(self, addr: Addr) -> None:
        """Forget the partial frame of ``addr`` (a new connection starts a new stream)."""
        self._buffers.pop(addr, None)

    def pending(self, addr: Addr) -> int:
        """Bytes of ``addr`` waiting for the rest of their frame."""
        return len(self._buffers.get(addr, (b"", {}))[0])

    def feed(self, data: bytes, addr: Addr) -> list[DecodedFrame]:
        held, found = self._buffers.pop(addr, (b"", {}))
        buf = held + bytes(data)
        stats = self.codec.stats
        out: list[DecodedFrame] = []
        pos = 0
        while True:
            m = _MARKER.search(buf, pos)
            if m is None:
                stats.garbage_bytes += len(buf) - pos
                pos = len(buf)
                break
            i = m.start()
            stats.garbage_bytes += i - pos
            pos = i
            length = _frame_len(buf, i)
            if length is None or i + length > len(buf):
                break  # incomplete: wait for more bytes
            f = found.pop(i, None)
            if f is not None:  # decoded already, inside a candidate that failed as a whole
                stats.frames += 1
                out.append(f)
                pos = i + len(f.raw)
            else:
                pos = self._decode_candidate(buf, i, length, out, found)
        if pos < len(buf):  # shorter than one frame (at most 280 bytes)
            self._buffers[addr] = (buf[pos:], {o - pos: f for o, f in found.items() if o >= pos})
            while len(self._buffers) > self._max_streams:
                self._buffers.popitem(last=False)
        return out

    def _decode_candidate(self, buf: bytes, i: int, length: int, out: list[DecodedFrame],
                          found: dict[int, DecodedFrame]) -> int:
        """Decode the candidate at ``i``; returns where to scan next.

        When it is not a frame as a whole, ``Codec.decode`` has also scanned the rest of it. Those bytes are
        scanned again here (a frame there may run past the candidate), so the codec's counters are put back
        to what the marker alone scored, and frames it found inside are kept in ``found`` rather than decoded
        twice (a signed frame decoded twice would be refused as a replay the second time).
        """
        stats = self.codec.stats
        candidate = buf[i:i + length]
        before = dataclasses.replace(stats)
        frames = self.codec.decode(candidate)
        if len(frames) == 1 and frames[0].raw == candidate:
            out.append(frames[0])
            return i + length
        full = _minus(stats, before)
        if not frames and full == CodecStats(rejected_signature=1):
            return i + length  # a whole frame with a bad signature: skipped, as in a datagram
        at = 0
        for f in frames:
            at = candidate.index(f.raw, at)
            found[i + at] = f
            at += len(f.raw)
        if full.unknown_frames == 0:
            first_unknown = False
        elif full.bad_frames == 0:
            first_unknown = True
        else:  # both kinds: which one was the marker's? (the codec resumes one byte after it)
            _restore(stats, before)
            self.codec.decode(candidate[1:])
            first_unknown = full.unknown_frames > stats.unknown_frames - before.unknown_frames
        _restore(stats, before)
        if first_unknown:
            stats.unknown_frames += 1
        else:
            stats.bad_frames += 1
        return i + 1


def _minus(a: CodecStats, b: CodecStats) -> CodecStats:
    return CodecStats(**{f.name: getattr(a, f.name) - getattr(b, f.name) for f in dataclasses.fields(a)})


def _restore(stats: CodecStats, saved: CodecStats) -> None:
    for f in dataclasses.fields(stats):
        setattr(stats, f.name, getattr(saved, f.name))
