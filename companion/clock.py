"""Time as an input: a ``Clock`` protocol, the monotonic system clock, and a manual clock for tests/sim."""

from __future__ import annotations

import time
from typing import Protocol

__all__ = ["Clock", "ManualClock", "MonotonicClock"]


class Clock(Protocol):
    def now_ns(self) -> int: ...


class MonotonicClock:
    def now_ns(self) -> int:
        return time.monotonic_ns()


class ManualClock:
    """A clock that moves only when told to (lock-step simulation and exact staleness tests)."""

    def __init__(self, start_ns: int = 0) -> None:
        self._t_ns = int(start_ns)

    def now_ns(self) -> int:
        return self._t_ns

    def advance_s(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"time cannot go backwards (dt_s={dt_s})")
        self._t_ns += round(dt_s * 1e9)

    def set_ns(self, t_ns: int) -> None:
        if t_ns < self._t_ns:
            raise ValueError(f"time cannot go backwards ({t_ns} < {self._t_ns})")
        self._t_ns = int(t_ns)
