"""Datagram transports for MAVLink URLs (asyncio, UDP).

URLs follow mavutil's spelling:
- ``udpin:HOST:PORT`` (also ``udp:``): bind and listen; replies go to every peer heard from (at most
  ``MAX_PEERS``, least recently heard dropped first). Port 0 picks a free port (see ``local_port``).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port, receive the replies.

Serial and TCP are not implemented here: on the companion computer run mavlink-router and give us UDP.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from companion.errors import LinkError

__all__ = ["MAX_PEERS", "LinkUrl", "UdpTransport", "parse_url"]

log = logging.getLogger(__name__)
MAX_PEERS = 8
Addr = tuple[str, int]


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # "udpin" or "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(url: str) -> LinkUrl:
    """Parse ``udpin:HOST:PORT``, ``udp:HOST:PORT`` or ``udpout:HOST:PORT``; LinkError names the URL."""
    parts = url.strip().split(":")
    if url.startswith(("/dev/", "serial:", "tcp:", "tcpin:", "COM")):
        raise LinkError(f"mavlink url {url!r}: serial and TCP links are not supported; run "
                        "mavlink-router and use udpin:HOST:PORT")
    if len(parts) != 3:
        raise LinkError(f"mavlink url {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    kind, host, port_s = parts
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout"):
        raise LinkError(f"mavlink url {url!r}: unknown scheme {parts[0]!r} (expected udpin, udp or udpout)")
    try:
        port = int(port_s)
    except ValueError as err:
        raise LinkError(f"mavlink url {url!r}: port {port_s!r} is not a number") from err
    if not (0 <= port <= 65535) or (kind == "udpout" and port == 0):
        raise LinkError(f"mavlink url {url!r}: port {port} out of range")
    if not host:
        raise LinkError(f"mavlink url {url!r}: missing host")
    return LinkUrl(kind, host, port)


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

    def __init__(self, url: str | LinkUrl, on_datagram: Callable[[bytes, Addr], None],
                 on_new_peer: Callable[[Addr], None] | None = None) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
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
