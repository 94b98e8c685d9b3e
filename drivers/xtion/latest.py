"""The hand-off from a grabber (a thread or a socket) to the event loop: the newest frame wins.

A sensor stream keeps its latest value (DESIGN.md): a frame not taken before the next one arrives
is replaced and counted as dropped, so a slow consumer sees fresh frames, never a growing queue.
`put` runs on the loop; a thread calls `put_threadsafe`, which hops into the loop with
`call_soon_threadsafe` and hands over the frame object itself (no copy).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """One slot; `await get()` returns the newest item not yet taken."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None):
        self._loop = loop or asyncio.get_running_loop()
        self._item: T | None = None
        self._ready = asyncio.Event()
        self.received = 0
        self.dropped = 0
        """Items replaced before anyone took them."""

    def put(self, item: T) -> None:
        self.received += 1
        if self._item is not None:
            self.dropped += 1
        self._item = item
        self._ready.set()

    def put_threadsafe(self, item: T) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody will take it
            self._loop.call_soon_threadsafe(self.put, item)

    def take_nowait(self) -> T | None:
        item, self._item = self._item, None
        self._ready.clear()
        return item

    async def get(self) -> T:
        while self._item is None:
            await self._ready.wait()
        item = self.take_nowait()
        assert item is not None
        return item
