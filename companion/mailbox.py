"""A one-slot, latest-wins mailbox for asyncio: the newest item replaces an unread one (counted as dropped).

Frames flow camera -> detector through one of these, so a slow detector always sees the newest frame and
stale frames are never queued.
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

__all__ = ["Mailbox"]

T = TypeVar("T")


class Mailbox(Generic[T]):
    def __init__(self) -> None:
        self._item: T | None = None
        self._has = False
        self._event = asyncio.Event()
        self._closed = False
        self.dropped = 0
        self.delivered = 0

    def put(self, item: T) -> None:
        """Never blocks: an unread item is replaced (and counted in ``dropped``)."""
        if self._closed:
            return
        if self._has:
            self.dropped += 1
        self._item = item
        self._has = True
        self._event.set()

    async def get(self) -> T:
        """Wait for the newest item. Raises ``EOFError`` once closed and empty."""
        while not self._has:
            if self._closed:
                raise EOFError("mailbox closed")
            self._event.clear()
            await self._event.wait()
        item = self._item
        self._item = None
        self._has = False
        self.delivered += 1
        return item  # type: ignore[return-value]

    def close(self) -> None:
        self._closed = True
        self._event.set()

    @property
    def closed(self) -> bool:
        return self._closed
