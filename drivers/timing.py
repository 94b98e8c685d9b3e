"""The clock the drivers are given, and waiting on it with a timeout.

Only companiond reads time (companiond/clock.py has SystemClock and FakeClock); drivers receive a
Clock so that their timeouts run on the same, injectable time line and can be tested with a fake one.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import Protocol, TypeVar

T = TypeVar("T")


class Clock(Protocol):
    """Monotonic time and sleeping on it."""

    def monotonic_s(self) -> float:
        """Seconds on a monotonic clock with an arbitrary origin."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Suspend the calling task for `seconds` of this clock's time."""
        ...


async def within(clock: Clock, awaitable: Awaitable[T], timeout_s: float) -> T:
    """`awaitable`'s result if it completes within `timeout_s` of `clock`'s time, else TimeoutError.

    Unlike asyncio.wait_for, a timeout does not cancel a future passed in (the caller may wait on it
    again, as a request waits for a late answer across retries); a coroutine passed in is cancelled.
    """
    owned = not isinstance(awaitable, asyncio.Future)
    target = asyncio.ensure_future(awaitable)
    timer = asyncio.ensure_future(clock.sleep(timeout_s))
    try:
        await asyncio.wait((target, timer), return_when=asyncio.FIRST_COMPLETED)
    except BaseException:
        if owned:
            target.cancel()
        raise
    finally:
        timer.cancel()
    if target.done():
        return target.result()
    if owned:
        target.cancel()
    raise TimeoutError
