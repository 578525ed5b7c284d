"""Transports for MAVLink URLs (asyncio): UDP, TCP and serial, all with one interface.

URLs follow mavutil's / MAVProxy's spelling:

- ``udpin:HOST:PORT`` (also ``udp:``): bind and listen; replies go to every peer heard from (at most
  ``MAX_PEERS``, least recently heard dropped first). Port 0 picks a free port (see ``local_port``).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port, receive the replies.
- ``tcp:HOST:PORT``: TCP client of a MAVLink TCP server (mavlink-router's ``TcpServerPort`` 5760, PX4
  SITL). When the server is not there or goes away the transport reconnects with back-off (0.1 s doubling
  to 2 s), logging one warning per outage; meanwhile nothing is sent and the link's heartbeat timeout
  reports the autopilot lost. A connection silent for ``idle_timeout_s`` (10 s) counts as lost.
- ``tcpin:HOST:PORT``: TCP server; up to ``MAX_PEERS`` clients, replies go to every client.
- ``serial:DEVICE[:BAUD]`` or plain ``DEVICE[:BAUD]`` / ``DEVICE[,BAUD]`` with DEVICE an absolute path
  (``/dev/ttyACM0``, ``/dev/ttyTHS1:921600``): raw 8N1 without flow control, opened with the standard
  library (termios, non-blocking, ``loop.add_reader``); BAUD defaults to ``MavlinkConfig.baud``. The port is
  taken exclusively (TIOCEXCL). If the device goes away (USB autopilot rebooting) it is reopened with
  back-off like TCP.

Every transport has ``open()`` (async), ``send(data, addr=None)``, ``close()``, ``local_port`` and calls
``on_data(data, addr)`` from the event loop. UDP hands over whole datagrams. TCP and serial (``stream`` is
True) hand over whatever one read returned, so frames may be split across calls: decode those with a
``StreamDecoder``, which keeps one buffer per ``addr`` (one per TCP connection). ``on_new_peer(addr)`` is
called for each new UDP peer, each (re)established TCP connection and each (re)opened serial device, before
its first data.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import errno
import fcntl
import logging
import os
import re
import socket
import termios
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from companion.errors import LinkError
from companion.mavlink.codec import Codec, CodecStats, DecodedFrame

__all__ = ["MAX_PEERS", "Addr", "LinkUrl", "SerialTransport", "StreamDecoder", "TcpClientTransport",
           "TcpServerTransport", "Transport", "UdpTransport", "make_transport", "parse_url"]

log = logging.getLogger(__name__)
MAX_PEERS = 8
Addr = tuple[str, int]
DataCallback = Callable[[bytes, Addr], None]
PeerCallback = Callable[[Addr], None]

DEFAULT_BAUD = 921600
READ_SIZE = 65536
MAX_PENDING_WRITE_BYTES = 65536  # a peer that does not read: drop whole frames beyond this, never queue more
RECONNECT_MIN_S, RECONNECT_MAX_S = 0.1, 2.0
CONNECT_TIMEOUT_S = 3.0
IDLE_TIMEOUT_S = 10.0


# ------------------------------------------------------------------------------------------------- URLs

@dataclass(frozen=True)
class LinkUrl:
    kind: str  # "udpin", "udpout", "tcp", "tcpin" or "serial"
    host: str  # the device path for serial
    port: int  # 0 for serial
    baud: int | None = None  # serial only; None: the configured default

    @property
    def device(self) -> str:
        return self.host

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.host}" + (f":{self.baud}" if self.baud is not None else "")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


_NET_KINDS = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}


def check_baud(baud: int, where: str) -> int:
    """``termios.B<baud>`` for a supported rate; LinkError naming ``where`` otherwise."""
    speed = getattr(termios, f"B{baud}", None)
    if not isinstance(speed, int) or baud <= 0:
        raise LinkError(f"{where}: baud rate {baud} is not supported by this system's termios "
                        "(e.g. 57600, 115200, 460800, 921600)")
    return speed


def _parse_serial(url: str, spec: str) -> LinkUrl:
    device, baud_s = spec, ""
    if "," in spec:
        device, baud_s = spec.rsplit(",", 1)
    elif ":" in spec:
        head, tail = spec.rsplit(":", 1)
        if tail.isdigit():  # /dev/serial/by-path/...:1.0 names keep their colons
            device, baud_s = head, tail
    if not device.startswith("/"):
        raise LinkError(f"mavlink url {url!r}: expected a device path such as serial:/dev/ttyACM0:921600")
    baud = None
    if baud_s:
        if not baud_s.isdigit():
            raise LinkError(f"mavlink url {url!r}: baud rate {baud_s!r} is not a number")
        baud = int(baud_s)
        check_baud(baud, f"mavlink url {url!r}")
    return LinkUrl("serial", device, 0, baud)


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVLink URL (see the module docstring); LinkError names the URL."""
    url = url.strip()
    if url.startswith("/"):
        return _parse_serial(url, url)
    if url.startswith("serial:"):
        return _parse_serial(url, url[len("serial:"):])
    if re.fullmatch(r"(?i)com\d+([:,]\d+)?", url):
        raise LinkError(f"mavlink url {url!r}: Windows serial ports are not supported; use /dev/tty... paths")
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise LinkError(f"mavlink url {url!r}: expected SCHEME:HOST:PORT (udpin, udpout, tcp, tcpin) "
                        "or a serial device such as /dev/ttyACM0:921600")
    kind = _NET_KINDS.get(scheme)
    if kind is None:
        raise LinkError(f"mavlink url {url!r}: unknown scheme {scheme!r} "
                        "(expected udpin, udp, udpout, tcp, tcpin, serial or a /dev/ path)")
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkError(f"mavlink url {url!r}: expected {scheme}:HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise LinkError(f"mavlink url {url!r}: expected {scheme}:HOST:PORT (IPv6 hosts go in brackets)")
    try:
        port = int(port_s)
    except ValueError as err:
        raise LinkError(f"mavlink url {url!r}: port {port_s!r} is not a number") from err
    if not (0 <= port <= 65535) or (kind in ("udpout", "tcp") and port == 0):
        raise LinkError(f"mavlink url {url!r}: port {port} out of range")
    if not host:
        raise LinkError(f"mavlink url {url!r}: missing host")
    return LinkUrl(kind, host, port)


# -------------------------------------------------------------------------------------------- interface

class Transport(Protocol):
    """What ``MavLink`` needs of a transport (see the module docstring)."""

    url: LinkUrl
    stream: bool  # True: ``on_data`` gets arbitrary pieces of a byte stream (use a StreamDecoder)

    async def open(self) -> None: ...

    def send(self, data: bytes, addr: Addr | None = None) -> None: ...

    def close(self) -> None: ...

    @property
    def local_port(self) -> int: ...


def make_transport(url: str | LinkUrl, on_data: DataCallback, on_new_peer: PeerCallback | None = None, *,
                   baud: int = DEFAULT_BAUD) -> Transport:
    """The transport for ``url`` (not opened yet: ``await t.open()``); ``baud`` is the serial default."""
    u = parse_url(url) if isinstance(url, str) else url
    if u.kind in ("udpin", "udpout"):
        return UdpTransport(u, on_data, on_new_peer)
    if u.kind == "tcp":
        return TcpClientTransport(u, on_data, on_new_peer)
    if u.kind == "tcpin":
        return TcpServerTransport(u, on_data, on_new_peer)
    return SerialTransport(u, on_data, on_new_peer, baud=baud)


# ------------------------------------------------------------------------------------------ stream framing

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


# ------------------------------------------------------------------------------------------------- UDP

class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self._owner._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on loopback when the other side is not up yet: normal during start-up.
        self._owner.send_errors += 1
        log.debug("%s: socket error %s", self._owner.url, exc)


class UdpTransport:
    """One UDP socket; ``on_datagram(data, addr)`` is called from the event loop for each datagram."""

    stream = False

    def __init__(self, url: str | LinkUrl, on_datagram: DataCallback,
                 on_new_peer: PeerCallback | None = None) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind not in ("udpin", "udpout"):  # the gcs tool and the vehicle simulator speak UDP only
            raise LinkError(f"mavlink url {self.url}: serial and TCP links are not supported here; "
                            "use udpin:HOST:PORT or udpout:HOST:PORT")
        self._on_datagram = on_datagram
        self._on_new_peer = on_new_peer
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: OrderedDict[Addr, None] = OrderedDict()
        self.send_errors = 0
        self.datagrams_in = 0
        self.datagrams_out = 0

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        u = self.url
        try:
            if u.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self), local_addr=(u.host, u.port), family=socket.AF_INET)
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self), remote_addr=(u.host, u.port), family=socket.AF_INET)
        except OSError as err:
            raise LinkError(f"mavlink url {u}: cannot open UDP socket: {err.strerror or err}") from err
        self._transport = transport

    @property
    def local_port(self) -> int:
        if self._transport is None:
            raise LinkError(f"mavlink url {self.url}: not open")
        return int(self._transport.get_extra_info("sockname")[1])

    @property
    def peers(self) -> tuple[Addr, ...]:
        return tuple(self._peers)

    def _received(self, data: bytes, addr: Addr) -> None:
        self.datagrams_in += 1
        new_peer = False
        if self.url.kind == "udpin":
            new_peer = addr not in self._peers
            self._peers[addr] = None
            self._peers.move_to_end(addr)
            while len(self._peers) > MAX_PEERS:
                self._peers.popitem(last=False)
        self._on_datagram(data, addr)
        if new_peer and self._on_new_peer is not None:
            self._on_new_peer(addr)

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        """Send to ``addr``, or (None) to the remote (udpout) / every peer heard from (udpin)."""
        t = self._transport
        if t is None or t.is_closing():
            return
        try:
            if self.url.kind == "udpout":
                t.sendto(data)
                self.datagrams_out += 1
            elif addr is not None:
                t.sendto(data, addr)
                self.datagrams_out += 1
            else:
                for peer in self._peers:
                    t.sendto(data, peer)
                    self.datagrams_out += 1
        except OSError as err:
            self.send_errors += 1
            log.debug("%s: send failed: %s", self.url, err)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


