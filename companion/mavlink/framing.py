"""MAVLink frames from byte streams (TCP, serial), where one read may hold part of a frame or several."""

from __future__ import annotations

import re
from collections import OrderedDict

from companion.mavlink.codec import Codec, DecodedFrame, failed_budget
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

    It scans for start markers as ``Codec.decode`` does in a datagram and hands each candidate frame alone to
    ``Codec.try_frame`` (CRC, signature, dialect): a valid frame is skipped whole, a bad marker makes it
    resynchronise one byte on; a candidate that is not complete yet waits for the next read instead of being
    dropped. So frames split across reads at any byte are decoded once (a signed frame decoded twice would be
    refused as a replay), garbage or a stray marker cannot hide the frames after it, each marker is tried at
    most once (linear in the bytes), and the codec's counters mean what they mean for datagrams. At most
    ``failed_budget(n)`` failed candidates are tried per read of n bytes; the rest of such a read (a flood of
    start markers) is dropped as garbage.
    """

    def __init__(self, codec: Codec, max_streams: int = MAX_PEERS) -> None:
        self.codec = codec
        self._buffers: OrderedDict[Addr, bytes] = OrderedDict()  # per stream: an incomplete frame's bytes
        self._max_streams = max_streams

    def reset(self, addr: Addr) -> None:
        """Forget the partial frame of ``addr`` (a new connection starts a new stream)."""
        self._buffers.pop(addr, None)

    def pending(self, addr: Addr) -> int:
        """Bytes of ``addr`` waiting for the rest of their frame."""
        return len(self._buffers.get(addr, b""))

    def feed(self, data: bytes, addr: Addr) -> list[DecodedFrame]:
        buf = self._buffers.pop(addr, b"") + bytes(data)
        stats = self.codec.stats
        out: list[DecodedFrame] = []
        pos = 0
        failed = 0
        budget = failed_budget(len(buf))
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
            f, whole = self.codec.try_frame(buf[i:i + length])
            if f is not None:
                out.append(f)
            elif not whole:
                failed += 1
                if failed > budget:
                    stats.garbage_bytes += len(buf) - i - 1  # this marker counted as a bad frame already
                    pos = len(buf)
                    break
            pos = i + (length if whole else 1)
        if pos < len(buf):  # shorter than one frame (at most 280 bytes)
            self._buffers[addr] = buf[pos:]
            while len(self._buffers) > self._max_streams:
                self._buffers.popitem(last=False)
        return out
