"""Camera fault injection for the synthetic camera: a source that stalls (delivers nothing) for a while."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable

from companion.camera.base import BaseSource, WrappedSource
from companion.domain import RGBDFrame

__all__ = ["StallingSource", "stalling_factory"]


class StallingSource(WrappedSource):
    """Wraps a source; it delivers nothing between ``stall_start`` and ``stall_end`` (monotonic seconds), as a
    camera whose USB link hangs. The window is absolute, so reconnecting does not end the stall early."""

    def __init__(self, inner: BaseSource, stall_start: float, stall_end: float) -> None:
        super().__init__(inner)
        self.stall_start = stall_start
        self.stall_end = stall_end

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        async for frame in self.inner:
            now = time.monotonic()
            if self.stall_start <= now < self.stall_end:
                await asyncio.sleep(self.stall_end - now)
                continue  # the frame that was "in the cable" is lost
            yield frame


def stalling_factory(inner: Callable[[], BaseSource], after_s: float, duration_s: float
                     ) -> Callable[[], BaseSource]:
    """A source factory whose sources stall ``after_s`` after the first one was made, for ``duration_s``."""
    t0: list[float] = []

    def make() -> BaseSource:
        if not t0:
            t0.append(time.monotonic())
        return StallingSource(inner(), t0[0] + after_s, t0[0] + after_s + duration_s)

    return make
