"""WATCHDOG=1 is sent only while critical tasks live and IMU samples are fresh (fake clock)."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from companiond.clock import FakeClock
from companiond.config import Config
from companiond.daemon import Daemon


class RecordingNotifier:
    watchdog_interval_s = 0.5

    def __init__(self):
        self.sent: list[str] = []

    def watchdog(self):
        self.sent.append("WATCHDOG=1")


class StubLink:
    """IMU flowing: the latest sample is always just in; stopped: frozen at the moment it stopped."""

    def __init__(self, clock: FakeClock):
        self.clock = clock
        self.stopped_at: float | None = None

    @property
    def latest_imu(self):
        return SimpleNamespace(t_rx_s=self.clock.monotonic_s() if self.stopped_at is None else self.stopped_at)


def test_watchdog_is_withheld_when_imu_goes_stale_or_a_critical_task_dies():
    async def main():
        clock = FakeClock(100.0)
        notifier = RecordingNotifier()
        daemon = Daemon(Config(), clock=clock, notifier=notifier)  # type: ignore[arg-type]
        daemon.link = link = StubLink(clock)  # type: ignore[assignment]
        critical = asyncio.create_task(asyncio.Event().wait())
        watchdog = asyncio.create_task(daemon._watchdog(0.5, [critical]))  # noqa: SLF001
        counts = []
        await asyncio.sleep(0)
        await clock.advance(1.0)  # ticks at 100.0, 100.5, 101.0: all fresh
        counts.append(len(notifier.sent))
        link.stopped_at = clock.monotonic_s()
        await clock.advance(1.0)  # ticks at 101.5, 102.0: IMU 0.5 s and 1 s old
        counts.append(len(notifier.sent))
        link.stopped_at = None
        await clock.advance(0.5)  # flowing again
        counts.append(len(notifier.sent))
        critical.cancel()
        await asyncio.sleep(0)
        await clock.advance(1.0)  # a critical task is gone
        counts.append(len(notifier.sent))
        watchdog.cancel()
        return counts, daemon.watchdog_withheld

    counts, withheld = asyncio.run(main())
    assert counts == [3, 3, 4, 4]
    assert withheld == 4
