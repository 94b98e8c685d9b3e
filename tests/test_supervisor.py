"""Restartable tasks on a fake clock: backoff grows, caps, and resets after healthy uptime."""

from __future__ import annotations

import asyncio

import pytest

from companiond.clock import FakeClock
from companiond.supervisor import RestartPolicy, Supervisor


class Flaky:
    """A task that fails at once, or after `uptime_s` of clock time, as scripted."""

    def __init__(self, clock: FakeClock, uptimes_s: list[float]):
        self.clock = clock
        self.uptimes_s = list(uptimes_s)
        self.starts: list[float] = []

    async def __call__(self) -> None:
        self.starts.append(self.clock.monotonic_s())
        uptime = self.uptimes_s.pop(0) if self.uptimes_s else 1e9
        if uptime:
            await self.clock.sleep(uptime)
        raise RuntimeError("sensor unplugged")


async def _drive(clock: FakeClock, supervisor: Supervisor, task: Flaky, total_s: float, step_s: float = 0.05):
    runner = asyncio.create_task(supervisor.supervise("camera", task))
    await asyncio.sleep(0)
    elapsed = 0.0
    while elapsed < total_s:
        await clock.advance(step_s)
        elapsed += step_s
    runner.cancel()
    with pytest.raises(asyncio.CancelledError):
        await runner


def test_backoff_doubles_and_caps():
    async def main():
        clock = FakeClock()
        supervisor = Supervisor(clock, RestartPolicy(initial_s=0.5, max_s=4.0, multiplier=2.0, healthy_uptime_s=10))
        task = Flaky(clock, [0.0] * 8)
        await _drive(clock, supervisor, task, 20.0)
        return task.starts, supervisor.tasks["camera"]

    starts, health = asyncio.run(main())
    gaps = [round(b - a, 2) for a, b in zip(starts, starts[1:], strict=False)]
    assert gaps[:6] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert len(starts) == 8 and health.restarts == 8 and health.state == "backoff"
    assert health.last_error == "RuntimeError: sensor unplugged"


def test_backoff_resets_after_healthy_uptime():
    async def main():
        clock = FakeClock()
        supervisor = Supervisor(clock, RestartPolicy(initial_s=0.5, max_s=30.0, multiplier=2.0, healthy_uptime_s=5.0))
        # three quick failures (delays 0.5, 1, 2), then a healthy 6 s run, then a quick failure
        task = Flaky(clock, [0.0, 0.0, 0.0, 6.0, 0.0])
        await _drive(clock, supervisor, task, 12.0)
        return task.starts, supervisor.tasks["camera"]

    starts, health = asyncio.run(main())
    gaps = [round(b - a, 2) for a, b in zip(starts, starts[1:], strict=False)]
    assert gaps[:3] == [0.5, 1.0, 2.0]
    assert gaps[3] == 6.5  # 6 s of healthy running, then the initial 0.5 s again, not 4 s
    assert gaps[4] == 1.0
    assert health.restarts == 5


def test_a_task_that_returns_is_restarted_too():
    async def main():
        clock = FakeClock()
        supervisor = Supervisor(clock, RestartPolicy(initial_s=1.0))
        calls = []

        async def once():
            calls.append(clock.monotonic_s())

        runner = asyncio.create_task(supervisor.supervise("ground-link", once))
        await asyncio.sleep(0)
        await clock.advance(2.5)
        runner.cancel()
        return calls, supervisor.tasks["ground-link"]

    calls, health = asyncio.run(main())
    assert calls == [0.0, 1.0] and health.last_error == "returned unexpectedly"


def test_cancellation_is_not_a_failure():
    async def main():
        clock = FakeClock()
        supervisor = Supervisor(clock, RestartPolicy())

        async def forever():
            await clock.sleep(1e9)

        runner = asyncio.create_task(supervisor.supervise("status", forever))
        await asyncio.sleep(0)
        runner.cancel()
        with pytest.raises(asyncio.CancelledError):
            await runner
        return supervisor.tasks["status"]

    health = asyncio.run(main())
    assert health.restarts == 0 and health.state == "running"


def test_fake_clock_wakes_sleepers_in_deadline_order():
    async def main():
        clock = FakeClock()
        woke = []

        async def sleeper(name, seconds):
            await clock.sleep(seconds)
            woke.append((name, clock.monotonic_s()))

        tasks = [asyncio.create_task(sleeper("b", 2.0)), asyncio.create_task(sleeper("a", 1.0))]
        await asyncio.sleep(0)
        await clock.advance(1.5)
        assert woke == [("a", 1.0)]
        await clock.advance(1.0)
        await asyncio.gather(*tasks)
        return woke

    assert asyncio.run(main()) == [("a", 1.0), ("b", 2.0)]
