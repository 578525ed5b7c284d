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

URL parsing lives in ``urls``, stream framing in ``framing``, the serial transport in ``serial_port``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
from collections import OrderedDict
from collections.abc import Callable
from typing import Protocol

from companion.errors import LinkError
from companion.mavlink.framing import StreamDecoder
from companion.mavlink.urls import DEFAULT_BAUD, MAX_PEERS, Addr, LinkUrl, parse_url

__all__ = ["MAX_PEERS", "Addr", "LinkUrl", "StreamDecoder", "TcpClientTransport", "TcpServerTransport",
           "Transport", "UdpTransport", "make_transport", "parse_url"]

log = logging.getLogger(__name__)
DataCallback = Callable[[bytes, Addr], None]
PeerCallback = Callable[[Addr], None]

READ_SIZE = 65536
MAX_PENDING_WRITE_BYTES = 65536  # a peer that does not read: drop whole frames beyond this, never queue more
RECONNECT_MIN_S, RECONNECT_MAX_S = 0.1, 2.0
CONNECT_TIMEOUT_S = 3.0
IDLE_TIMEOUT_S = 10.0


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
    from companion.mavlink.serial_port import SerialTransport  # serial_port builds on this module

    return SerialTransport(u, on_data, on_new_peer, baud=baud)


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
