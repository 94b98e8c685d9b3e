"""The live perception loop in one event loop with a 500 Hz IMU: latency and what it costs the IMU.

The daemon's own pieces, in the daemon's arrangement: `PerceptionLoop` (map predict + update and the
avoidance per frame, in its worker thread) on the daemon's event loop (uvloop when installed), an
`EstimationService` fed the FC's 500 Hz stream through a socket the loop reads (as the serial port's
bytes arrive), and a grabber thread that hands rendered QVGA frames to the loop at 30 Hz, as the
OpenNI2 grabber does: a room with boxes, flown 2 m ahead at 0.5 m/s and back, the operator
commanding 0.5 m/s ahead, the map moved with the frames' own motion.

- `depth_to_reference_ms_p50/_p99`: from the frame's receipt (the grabber's stamp) to the new
  reference velocity being in force on the loop.
- `imu_lateness_ms_p99_with_depth`: how late the 2 ms IMU timer runs while frames are processed
  (its callback would be delayed alike); `imu_lateness_ms_p99_idle` the same without frames, the
  baseline of the same run, and `imu_lateness_added_ms_p99` their difference (target <= 1 ms).
- `log_cpu_share_of_this_loop`: then the flight recorder is added, recording what the daemon records at full
  rates and the configured decimation (every IMU sample, flow at 50 Hz and status at 10 Hz, every
  step, every frame as the map read it, the camera's every flight_log.depth_every-th) into a
  temporary directory: its CPU (the
  callers' enqueueing on the loop, timed, plus the writer thread's own CPU time) over the whole
  process's CPU in that phase: a lean process (no serial decoding, no control loop), so a larger
  share than in the daemon (`companiond bench --only daemon`: `log_cpu_share`, the issue's key).
  `log_mb_per_hour_of_this_loop` is the file's growth rate;
  `imu_lateness_ms_p99_with_depth_and_log` the IMU's lateness meanwhile.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable

import numpy as np

from companiond.clock import SystemClock
from companiond.config import Config
from companiond.config_files import to_toml
from companiond.control import VelocityReference
from companiond.estimation import EstimationService
from companiond.flightlog import FlightLogSettings
from companiond.perception import PerceptionLoop
from companiond.recorder import FlightRecorder
from drivers.fc.messages import FailsafeFlag, ImuSample, Status
from drivers.px4flow.codec import FlowSample
from drivers.xtion.frames import DepthFrame, read_only
from drivers.xtion.latest import LatestSlot
from filters.estimator import VehicleState
from occupancy.avoidance import OperatorCommand
from occupancy.avoidance import warm_up as warm_up_avoidance
from occupancy.geometry import DepthCamera
from occupancy.map import warm_up as warm_up_map
from sim.bench.occupancy import ROOM
from sim.depth_camera import DepthRenderer

TARGETS = {"depth_to_reference_ms_p99": ("<=", 5.0), "imu_lateness_added_ms_p99": ("<=", 1.0)}
RATE_HZ = 30.0
IMU_PERIOD_S = 0.002
IDLE_S = 3.0
WITH_DEPTH_S = 8.0
WITH_LOG_S = 6.0


SPEED_MPS = 0.5
LEG = 60
"""Frames per leg: the camera flies LEG frames ahead at SPEED_MPS, then LEG frames back, and again."""


def _frames() -> list[np.ndarray]:
    renderer = DepthRenderer(DepthCamera.xtion(320), ROOM, noise_m_per_m2=0.002, invalid_fraction=0.01, seed=3)
    out = []
    for i in range(2 * LEG):
        x = -1.0 + SPEED_MPS / RATE_HZ * (i if i < LEG else 2 * LEG - i)
        out.append(read_only(renderer.render(np.array([x, 0.0, -1.0]), 0.0)))
    return out


def _state(index: int) -> VehicleState:
    """The estimate the frames were rendered with: 0.5 m/s ahead on the way out, back on the way back."""
    velocity = SPEED_MPS if index % (2 * LEG) < LEG else -SPEED_MPS
    return VehicleState(0.0, (velocity, 0.0, 0.0), (0.01, 0.01, 0.01), 1.0, 0.0, 0.0, 0.0, False, (0.0, 0.0, 0.0),
                        (0.0, 0.0, 0.0))


class _Imu:
    """The FC's 500 Hz stream as the loop sees it: a thread writes a timestamp every 2 ms to a socket
    the loop reads (as the serial port's bytes arrive), and each sample goes to the estimator. The
    lateness is the time from the write to the callback: what a frame's processing adds to it is
    what the IMU handling is delayed by."""

    def __init__(self, loop: asyncio.AbstractEventLoop, estimation: EstimationService):
        self._loop, self._estimation = loop, estimation
        self.listeners: list[Callable[[ImuSample], None]] = []
        self.lateness_ms: list[float] = []
        self._seq = 0
        self._rx, self._tx = socket.socketpair()
        self._rx.setblocking(False)
        self._stop = threading.Event()
        loop.add_reader(self._rx.fileno(), self._on_readable)
        self._thread = threading.Thread(target=self._send, name="bench-imu", daemon=True)
        self._thread.start()

    def _send(self) -> None:
        start, n = time.monotonic(), 0
        while not self._stop.is_set():
            n += 1
            delay = start + n * IMU_PERIOD_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._tx.send(struct.pack("<d", time.monotonic()))

    def _on_readable(self) -> None:
        data = self._rx.recv(4096)
        now = time.monotonic()
        for (sent,) in struct.iter_unpack("<d", data[: len(data) // 8 * 8]):
            self.lateness_ms.append((now - sent) * 1e3)
            self._seq += 1
            sample = ImuSample(self._seq & 0xFFFF, self._seq * 2000, now, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0))
            self._estimation.on_imu(sample)
            for listener in self.listeners:
                listener(sample)

    def cancel(self) -> None:
        self._stop.set()
        self._thread.join()
        self._loop.remove_reader(self._rx.fileno())
        self._rx.close()
        self._tx.close()


def _grabber(slot: LatestSlot[DepthFrame], frames: list[np.ndarray], stop: threading.Event) -> None:
    index, start = 0, time.monotonic()
    while not stop.is_set():
        due = start + index / RATE_HZ
        delay = due - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        slot.put_threadsafe(DepthFrame(frames[index % len(frames)], index * 33333, time.monotonic(), index))
        index += 1


async def _measure(frames: list[np.ndarray]) -> dict[str, float]:
    loop = asyncio.get_running_loop()
    config = Config()
    estimation = EstimationService(config.estimator.to_settings(config.fc.imu_rate_hz))
    references: list[VelocityReference] = []
    slot: LatestSlot[DepthFrame] = LatestSlot(loop)
    # the estimator runs on the IMU stream for its cost; the map is moved with the frames' own motion
    perception = PerceptionLoop(config, SystemClock(), lambda: _state(slot.received),
                                lambda: OperatorCommand((0.5, 0.0, 0.0), 0.0), references.append)
    imu = _Imu(loop, estimation)
    await asyncio.sleep(IDLE_S)
    idle = np.array(imu.lateness_ms)
    imu.lateness_ms = []
    perception.frames = slot
    stop = threading.Event()
    grabber = threading.Thread(target=_grabber, args=(slot, frames, stop), name="bench-grabber", daemon=True)
    task = asyncio.create_task(perception.run(), name="perception")
    grabber.start()
    await asyncio.sleep(1.0)  # first frames: the map fills, the avoidance's first plans
    imu.lateness_ms = []
    frames_before = perception.stats.frames
    await asyncio.sleep(WITH_DEPTH_S)
    busy = np.array(imu.lateness_ms)
    steps = perception.stats.frames - frames_before
    latency = perception.latency_ms()[-steps:]
    logged = await _with_log(perception, imu, config)
    stop.set()
    task.cancel()
    imu.cancel()
    await asyncio.gather(task, return_exceptions=True)
    grabber.join()
    perception.close()
    return {
        "depth_to_reference_ms_p50": float(np.percentile(latency, 50)),
        "depth_to_reference_ms_p99": float(np.percentile(latency, 99)),
        "depth_steps_hz": steps / WITH_DEPTH_S,
        "depth_frames_dropped": float(slot.dropped),
        "imu_lateness_ms_p99_idle": float(np.percentile(idle, 99)),
        "imu_lateness_ms_p99_with_depth": float(np.percentile(busy, 99)),
        "imu_lateness_added_ms_p99": float(np.percentile(busy, 99) - np.percentile(idle, 99)),
        **logged,
    }


async def _low_rate_inputs(recorder: FlightRecorder) -> None:
    """The PX4Flow at 50 Hz and the FC's status at 10 Hz, as the daemon records them."""
    on_flow, on_status = recorder.on_flow, recorder.on_status
    n = 0
    while True:
        await asyncio.sleep(0.02)
        n += 1
        now = time.monotonic()
        on_flow(FlowSample(n * 20000, now, "optical_flow_rad", (0.01, -0.02), 200, 0.02, 1.0, n * 20000, n % 5 == 0))
        if n % 5 == 0:
            on_status(Status(n, now, n * 20000, 12.3, True, FailsafeFlag(0), 0, n, 0, 10))


async def _with_log(perception: PerceptionLoop, imu: _Imu, config: Config) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="companiond-bench-log-") as directory:
        recorder = FlightRecorder(FlightLogSettings(directory), SystemClock(), config.flight_log.depth_every,
                                  to_toml(config), map_depth=config.flight_log.map_depth)
        with recorder:
            imu.listeners.append(recorder.on_imu)
            perception.set_recorder(recorder.on_step_input, recorder.on_step_output)
            low_rate = asyncio.create_task(_low_rate_inputs(recorder))
            await asyncio.sleep(0.5)
            imu.lateness_ms = []
            cpu0, writer0, caller0 = time.process_time(), recorder.writer.stats().worker_cpu_s, recorder.caller_cpu_s
            bytes0 = recorder.writer.stats().bytes_written + recorder.writer.stats().queue_bytes
            await asyncio.sleep(WITH_LOG_S)
            cpu, stats = time.process_time() - cpu0, recorder.writer.stats()
            lateness = np.array(imu.lateness_ms)
            low_rate.cancel()
            perception.set_recorder(None, None)
            imu.listeners.clear()
            grown = stats.bytes_written + stats.queue_bytes - bytes0
            log_cpu = (stats.worker_cpu_s - writer0) + (recorder.caller_cpu_s - caller0)
    writer_cpu = stats.worker_cpu_s - writer0
    return {"log_cpu_share_of_this_loop": log_cpu / cpu, "log_writer_cpu_share_of_a_core": writer_cpu / WITH_LOG_S,
            "log_mb_per_hour_of_this_loop": grown / WITH_LOG_S * 3600 / 1e6,
            "imu_lateness_ms_p99_with_depth_and_log": float(np.percentile(lateness, 99))}


def run() -> dict[str, float]:
    from companiond.cli import _new_event_loop

    frames = _frames()
    warm_up_map()
    warm_up_avoidance()
    loop = _new_event_loop()
    try:
        return loop.run_until_complete(_measure(frames))
    finally:
        loop.close()
