"""Camera fault injection for the synthetic camera: a source that stalls (delivers nothing) for a while."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator

from companion.camera.base import BaseSource
from companion.domain import CameraIntrinsics, RGBDFrame

__all__ = ["StallingSource"]


class StallingSource(BaseSource):
    """Wraps a source; after ``after_s`` of delivering frames it goes silent for ``duration_s``, as a camera
    whose USB link hangs does. The daemon's frame timeout sees it; on reconnect the stall starts over."""

    def __init__(self, inner: BaseSource, after_s: float, duration_s: float) -> None:
        super().__init__()
        self.inner = inner
        self.after_s = after_s
        self.duration_s = duration_s

    async def _open(self) -> CameraIntrinsics:
        await self.inner.open()
        return self.inner.intrinsics

    async def _close(self) -> None:
        await self.inner.close()

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        t0 = time.monotonic()
        stalled = False
        async for frame in self.inner:
            if not stalled and time.monotonic() - t0 >= self.after_s:
                stalled = True
                await asyncio.sleep(self.duration_s)
            yield frame

    def __repr__(self) -> str:
        return f"StallingSource({self.inner!r}, after_s={self.after_s}, duration_s={self.duration_s})"

