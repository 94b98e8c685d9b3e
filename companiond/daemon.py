"""The daemon: one event loop, one root TaskGroup, a staged shutdown.

Start-up: compile the kernels (before any device is open, see _run_with), open the FC link
(starting the emulator first for emulated backends), handshake, wait for the first IMU sample,
write the configured FC parameters and read them back, then READY=1. The estimator is fed from the FC link's IMU and status listeners. Critical tasks
(fc-link, emulator, watchdog) fail the process; restartable ones (px4flow, status) run under the
supervisor. SIGTERM/SIGINT: stop taking commands, STOPPING=1, command the FC
to its safe state (LAND: on the ground it disarms at once, in the air it descends on its own), log
the final statistics, close.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from dataclasses import dataclass, field
from typing import Any

from companiond.clock import Clock, SystemClock
from companiond.config import Config
from companiond.emulated import EmulatedDevices, EmulatorError
from companiond.estimation import EstimationService
from companiond.kernels import warm_up_kernels
from companiond.sdnotify import Notifier
from companiond.supervisor import RestartPolicy, Supervisor
from drivers.fc.link import FcLink, FcLinkError, FcLinkSettings
from drivers.fc.messages import ArmAction
from drivers.px4flow.link import Px4FlowLink, Px4FlowLinkSettings

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILURE = 1


@dataclass
class RunReport:
    """How a run ended, for the CLI and the demo."""

    exit_code: int
    reason: str
    fc_stats: dict[str, Any] = field(default_factory=dict)
    fc_armed_at_exit: bool | None = None


def link_settings(config: Config, port: str) -> FcLinkSettings:
    fc = config.fc
    return FcLinkSettings(
        port=port, baud=fc.baud, imu_rate_hz=fc.imu_rate_hz, handshake_timeout_s=fc.handshake_timeout_s,
        request_timeout_s=fc.request_timeout_s, request_retries=fc.request_retries,
        imu_timeout_s=fc.imu_timeout_s, max_write_buffer_bytes=fc.max_write_buffer_bytes,
        max_buffered_rx_bytes=fc.max_buffered_rx_bytes,
    )


class Daemon:
    def __init__(self, config: Config, clock: Clock | None = None, notifier: Notifier | None = None):
        self.config = config
        self.clock = clock or SystemClock()
        self.notifier = notifier or Notifier()
        sup = config.supervisor
        self.supervisor = Supervisor(self.clock, RestartPolicy(
            sup.backoff_initial_s, sup.backoff_max_s, sup.backoff_multiplier, sup.healthy_uptime_s))
        self.accepting_commands = False
        self.watchdog_withheld = 0
        self.link: FcLink | None = None
        self.emulator: EmulatedDevices | None = None
        self.px4flow: Px4FlowLink | None = None
        self.estimation = EstimationService(config.estimator.to_settings(config.fc.imu_rate_hz))
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._duration_s: float | None = None

    def request_stop(self, reason: str) -> None:
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop.set()

    # ------------------------------------------------------------------ health

    def health_line(self) -> str:
        link = self.link
        if link is None:
            return "fc=down"
        imu, rx, status = link.imu, link.stats()["rx"], link.latest_status
        fc = "connected" if link.connected else "handshaking"
        armed = "?" if status is None else ("yes" if status.armed else "no")
        battery = "?" if status is None else f"{status.battery_v:.2f}V"
        failsafe = "" if status is None or not status.failsafe_flags else f" failsafe={status.failsafe_flags!r}"
        return (f"fc={fc} imu={imu.rate_hz:.1f}Hz gaps={imu.gaps} lost={rx['frames_lost']} "
                f"crc={rx['crc_errors']} armed={armed} battery={battery}{failsafe} "
                f"{self.estimation.summary(self.clock.monotonic_s())} "
                f"tasks: {self.supervisor.summary() or '-'}")

    def _imu_fresh(self) -> bool:
        latest = self.link.latest_imu if self.link else None
        return latest is not None and self.clock.monotonic_s() - latest.t_rx_s <= self.config.fc.imu_timeout_s

    # ------------------------------------------------------------------ tasks

    async def _report_status(self) -> None:
        while True:
            await self.clock.sleep(self.config.daemon.status_period_s)
            line = self.health_line()
            log.info("%s", line)
            self.notifier.status(line)

    async def _run_px4flow(self, port: str) -> None:
        """One life of the PX4Flow link: open, feed the estimator, watch; raises on loss (restartable)."""
        flow = self.config.px4flow
        settings = Px4FlowLinkSettings(port=port, baud=flow.baud, expected_rate_hz=flow.expected_rate_hz,
                                       stale_timeout_s=flow.stale_timeout_s, mount_yaw_deg=flow.mount_yaw_deg,
                                       sensor_compensates=flow.sensor_compensates, rad_timeout_s=flow.rad_timeout_s)
        async with Px4FlowLink(settings, self.clock.monotonic_s) as link:
            self.px4flow = link
            link.add_listener(self.estimation.on_flow)
            await link.run()

    async def _watchdog(self, interval_s: float, critical: list[asyncio.Task[None]]) -> None:
        """WATCHDOG=1 only while running (not stopping), every critical task alive and the IMU flowing."""
        while True:
            if not self._stop.is_set() and all(not task.done() for task in critical) and self._imu_fresh():
                self.notifier.watchdog()
            else:
                self.watchdog_withheld += 1
            await self.clock.sleep(interval_s)

    # ------------------------------------------------------------------ start-up and shutdown

    async def _connect(self, link: FcLink) -> None:
        ack = await link.handshake()
        if ack.imu_rate_hz != self.config.fc.imu_rate_hz:
            log.warning("FC streams IMU at %d Hz, configured %d Hz", ack.imu_rate_hz, self.config.fc.imu_rate_hz)
        subscription = link.subscribe_imu(1)
        try:
            await asyncio.wait_for(anext(subscription), self.config.fc.handshake_timeout_s)
        except TimeoutError:
            raise FcLinkError(f"no IMU sample within {self.config.fc.handshake_timeout_s:g} s of the handshake") from None
        finally:
            subscription.close()
        for param, value in self.config.fc.params.as_params().items():
            in_force = await link.set_param(param, value)
            if abs(in_force - value) > 1e-6 * max(1.0, abs(value)):
                raise FcLinkError(f"FC parameter {param.name}: wrote {value:g}, reads back {in_force:g}")
            log.info("FC parameter %s = %g", param.name, in_force)

    async def _command_safe_state(self, link: FcLink, budget_s: float) -> None:
        """LAND and wait (within the budget) for the FC to report itself disarmed."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + budget_s
        sent_s = self.clock.monotonic_s()
        await asyncio.wait_for(link.arm(ArmAction.LAND), budget_s)
        while loop.time() < deadline:
            status = link.latest_status
            if status is not None and not status.armed and status.t_rx_s >= sent_s:
                log.info("flight controller disarmed")
                return
            await asyncio.sleep(0.02)
        log.warning("flight controller still armed after %.2f s: it continues its own descent", budget_s)

    async def _shutdown(self, link: FcLink) -> None:
        self.accepting_commands = False
        self.notifier.stopping(f"stopping: {self._stop_reason}")
        log.info("stopping (%s)", self._stop_reason)
        try:
            await self._command_safe_state(link, self.config.daemon.shutdown_timeout_s)
        except (FcLinkError, TimeoutError) as exc:
            log.error("could not command the safe state: %s", exc or "timed out")

    # ------------------------------------------------------------------ the run

    async def run(self, duration_s: float | None = None) -> RunReport:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
        self._duration_s = duration_s
        try:
            async with contextlib.AsyncExitStack() as stack:
                report = await self._run_with(stack)
        except (FcLinkError, EmulatorError) as exc:
            report = RunReport(EXIT_FAILURE, str(exc))
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
        if self.link is not None:
            report.fc_stats = self.link.stats()
            status = self.link.latest_status
            report.fc_armed_at_exit = None if status is None else status.armed
        log.log(logging.INFO if report.exit_code == EXIT_OK else logging.ERROR,
                "exit %d: %s", report.exit_code, report.reason)
        self.notifier.close()
        return report

    async def _run_with(self, stack: contextlib.AsyncExitStack) -> RunReport:
        config = self.config
        # Compile (or load) the kernels before any device is open: a cold numba compile holds the GIL
        # for seconds, and with the link live that would starve the 500 Hz stream (and the estimator).
        warm_up_kernels()
        self.emulator = emulator = await stack.enter_async_context(EmulatedDevices(config))
        fc_port = emulator.ports.get("fc", config.fc.port)
        flow_port = emulator.ports.get("px4flow", config.px4flow.port)
        self.link = link = await stack.enter_async_context(FcLink(link_settings(config, fc_port), self.clock.monotonic_s))
        link.add_imu_listener(self.estimation.on_imu)
        link.add_status_listener(self.estimation.on_status)
        await self._connect(link)
        self.accepting_commands = True
        if self._duration_s is not None:  # counted from READY, not from start-up (a cold compile takes seconds)
            asyncio.get_running_loop().call_later(self._duration_s, self.request_stop,
                                                  f"duration of {self._duration_s:g} s elapsed")
        self.notifier.ready(self.health_line())
        log.info("ready: %s", self.health_line())
        failure: BaseException | None = None
        try:
            async with asyncio.TaskGroup() as group:
                critical = [group.create_task(link.run(), name="fc-link")]
                if emulator.needed:
                    critical.append(group.create_task(emulator.run(), name="emulator"))
                others = [group.create_task(self.supervisor.supervise("status", self._report_status), name="status")]
                if config.px4flow.backend != "disabled":
                    others.append(group.create_task(self.supervisor.supervise(
                        "px4flow", lambda: self._run_px4flow(flow_port)), name="px4flow"))
                if self.notifier.watchdog_interval_s is not None:
                    critical.append(group.create_task(
                        self._watchdog(self.notifier.watchdog_interval_s, list(critical)), name="watchdog"))
                await self._stop.wait()
                await self._shutdown(link)
                for task in critical + others:
                    task.cancel()
        except* Exception as group_error:
            failure = group_error.exceptions[0]
        if failure is None:
            return RunReport(EXIT_OK, f"stopped: {self._stop_reason}")
        if not isinstance(failure, (FcLinkError, EmulatorError)):
            log.error("critical task crashed", exc_info=failure)
        self.notifier.stopping(f"failed: {failure}")
        if not isinstance(failure, FcLinkError) and link.is_open:
            with contextlib.suppress(FcLinkError, TimeoutError):
                await self._command_safe_state(link, 0.5)
        return RunReport(EXIT_FAILURE, f"critical task failed: {type(failure).__name__}: {failure}")
