"""Link fault injection: a seeded UDP proxy on loopback that sits between two MAVLink endpoints.

```
 A (udpout:127.0.0.1:<proxy.port>)  <->  FaultyUdpProxy  <->  B (udpin:127.0.0.1:<b_port>)
```

Each direction has its own ``Faults``: drop rate, fixed latency plus jitter, duplication, reordering (a packet
is held back by ``reorder_delay_s`` so that later ones overtake it) and a link cut (everything dropped while
cut). Random choices come from one ``random.Random(seed)``, so a run with the same traffic is the same run.
"""

from __future__ import annotations

import asyncio
import random
import socket
from dataclasses import dataclass, replace
from types import TracebackType

from companion.errors import LinkError

__all__ = ["FaultStats", "Faults", "FaultyUdpProxy"]

Addr = tuple[str, int]


@dataclass(frozen=True)
class Faults:
    drop_rate: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0  # uniform in [0, jitter_s), added to latency_s
    duplicate_rate: float = 0.0
    reorder_rate: float = 0.0
    reorder_delay_s: float = 0.03
    cut: bool = False

    def __post_init__(self) -> None:
        for name in ("drop_rate", "duplicate_rate", "reorder_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0")


@dataclass
class FaultStats:
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0


class _Side(asyncio.DatagramProtocol):
    def __init__(self, proxy: FaultyUdpProxy, side: str) -> None:
        self._proxy = proxy
        self._side = side

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self._proxy._received(self._side, data, addr)

    def error_received(self, exc: Exception) -> None:  # the far side is not up yet: drop
        pass


class FaultyUdpProxy:
    """Forward datagrams between a client side ("a", which sends to ``port``) and ``target`` ("b")."""

    def __init__(self, target: Addr, *, a_to_b: Faults | None = None, b_to_a: Faults | None = None,
                 seed: int = 0, listen: Addr = ("127.0.0.1", 0)) -> None:
        self.target = target
        self.faults = {"a": a_to_b or Faults(), "b": b_to_a or Faults()}
        self.stats = {"a": FaultStats(), "b": FaultStats()}
        self._rng = random.Random(seed)
        self._listen = listen
        self._a: asyncio.DatagramTransport | None = None
        self._b: asyncio.DatagramTransport | None = None
        self._a_peer: Addr | None = None
        self._timers: set[asyncio.TimerHandle] = set()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._a, _ = await loop.create_datagram_endpoint(
                lambda: _Side(self, "a"), local_addr=self._listen, family=socket.AF_INET)
            self._b, _ = await loop.create_datagram_endpoint(
                lambda: _Side(self, "b"), remote_addr=self.target, family=socket.AF_INET)
        except OSError as err:
            self.close()
            raise LinkError(f"fault proxy {self._listen} -> {self.target}: {err}") from err

    @property
    def port(self) -> int:
        if self._a is None:
            raise LinkError("fault proxy not started")
        return int(self._a.get_extra_info("sockname")[1])

    def set_faults(self, a_to_b: Faults | None = None, b_to_a: Faults | None = None) -> None:
        if a_to_b is not None:
            self.faults["a"] = a_to_b
        if b_to_a is not None:
            self.faults["b"] = b_to_a

    def cut(self, on: bool = True) -> None:
        """Cut (or restore) both directions."""
        self.faults = {k: replace(f, cut=on) for k, f in self.faults.items()}

    def _received(self, side: str, data: bytes, addr: Addr) -> None:
        if side == "a":
            self._a_peer = addr
        f = self.faults[side]
        st = self.stats[side]
        if f.cut or (f.drop_rate > 0.0 and self._rng.random() < f.drop_rate):
            st.dropped += 1
            return
        copies = 2 if f.duplicate_rate > 0.0 and self._rng.random() < f.duplicate_rate else 1
        if copies == 2:
            st.duplicated += 1
        for _ in range(copies):
            delay = f.latency_s + (self._rng.random() * f.jitter_s if f.jitter_s > 0.0 else 0.0)
            if f.reorder_rate > 0.0 and self._rng.random() < f.reorder_rate:
                delay += f.reorder_delay_s
                st.reordered += 1
            if delay <= 0.0:
                self._deliver(side, data)
            else:
                self._schedule(delay, side, data)

    def _schedule(self, delay_s: float, side: str, data: bytes) -> None:
        loop = asyncio.get_running_loop()
        handle: asyncio.TimerHandle | None = None

        def fire() -> None:
            if handle is not None:
                self._timers.discard(handle)
            self._deliver(side, data)

        handle = loop.call_later(delay_s, fire)
        self._timers.add(handle)

    def _deliver(self, side: str, data: bytes) -> None:
        if side == "a":
            if self._b is not None and not self._b.is_closing():
                self._b.sendto(data)
                self.stats["a"].forwarded += 1
        elif self._a is not None and self._a_peer is not None and not self._a.is_closing():
            self._a.sendto(data, self._a_peer)
            self.stats["b"].forwarded += 1

    def close(self) -> None:
        for h in self._timers:
            h.cancel()
        self._timers.clear()
        for t in (self._a, self._b):
            if t is not None:
                t.close()
        self._a = self._b = None

    async def __aenter__(self) -> FaultyUdpProxy:
        await self.start()
        return self

    async def __aexit__(self, et: type[BaseException] | None, e: BaseException | None,
                        tb: TracebackType | None) -> None:
        self.close()