# ------------------------------------------------------------------------------------------------- TCP

def _peer(writer: asyncio.StreamWriter, fallback: Addr) -> Addr:
    name = writer.get_extra_info("peername")
    return (str(name[0]), int(name[1])) if isinstance(name, tuple) and len(name) >= 2 else fallback


def _write(writer: asyncio.StreamWriter, data: bytes) -> bool:
    """Queue ``data`` unless the peer is not reading (write buffer over the limit); False when dropped."""
    if writer.is_closing() or writer.transport.get_write_buffer_size() > MAX_PENDING_WRITE_BYTES:
        return False
    writer.write(data)
    return True


class _Outage:
    """Logs one warning when an outage starts and one info line when it ends."""

    def __init__(self, url: LinkUrl) -> None:
        self.url = url
        self.since: float | None = None

    def lost(self, what: str) -> None:
        if self.since is None:
            self.since = asyncio.get_running_loop().time()
            log.warning("mavlink %s: %s; retrying every %.1f-%.1f s", self.url, what, RECONNECT_MIN_S,
                        RECONNECT_MAX_S)
        else:
            log.debug("mavlink %s: %s", self.url, what)

    def back(self, what: str) -> None:
        if self.since is not None:
            down_s = asyncio.get_running_loop().time() - self.since
            log.info("mavlink %s: %s after %.1f s", self.url, what, down_s)
        self.since = None


