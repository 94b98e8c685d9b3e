"""The daemon: one event loop, one root TaskGroup, an interruptible start-up, a staged shutdown.

Start-up (docs/architecture.md): take the runtime directory's lock, compile the kernels in a worker
thread (before any device is open), start the emulator for emulated backends, open the FC link,
handshake, wait for the first IMU sample, write the configured FC parameters and read them back,
then READY=1. A SIGTERM/SIGINT during start-up ends it at once: whatever was opened is closed, exit 0.

Running: critical tasks (fc-link, emulator, control, perception, watchdog) fail the process;
restartable ones (px4flow, camera, status) run under the supervisor. Stop: stop taking commands and
reporting, STOPPING=1, command the FC to its safe state (LAND: on the ground it disarms at once, in
the air it descends on its own) and wait for its status to say disarmed, then close.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import os
import signal
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

from companiond import imu_state
from companiond.clock import Clock, SystemClock, within
from companiond.config import EX_CONFIG, Config
from companiond.config_files import to_toml
from companiond.control import CommandLoop, VelocityReference
from companiond.emulated import EmulatedDevices, EmulatorError
from companiond.estimation import EstimationService
from companiond.flightlog import FlightLogError, FlightLogSettings
from companiond.instance import InstanceBusy, InstanceLock, RuntimeDirError
from companiond.kernels import warm_up_kernels
from companiond.perception import PerceptionInput, PerceptionLoop, PerceptionOutput
from companiond.recorder import FlightRecorder
from companiond.sdnotify import Notifier
from companiond.supervisor import RestartPolicy, Supervisor
from drivers.fc.link import FcLink, FcLinkError, FcLinkSettings, FcPortBusy
from drivers.fc.messages import ArmAction, Status
from drivers.px4flow.link import Px4FlowLink, Px4FlowLinkSettings
from drivers.xtion.emulated_camera import EmulatedCamera, EmulatedCameraSettings
from drivers.xtion.source import DepthSource
from occupancy.avoidance import OperatorCommand

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BUSY = 75
"""sysexits.h EX_TEMPFAIL: another instance holds the runtime directory or a serial port. Nothing was
touched; systemd may retry later (the other instance may have gone by then)."""

T = TypeVar("T")
REFERENCE_STALE_S = 0.5
"""A reference older than this is not flown (hold instead): see Daemon._fresh_reference."""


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


def in_daemon_thread(function: Callable[[], T]) -> asyncio.Future[T]:
    """Run `function` in a daemon thread; its result as a future of the running loop.

    A daemon thread, not the loop's executor: a stop during a cold numba compile must not wait for
    the compile to finish (the executor would be joined at shutdown; a daemon thread is abandoned).
    """
    loop = asyncio.get_running_loop()
    future: asyncio.Future[T] = loop.create_future()

    def settle(outcome: Callable[[], None]) -> None:
        if not future.done():
            outcome()

    def target() -> None:
        try:
            result = function()
        except BaseException as exc:  # noqa: BLE001 - handed to the awaiting task
            error = exc
            with contextlib.suppress(RuntimeError):  # the loop may be closed: nobody waits any more
                loop.call_soon_threadsafe(settle, lambda: future.set_exception(error))
        else:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, lambda: future.set_result(result))

    threading.Thread(target=target, name="kernel-warm-up", daemon=True).start()
    return future


def _named(group: asyncio.TaskGroup, name: str, work: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
    return group.create_task(work, name=name)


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
        self.commands: CommandLoop | None = None
        self.estimation = EstimationService(config.estimator.to_settings(config.fc.imu_rate_hz),
                                            imu_state.state_file(config.daemon.state_dir))
        self.reference = VelocityReference()
        """The reference velocity the command loop flies: the avoidance's output (zero: hold)."""
        self._reference_at_s = -math.inf
        self.stale_references = 0
        """Commands computed while the reference was older than REFERENCE_STALE_S (flown as hold)."""
        perception = config.perception
        self.operator_command = OperatorCommand(perception.command_velocity_mps, perception.command_yaw_rate_radps)
        """The operator's command the avoidance bends (from config until the ground link exists)."""
        self.camera: DepthSource | None = None
        self.recorder: FlightRecorder | None = None
        self.perception = PerceptionLoop(config, self.clock, self.estimation.state, lambda: self.operator_command,
                                         self._set_reference, self._on_perception_input, self._on_perception_output)
        self._stop = asyncio.Event()
        self._stop_reason = ""

    def _set_reference(self, reference: VelocityReference) -> None:
        if self.accepting_commands:  # once stopping, the reference stays at hold
            self.reference = reference
            self._reference_at_s = self.clock.monotonic_s()

    def _fresh_reference(self) -> VelocityReference:
        """The avoidance's reference while it is fresh; hold once the perception loop has not renewed it
        for REFERENCE_STALE_S (it steps at least every hold_period_s: older means it is stuck, and an old
        reference may lead where the map has since seen an obstacle)."""
        if self.clock.monotonic_s() - self._reference_at_s <= REFERENCE_STALE_S:
            return self.reference
        self.stale_references += 1
        return VelocityReference()

    def _on_perception_input(self, step: PerceptionInput) -> None:
        """Recorded before the step runs (the flight log keeps the order the loop saw)."""
        if self.recorder is not None:
            self.recorder.on_step_input(step)

    def _on_perception_output(self, step: PerceptionInput, output: PerceptionOutput) -> None:
        """Recorded when the step's reference is in force."""
        if self.recorder is not None:
            self.recorder.on_step_output(step, output)

    def _open_flight_log(self) -> FlightRecorder | None:
        """The flight recorder, or None (disabled, no directory, or it cannot be created: said, and the
        daemon flies on without a log)."""
        flight_log = self.config.flight_log
        directory = flight_log.directory or os.environ.get("LOGS_DIRECTORY", "").split(":")[0]
        if not flight_log.enabled or not directory:
            log.info("flight log off (%s)", "disabled" if not flight_log.enabled else
                     "no flight_log.directory and no $LOGS_DIRECTORY")
            return None
        mib = 1024 * 1024
        settings = FlightLogSettings(directory, max_file_bytes=flight_log.max_file_mib * mib,
                                     max_total_bytes=flight_log.max_total_mib * mib or None,
                                     flush_period_s=flight_log.flush_period_s, compression=flight_log.compression,
                                     compression_level=flight_log.compression_level,
                                     chunk_bytes=min(1024 * 1024, flight_log.max_file_mib * mib))
        try:
            recorder = FlightRecorder(settings, self.clock, flight_log.depth_every, to_toml(self.config),
                                      map_depth=flight_log.map_depth)
        except (FlightLogError, OSError) as exc:
            log.warning("no flight log: %s", exc)
            return None
        log.info("flight log: %s", ", ".join(recorder.writer.paths()) or directory)
        recorder.on_start(self.estimation.restored)
        return recorder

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
        sent = 0 if self.commands is None else self.commands.stats.sent
        stale = f" stale-ref={self.stale_references}" if self.stale_references else ""
        return (f"fc={fc} imu={imu.rate_hz:.1f}Hz gaps={imu.gaps} lost={rx['frames_lost']} "
                f"crc={rx['crc_errors']} armed={armed} battery={battery}{failsafe} cmd={sent}{stale} "
                f"{self.estimation.summary(self.clock.monotonic_s())} {self._camera_summary()} "
                f"{self.perception.summary()} {self._log_summary()} tasks: {self.supervisor.summary() or '-'}")

    def _log_summary(self) -> str:
        if self.recorder is None:
            return "log=off"
        stats = self.recorder.writer.stats()
        lost = stats.messages_dropped_queue_full + stats.messages_lost_write_error
        errors = f"/{self.recorder.errors}err" if self.recorder.errors else ""
        return (f"log={stats.messages_written}w/{lost}lost/{stats.bytes_written / 1e6:.1f}MB/"
                f"{100.0 * self.recorder.cpu_share():.0f}%cpu{errors}") + (
            f" log-error={stats.last_error!r}" if stats.write_errors else "")

    def _camera_summary(self) -> str:
        if self.config.camera.backend == "disabled":
            return "camera=disabled"
        if self.camera is None:
            return "camera=down"
        stats = self.camera.stats()
        silent_s = self.clock.monotonic_s() - self.perception.last_frame_rx_s
        state = "up" if silent_s <= self.config.camera.stale_timeout_s else "silent"  # open, but no frames
        return (f"camera={state} depth={stats.depth_frames} dropped={stats.depth_dropped} gaps={stats.depth_gaps} "
                f"rejected={stats.rejected}")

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
            if self.recorder is not None:
                self.recorder.on_health(line)
            await self._save_offsets()

    async def _save_offsets(self) -> None:
        """Keep the IMU offsets learned on the ground for a restart (off the loop: fsync can take long)."""
        offsets, path = self.estimation.offsets_to_save(self.clock.monotonic_s()), self.estimation.offsets_file
        if offsets is None or path is None:
            return
        try:
            await asyncio.to_thread(imu_state.save, path, offsets)
            log.info("IMU offsets saved to %s", path)
        except (OSError, ValueError) as exc:
            log.warning("cannot save the IMU offsets to %s: %s (flying on without)", path, exc)

    async def _run_px4flow(self, port: str) -> None:
        """One life of the PX4Flow link: open, feed the estimator, watch; raises on loss (restartable)."""
        flow = self.config.px4flow
        settings = Px4FlowLinkSettings(port=port, baud=flow.baud, expected_rate_hz=flow.expected_rate_hz,
                                       stale_timeout_s=flow.stale_timeout_s, mount_yaw_deg=flow.mount_yaw_deg,
                                       sensor_compensates=flow.sensor_compensates, rad_timeout_s=flow.rad_timeout_s)
        async with Px4FlowLink(settings, self.clock) as link:
            self.px4flow = link
            link.add_listener(self.estimation.on_flow)
            if self.recorder is not None:  # after the estimator's: recorded in the order it used them
                link.add_listener(self.recorder.on_flow)
            await link.run()

    def _camera_source(self) -> DepthSource:
        camera = self.config.camera
        if camera.backend == "emulated":
            assert self.emulator is not None
            return EmulatedCamera(EmulatedCameraSettings(self.emulator.ports["camera"], camera.width, camera.height,
                                                         camera.colour, camera.stale_timeout_s), self.clock)
        from drivers.xtion.openni2_camera import OpenNI2Camera, OpenNI2Settings  # loads OpenNI2 only when used

        return OpenNI2Camera(OpenNI2Settings(uri=camera.uri, width=camera.width, height=camera.height, fps=camera.fps,
                                             colour=camera.colour, registration=camera.registration,
                                             stale_timeout_s=camera.stale_timeout_s,
                                             openni2_dir=camera.openni2_dir), self.clock)

    async def _run_camera(self) -> None:
        """One life of the camera: open, hand its frames to the perception loop, watch; raises on loss."""
        source = self._camera_source()
        async with source:
            self.camera = source
            self.perception.frames = source.depth
            try:
                await source.run()
            finally:
                self.perception.frames = None
                self.camera = None

    async def _watchdog(self, interval_s: float, critical: list[asyncio.Task[None]]) -> None:
        """WATCHDOG=1 only while running (not stopping), every critical task alive and the IMU flowing."""
        while True:
            if not self._stop.is_set() and all(not task.done() for task in critical) and self._imu_fresh():
                self.notifier.watchdog()
            else:
                self.watchdog_withheld += 1
            await self.clock.sleep(interval_s)

    async def _stop_after(self, duration_s: float) -> None:
        await self.clock.sleep(duration_s)
        self.request_stop(f"duration of {duration_s:g} s elapsed")

    # ------------------------------------------------------------------ start-up and shutdown

    async def _connect(self, link: FcLink) -> None:
        ack = await link.handshake()
        if ack.imu_rate_hz != self.config.fc.imu_rate_hz:
            log.warning("FC streams IMU at %d Hz, configured %d Hz", ack.imu_rate_hz, self.config.fc.imu_rate_hz)
        subscription = link.subscribe_imu(1)
        try:
            await within(self.clock, anext(subscription), self.config.fc.handshake_timeout_s)
        except TimeoutError:
            raise FcLinkError(f"no IMU sample within {self.config.fc.handshake_timeout_s:g} s "
                              "of the handshake") from None
        finally:
            subscription.close()
        for param, value in self.config.fc.params.as_params().items():
            in_force = await link.set_param(param, value)
            if abs(in_force - value) > 1e-6 * max(1.0, abs(value)):
                raise FcLinkError(f"FC parameter {param.name}: wrote {value:g}, reads back {in_force:g}")
            log.info("FC parameter %s = %g", param.name, in_force)

    async def _start(self, stack: contextlib.AsyncExitStack) -> FcLink:
        """Everything up to READY; each resource is entered into `stack` as soon as it exists."""
        config = self.config
        lock = stack.enter_context(InstanceLock(config.daemon.runtime_dir))
        if lock.removed_links:
            log.info("removed stale device links in %s: %s", config.daemon.runtime_dir, ", ".join(lock.removed_links))
        # Compile (or load) the kernels before any device is open: a cold numba compile holds the GIL
        # for long stretches, and with the link live that would starve the 500 Hz stream.
        await in_daemon_thread(warm_up_kernels)
        # Everything imported and compiled so far lives as long as the process: out of the collector's
        # reach, a full collection (it holds the GIL: 30-40 ms over the 140,000 objects of numba, numpy
        # and the modules, every few minutes of flight) scans only what the flight itself keeps.
        gc.collect()
        gc.freeze()
        self.recorder = self._open_flight_log()
        if self.recorder is not None:
            stack.enter_context(self.recorder)
        self.emulator = emulator = await stack.enter_async_context(EmulatedDevices(config))
        fc_port = emulator.ports.get("fc", config.fc.port)
        self.link = link = await stack.enter_async_context(FcLink(link_settings(config, fc_port), self.clock))
        link.add_imu_listener(self.estimation.on_imu)
        link.add_status_listener(self.estimation.on_status)
        if self.recorder is not None:  # after the estimator's: recorded in the order it used them
            link.add_imu_listener(self.recorder.on_imu)
            link.add_status_listener(self.recorder.on_status)
        await self._connect(link)
        return link

    async def _start_unless_stopped(self, stack: contextlib.AsyncExitStack) -> FcLink | None:
        """The started link, or None when a stop was requested first (start-up abandoned at once)."""
        start = asyncio.create_task(self._start(stack), name="start-up")
        stopped = asyncio.create_task(self._stop.wait(), name="stop-request")
        await asyncio.wait((start, stopped), return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        if start.done():
            return start.result()
        start.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await start
        return None

    async def _command_safe_state(self, link: FcLink, budget_s: float) -> None:
        """LAND, then wait (within the budget) for a status frame that says disarmed."""
        deadline = self.clock.monotonic_s() + budget_s
        await within(self.clock, link.arm(ArmAction.LAND), budget_s)

        def disarmed(status: Status) -> bool:
            return not status.armed

        try:
            await link.wait_for_status(disarmed, max(0.0, deadline - self.clock.monotonic_s()))
            log.info("flight controller disarmed")
        except TimeoutError:
            log.warning("flight controller still armed after %.2f s: it continues its own descent", budget_s)

    async def _shutdown(self, link: FcLink, reporting: list[asyncio.Task[None]]) -> None:
        self.accepting_commands = False
        self.reference = VelocityReference()
        for task in reporting:  # nothing is reported as running once we say we are stopping
            task.cancel()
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
        log.info("starting (pid %d, runtime_dir %s)", os.getpid(), self.config.daemon.runtime_dir)
        try:
            async with contextlib.AsyncExitStack() as stack:
                link = await self._start_unless_stopped(stack)
                if link is None:
                    report = RunReport(EXIT_OK, f"stopped during start-up: {self._stop_reason}")
                else:
                    report = await self._serve(link, duration_s)
        except (InstanceBusy, FcPortBusy) as exc:
            report = RunReport(EXIT_BUSY, str(exc))
        except RuntimeDirError as exc:
            report = RunReport(EX_CONFIG, str(exc))
        except (FcLinkError, EmulatorError) as exc:
            report = RunReport(EXIT_FAILURE, str(exc))
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            self.perception.close()
        if self.link is not None:
            report.fc_stats = self.link.stats()
            status = self.link.latest_status
            report.fc_armed_at_exit = None if status is None else status.armed
        log.log(logging.INFO if report.exit_code == EXIT_OK else logging.ERROR,
                "exit %d: %s", report.exit_code, report.reason)
        self.notifier.close()
        return report

    async def _serve(self, link: FcLink, duration_s: float | None) -> RunReport:
        config = self.config
        emulator = self.emulator
        assert emulator is not None
        flow_port = emulator.ports.get("px4flow", config.px4flow.port)
        self.commands = CommandLoop(config.control.to_settings(), link, self.clock, self.estimation.state,
                                    self._fresh_reference)
        self.accepting_commands = True
        self.notifier.ready(self.health_line())
        log.info("ready: %s", self.health_line())
        failure: BaseException | None = None
        try:
            async with asyncio.TaskGroup() as group:
                critical = [_named(group, "fc-link", link.run()),
                            _named(group, "control", self.commands.run()),
                            _named(group, "perception", self.perception.run())]
                if emulator.needed:
                    critical.append(_named(group, "emulator", emulator.run()))
                reporting = [_named(group, "status", self.supervisor.supervise("status", self._report_status))]
                others: list[asyncio.Task[None]] = []
                if config.px4flow.backend != "disabled":
                    others.append(_named(group, "px4flow", self.supervisor.supervise(
                        "px4flow", lambda: self._run_px4flow(flow_port))))
                if config.camera.backend != "disabled":
                    others.append(_named(group, "camera", self.supervisor.supervise("camera", self._run_camera)))
                if duration_s is not None:  # counted from READY, not from start-up (a cold compile takes seconds)
                    others.append(_named(group, "duration", self._stop_after(duration_s)))
                if self.notifier.watchdog_interval_s is not None:
                    critical.append(_named(group, "watchdog", self._watchdog(
                        self.notifier.watchdog_interval_s, list(critical))))
                await self._stop.wait()
                await self._shutdown(link, reporting)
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
