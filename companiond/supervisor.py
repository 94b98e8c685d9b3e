"""Restartable tasks: run, and on failure restart with exponential backoff that resets after healthy uptime.

Critical tasks are not supervised: they fail the process (the FC's own timeout takes over and
systemd restarts the daemon). Restartable ones (camera, optical flow, ground link, reporting) go
through `Supervisor.supervise`, which never returns while its task keeps failing.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from companiond.clock import Clock

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    initial_s: float = 0.5
    max_s: float = 30.0
    multiplier: float = 2.0
    healthy_uptime_s: float = 10.0


@dataclass
class TaskHealth:
    """What the supervisor knows of one restartable task."""

    name: str
    state: str = "starting"
    """starting, running, backoff."""
    restarts: int = 0
    consecutive_failures: int = 0
    last_error: str = ""
    next_delay_s: float = 0.0


class Supervisor:
    def __init__(self, clock: Clock, policy: RestartPolicy):
        self._clock = clock
        self._policy = policy
        self.tasks: dict[str, TaskHealth] = {}

    async def supervise(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        """Run `factory()` forever: restart after an exception or an unexpected return."""
        health = self.tasks.setdefault(name, TaskHealth(name))
        policy = self._policy
        delay = policy.initial_s
        while True:
            started = self._clock.monotonic_s()
            health.state = "running"
            try:
                await factory()
                reason = "returned unexpectedly"
            except Exception as exc:  # noqa: BLE001 - restartable by definition; cancellation passes
                reason = f"{type(exc).__name__}: {exc}"
            uptime = self._clock.monotonic_s() - started
            if uptime >= policy.healthy_uptime_s:
                delay = policy.initial_s
                health.consecutive_failures = 0
            health.consecutive_failures += 1
            health.restarts += 1
            health.last_error = reason
            health.state = "backoff"
            health.next_delay_s = delay
            log.warning("task %s failed after %.1f s (%s); restart %d in %.2f s",
                        name, uptime, reason, health.restarts, delay)
            await self._clock.sleep(delay)
            delay = min(delay * policy.multiplier, policy.max_s)

    def summary(self) -> str:
        return " ".join(f"{h.name}={h.state}/{h.restarts}r" for h in self.tasks.values())