class TcpClientTransport:
    """``tcp:HOST:PORT``: one TCP connection to a server, re-established with back-off when lost."""

    stream = True

    def __init__(self, url: str | LinkUrl, on_data: DataCallback, on_new_peer: PeerCallback | None = None, *,
                 reconnect_min_s: float = RECONNECT_MIN_S, reconnect_max_s: float = RECONNECT_MAX_S,
                 idle_timeout_s: float = IDLE_TIMEOUT_S) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind != "tcp":
            raise LinkError(f"mavlink url {self.url}: not a tcp url")
        self._on_data = on_data
        self._on_new_peer = on_new_peer
        self._min_s, self._max_s = reconnect_min_s, reconnect_max_s
        self._idle_s = idle_timeout_s
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None
        self._outage = _Outage(self.url)
        self.connects = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_drops = 0  # frames not sent: not connected, or the server stopped reading

    @property
    def connected(self) -> bool:
        return self._writer is not None

    async def open(self) -> None:
        """Start connecting; returns after the first attempt, connected or not (it keeps retrying)."""
        if self._task is not None:
            return
        first = asyncio.Event()
        self._task = asyncio.create_task(self._run(first), name=f"mavlink {self.url}")
        await first.wait()

    @property
    def local_port(self) -> int:
        if self._writer is None:
            raise LinkError(f"mavlink url {self.url}: not connected")
        return int(self._writer.get_extra_info("sockname")[1])

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        if self._writer is None or not _write(self._writer, data):
            self.send_drops += 1
            return
        self.bytes_out += len(data)

    def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()  # its finally closes the socket
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    async def _run(self, first: asyncio.Event) -> None:
        u = self.url
        delay_s = self._min_s
        try:
            while True:
                try:
                    reader, writer = await asyncio.wait_for(asyncio.open_connection(u.host, u.port),
                                                            CONNECT_TIMEOUT_S)
                except (OSError, TimeoutError) as err:
                    self._outage.lost(f"cannot connect ({_reason(err)})")
                    first.set()
                    await asyncio.sleep(delay_s)
                    delay_s = min(2 * delay_s, self._max_s)
                    continue
                delay_s = self._min_s
                reason = await self._serve(reader, writer, first)
                self._outage.lost(f"connection lost ({reason})")
                await asyncio.sleep(self._min_s)
        finally:
            first.set()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                     first: asyncio.Event) -> str:
        """Read one connection until it ends; returns why it ended."""
        u = self.url
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        peer = _peer(writer, (u.host, u.port))
        self._writer = writer
        self.connects += 1
        if self._outage.since is None:
            log.info("mavlink %s: connected", u)
        self._outage.back("connected")
        first.set()
        try:
            if self._on_new_peer is not None:
                self._on_new_peer(peer)
            while True:
                try:
                    data = await asyncio.wait_for(reader.read(READ_SIZE), self._idle_s)
                except TimeoutError:
                    return f"nothing received for {self._idle_s:g} s"
                except OSError as err:
                    return _reason(err)
                if not data:
                    return "closed by the server"
                self.bytes_in += len(data)
                _deliver(self._on_data, data, peer, u)
        finally:
            if self._writer is writer:
                self._writer = None
            writer.close()


def _reason(err: BaseException) -> str:
    """A short reason: "Connection refused" rather than asyncio's "Connect call failed ('h', p)"."""
    if isinstance(err, TimeoutError):
        return f"no answer within {CONNECT_TIMEOUT_S:g} s"
    if isinstance(err, OSError) and not isinstance(err, socket.gaierror) and err.errno and err.errno > 0:
        return os.strerror(err.errno)
    return str(err) or type(err).__name__


def _deliver(on_data: DataCallback, data: bytes, addr: Addr, url: LinkUrl) -> None:
    try:
        on_data(data, addr)
    except Exception:  # a bug in a handler must not end the connection's reader
        log.exception("mavlink %s: error handling received data", url)


class TcpServerTransport:
    """``tcpin:HOST:PORT``: a TCP server; up to ``MAX_PEERS`` clients, ``send(data)`` goes to all."""

    stream = True

    def __init__(self, url: str | LinkUrl, on_data: DataCallback,
                 on_new_peer: PeerCallback | None = None) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind != "tcpin":
            raise LinkError(f"mavlink url {self.url}: not a tcpin url")
        self._on_data = on_data
        self._on_new_peer = on_new_peer
        self._server: asyncio.Server | None = None
        self._clients: dict[Addr, asyncio.StreamWriter] = {}
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_drops = 0

    @property
    def peers(self) -> tuple[Addr, ...]:
        return tuple(self._clients)

    async def open(self) -> None:
        u = self.url
        try:
            self._server = await asyncio.start_server(self._client, u.host, u.port)
        except OSError as err:
            raise LinkError(f"mavlink url {u}: cannot listen: {err.strerror or err}") from err

    @property
    def local_port(self) -> int:
        if self._server is None or not self._server.sockets:
            raise LinkError(f"mavlink url {self.url}: not open")
        return int(self._server.sockets[0].getsockname()[1])

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = _peer(writer, ("?", 0))
        if len(self._clients) >= MAX_PEERS:
            log.warning("mavlink %s: refusing client %s:%d (already %d)", self.url, *peer, MAX_PEERS)
            writer.close()
            return
        self._clients[peer] = writer
        log.info("mavlink %s: client %s:%d connected", self.url, *peer)
        try:
            if self._on_new_peer is not None:
                self._on_new_peer(peer)
            while True:
                try:
                    data = await reader.read(READ_SIZE)
                except OSError:
                    break
                if not data:
                    break
                self.bytes_in += len(data)
                _deliver(self._on_data, data, peer, self.url)
        finally:
            self._clients.pop(peer, None)
            writer.close()
            log.info("mavlink %s: client %s:%d left", self.url, *peer)

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        targets = [self._clients[addr]] if addr in self._clients else (
            list(self._clients.values()) if addr is None else [])
        for w in targets:
            if _write(w, data):
                self.bytes_out += len(data)
            else:
                self.send_drops += 1

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for w in list(self._clients.values()):
            w.close()
        self._clients.clear()


# ---------------------------------------------------------------------------------------------- serial

def open_serial(device: str, baud: int) -> int:
    """Open ``device`` raw 8N1, no flow control, non-blocking, exclusive; LinkError naming it on failure."""
    where = f"mavlink serial {device}"
    speed = check_baud(baud, where)
    try:
        fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except FileNotFoundError as err:
        raise LinkError(f"{where}: no such device (is the autopilot connected? see ls /dev/ttyACM* "
                        "/dev/ttyUSB* /dev/serial/by-id/)") from err
    except PermissionError as err:
        raise LinkError(f"{where}: permission denied; add the daemon's user to the dialout group "
                        "(sudo usermod -aG dialout USER, then log in again)") from err
    except OSError as err:
        if err.errno == errno.EBUSY:
            raise LinkError(f"{where}: device busy (another program, e.g. mavlink-router or ModemManager, "
                            "has it open)") from err
        raise LinkError(f"{where}: cannot open: {err.strerror or err}") from err
    try:
        try:
            fcntl.ioctl(fd, termios.TIOCEXCL)
            attrs = termios.tcgetattr(fd)
        except (termios.error, OSError) as err:
            raise LinkError(f"{where}: not a serial device (termios: {err})") from err
        iflag, oflag, cflag, lflag, _ispeed, _ospeed, cc = attrs
        iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                   | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY
                   | termios.INPCK)
        oflag &= ~termios.OPOST
        lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
        cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
        cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
        cc[termios.VMIN] = 1
        cc[termios.VTIME] = 0
        try:
            termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
            termios.tcflush(fd, termios.TCIOFLUSH)
        except termios.error as err:
            raise LinkError(f"{where}: cannot set {baud} baud raw mode: {err}") from err
    except BaseException:
        os.close(fd)
        raise
    return fd


class SerialTransport:
    """A serial device (see the module docstring); writes that would block are queued (bounded)."""

    stream = True

    def __init__(self, url: str | LinkUrl, on_data: DataCallback, on_new_peer: PeerCallback | None = None, *,
                 baud: int = DEFAULT_BAUD, reconnect_min_s: float = RECONNECT_MIN_S,
                 reconnect_max_s: float = RECONNECT_MAX_S) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind != "serial":
            raise LinkError(f"mavlink url {self.url}: not a serial device")
        self.baud = self.url.baud if self.url.baud is not None else baud
        self._on_data = on_data
        self._on_new_peer = on_new_peer
        self._min_s, self._max_s = reconnect_min_s, reconnect_max_s
        self._addr: Addr = (self.url.device, 0)
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending = bytearray()
        self._reopen_task: asyncio.Task[None] | None = None
        self._outage = _Outage(self.url)
        self._closed = False
        self.opens = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_drops = 0

    @property
    def connected(self) -> bool:
        return self._fd is not None

    async def open(self) -> None:
        """Open the device now; LinkError (naming the device) when it cannot be opened."""
        if self._fd is not None:
            return
        self._closed = False
        self._loop = asyncio.get_running_loop()
        self._attach(open_serial(self.url.device, self.baud))

    @property
    def local_port(self) -> int:
        raise LinkError(f"mavlink url {self.url}: a serial link has no port")

    def _attach(self, fd: int) -> None:
        assert self._loop is not None
        self._fd = fd
        self._pending.clear()
        self.opens += 1
        self._loop.add_reader(fd, self._readable)
        log.info("mavlink %s: open at %d baud", self.url, self.baud)
        if self._on_new_peer is not None:
            self._on_new_peer(self._addr)

    def _detach(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._pending.clear()
        with contextlib.suppress(OSError):
            os.close(fd)

    def _readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._lost(err.strerror or str(err))
            return
        if not data:
            self._lost("end of file (hang-up)")
            return
        self.bytes_in += len(data)
        _deliver(self._on_data, data, self._addr, self.url)

    def _lost(self, reason: str) -> None:
        self._detach()
        self._outage.lost(f"device lost ({reason})")
        if not self._closed and self._reopen_task is None and self._loop is not None:
            self._reopen_task = self._loop.create_task(self._reopen(), name=f"mavlink reopen {self.url}")

    async def _reopen(self) -> None:
        delay_s = self._min_s
        try:
            while not self._closed:
                await asyncio.sleep(delay_s)
                try:
                    fd = open_serial(self.url.device, self.baud)
                except LinkError as err:
                    self._outage.lost(str(err))
                    delay_s = min(2 * delay_s, self._max_s)
                    continue
                self._outage.back("reopened")
                self._reopen_task = None
                self._attach(fd)
                return
        finally:
            if self._reopen_task is asyncio.current_task():
                self._reopen_task = None

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        fd = self._fd
        if fd is None:
            self.send_drops += 1
            return
        if self._pending:  # keep the byte order; drop whole frames when the device does not drain
            if len(self._pending) + len(data) > MAX_PENDING_WRITE_BYTES:
                self.send_drops += 1
            else:
                self._pending += data
            return
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as err:
            self._lost(err.strerror or str(err))
            self.send_drops += 1
            return
        self.bytes_out += n
        if n < len(data):
            self._pending += data[n:]
            assert self._loop is not None
            self._loop.add_writer(fd, self._writable)

    def _writable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._lost(err.strerror or str(err))
            return
        self.bytes_out += n
        del self._pending[:n]
        if not self._pending and self._loop is not None:
            self._loop.remove_writer(fd)

    def close(self) -> None:
        self._closed = True
        task, self._reopen_task = self._reopen_task, None
        if task is not None:
            task.cancel()
        self._detach()
