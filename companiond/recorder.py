"""What the daemon writes to the flight log, and in which order (docs/flight-log.md, "Topics").

The raw inputs go in the order the daemon used them: every IMU sample, FC status and PX4Flow
sample is recorded by a listener registered after the estimator's, in the same callback, and each
perception step's inputs (the estimate it read, the operator's command, the frame's stamps, and
the camera's depth image every `depth_every` frames) are recorded at the moment they are captured,
before the event loop can run anything else; the frame as the map read it (pooled, every frame with
`map_depth`) comes with the step's output, just before it. Each input (and each step's output)
takes the next number `n` of one counter: IMU and flow samples are written in batches (one message
per 500 Hz sample cost the loop more than all the rest of the log), so file order is not input
order: `n` is. `companiond replay` feeds them back in that order through the same estimator, map and
avoidance and compares every recorded output. Around them: the configuration (in every file), the
offsets the estimator started from, each step's outputs, the health line, and warnings and errors
as events.

Everything here runs on the event loop and only numbers and enqueues what it is given (frozen
dataclasses: they cannot change after); the writer's thread builds the payloads from them, encodes
them (JSON, and the images' protobuf framing), compresses and writes (companiond/flightlog/writer.py):
the work costs as much there, but not on the IMU path.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companiond.clock import Clock
from companiond.flightlog import FlightLogSettings, FlightLogWriter
from companiond.flightlog.columns import ColumnsSchema
from companiond.imu_state import SavedOffsets
from companiond.perception import PerceptionInput, PerceptionOutput
from drivers.fc.messages import ImuSample, Status
from drivers.px4flow.codec import FlowSample
from occupancy.avoidance import AvoidanceResult
from occupancy.map import UpdateStats

log = logging.getLogger(__name__)

T_IMU = "/fc/imu"
T_STATUS = "/fc/status"
T_FLOW = "/px4flow/flow"
T_DEPTH = "/camera/depth"
T_MAP_DEPTH = "/perception/depth"
T_STEP = "/perception/step"
T_STEP_INPUT = "/perception/input"
"""Format 2 logs: a step's input and its output were two messages (the replay still reads them)."""
T_STEP_OUTPUT = "/perception/output"
T_START = "/estimator/start"
T_HEALTH = "/health"
T_EVENTS = "/events"

IMU_COLUMNS = ColumnsSchema("companiond", "ImuBatch", (
    ("n", "sfixed64"), ("seq", "sfixed64"), ("t_fc_us", "sfixed64"), ("t_rx_s", "double"),
    ("accel_x_q_mps2", "double"), ("accel_y_q_mps2", "double"), ("accel_z_q_mps2", "double"),
    ("gyro_x_q_radps", "double"), ("gyro_y_q_radps", "double"), ("gyro_z_q_radps", "double")))
"""/fc/imu: every IMU sample of the FC's sensor channel, as decoded, IMU_BATCH (25) to a message, one
protobuf column per field (sample i at index i of each): n (its place in the inputs' order), seq,
t_fc_us, t_rx_s, the specific force and the rate in Q per axis. Protobuf, not JSON: the text of 250
numbers cost the writer thread 7 times the columns' CPU."""
_IMU_VECTORS = (("accel_x_q_mps2", "accel_y_q_mps2", "accel_z_q_mps2"),
                ("gyro_x_q_radps", "gyro_y_q_radps", "gyro_z_q_radps"))

_TOPICS = {
    T_STATUS: ("companiond.Status", "Every FC status frame."),
    T_FLOW: ("companiond.FlowBatch", "Every PX4Flow sample (flow and sonar), as decoded, FLOW_BATCH (10) to a "
             "message: n[i] and samples[i]."),
    T_STEP: ("companiond.PerceptionStep", "One perception step, written when it is done: n (its input's place "
             "in the inputs' order, taken when the input was captured) and n_output (its output's; null, with "
             "output, for a step the daemon stopped in); input: what "
             "it read (the estimate, the command, the frame's stamps; the camera's image on /camera/depth when "
             "depth_logged, the map's pooled one on /perception/depth); output: the reference velocity, the "
             "avoidance's result, the map update's counts, the collision probability."),
    T_START: ("companiond.EstimatorStart", "The IMU offsets the estimator started from (restored or none)."),
    T_HEALTH: ("companiond.Health", "The health line, every daemon.status_period_s."),
    T_EVENTS: ("companiond.Event", "Warnings and errors of the daemon's log."),
}


def _schema(title: str, description: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
            "type": "object"}


IMU_BATCH = 25
"""IMU samples per /fc/imu message (50 ms at 500 Hz): one message per sample cost the loop more than the
whole rest of the log."""
FLOW_BATCH = 10
"""PX4Flow samples per /px4flow/flow message (200 ms at 50 Hz)."""


def _fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


_STATUS_FIELDS = _fields(Status)
_FLOW_FIELDS = _fields(FlowSample)
_RESULT_FIELDS = _fields(AvoidanceResult)
_UPDATE_FIELDS = _fields(UpdateStats)


def _shallow(value: Any, names: tuple[str, ...]) -> dict[str, Any]:
    """A flat dataclass's fields (scalars and tuples) as a dict: dataclasses.asdict deep-copies, 5x slower."""
    return {name: getattr(value, name) for name in names}


def imu_message(order: list[int], samples: list[ImuSample]) -> bytes:
    """A batch as one IMU_COLUMNS message (built on the writer thread)."""
    accel = np.array([s.accel_q_mps2 for s in samples], dtype=np.float64)
    gyro = np.array([s.gyro_q_radps for s in samples], dtype=np.float64)
    return IMU_COLUMNS.encode(order, [s.seq for s in samples], [s.t_fc_us for s in samples],
                              [s.t_rx_s for s in samples], accel[:, 0], accel[:, 1], accel[:, 2], gyro[:, 0],
                              gyro[:, 1], gyro[:, 2])


def imu_samples(payload: dict[str, Any]) -> list[ImuSample]:
    """The samples of one decoded /fc/imu message, in order (also of the JSON batches logs of format 2
    held: `accel_q_mps2` and `gyro_q_radps` as lists of vectors)."""
    if "accel_q_mps2" in payload:
        accel, gyro = payload["accel_q_mps2"], payload["gyro_q_radps"]
    else:
        accel, gyro = (list(zip(*(payload[axis] for axis in axes), strict=True)) for axes in _IMU_VECTORS)
    return [ImuSample(seq, t_fc_us, t_rx_s, tuple(a), tuple(g)) for seq, t_fc_us, t_rx_s, a, g
            in zip(payload["seq"], payload["t_fc_us"], payload["t_rx_s"], accel, gyro, strict=True)]


def status_payload(status: Status) -> dict[str, Any]:
    payload = _shallow(status, _STATUS_FIELDS)
    payload["failsafe_flags"] = int(status.failsafe_flags)
    return payload


def flow_payload(sample: FlowSample) -> dict[str, Any]:
    return _shallow(sample, _FLOW_FIELDS)


def flow_batch_payload(order: list[int], samples: list[FlowSample]) -> dict[str, Any]:
    return {"n": order, "samples": [flow_payload(sample) for sample in samples]}


def step_input_payload(step: PerceptionInput, depth_logged: bool) -> dict[str, Any]:
    frame = step.frame
    return {"t_s": step.t_s, "dt_s": step.dt_s,
            "frame": None if frame is None else {"index": frame.index, "t_device_us": frame.t_device_us,
                                                 "t_rx_s": frame.t_rx_s},
            "depth_logged": depth_logged, "velocity_h_mps": step.velocity_h_mps,
            "velocity_sigma_mps": step.velocity_sigma_mps, "yaw_rate_radps": step.yaw_rate_radps,
            "roll_rad": step.roll_rad, "pitch_rad": step.pitch_rad, "ground_distance_m": step.ground_distance_m,
            "command": {"velocity_h_mps": step.command.velocity_h_mps,
                        "yaw_rate_radps": step.command.yaw_rate_radps}}


def step_output_payload(output: PerceptionOutput) -> dict[str, Any]:
    return {"reference": {"velocity_h_mps": output.reference.velocity_h_mps,
                          "yaw_rate_radps": output.reference.yaw_rate_radps},
            "result": None if output.result is None else _shallow(output.result, _RESULT_FIELDS),
            "update": None if output.update is None else _shallow(output.update, _UPDATE_FIELDS),
            "collision_probability": output.collision_probability, "refused": output.refused}


def _numbered(n: int, build: Callable[..., dict[str, Any]], *args: Any) -> dict[str, Any]:
    """The payload `build(*args)` with its place `n` in the inputs' order first."""
    return {"n": n, **build(*args)}


def step_payload(n_input: int, n_output: int | None, step: PerceptionInput, depth_logged: bool,
                 output: PerceptionOutput | None) -> dict[str, Any]:
    """/perception/step: a step's input and output in one message (the writer's Python is mostly per
    message: one a step instead of two). A step the daemon stopped in has no output (None, None)."""
    return {"n": n_input, "n_output": n_output, "input": step_input_payload(step, depth_logged),
            "output": None if output is None else step_output_payload(output)}


class _EventHandler(logging.Handler):
    """Warnings and errors of the daemon's loggers, into the log (the handler only enqueues)."""

    def __init__(self, recorder: FlightRecorder):
        super().__init__(logging.WARNING)
        self._recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._recorder.write_event({"level": record.levelname, "logger": record.name,
                                        "message": record.getMessage()})
        except Exception:  # noqa: BLE001 - a log record must never break the code that logged it
            self.handleError(record)


def _recorded(method: Callable[..., None]) -> Callable[..., None]:
    """Each `on_*` method: its time on the caller's thread counted as the log's cost (`caller_cpu_s`),
    and a recording problem (a value the log cannot hold, a bug here) counted and logged once, never
    passed to the caller: the daemon calls these from its flight path (the FC link's listeners, the
    perception loop), where an exception would fail a critical task.

    Timed with the monotonic clock, an upper bound of the thread's CPU in the call (it also counts a
    preemption): time.thread_time costs 0.5 us a reading here, perf_counter 0.04, and the IMU
    listener runs 500 times a second."""

    @functools.wraps(method)
    def guarded(self: FlightRecorder, *args: Any) -> None:
        started = time.perf_counter()
        try:
            method(self, *args)
        except Exception as exc:  # noqa: BLE001 - see the docstring
            self.errors += 1
            if self.errors == 1:
                log.error("flight log: %s not recorded (%s: %s); counted from now on", method.__name__,
                          type(exc).__name__, exc)
        finally:
            self.caller_cpu_s += time.perf_counter() - started

    return guarded


class FlightRecorder:
    """`with FlightRecorder(...) as recorder:`; the daemon calls its `on_*` methods (which never raise)."""

    def __init__(self, settings: FlightLogSettings, clock: Clock, depth_every: int, config_text: str,
                 map_depth: bool = True):
        if depth_every < 0:
            raise ValueError(f"depth_every must be >= 0, got {depth_every}")
        self._clock = clock
        # Message times on the daemon's monotonic clock, shifted to the epoch once (Foxglove shows dates;
        # a wall-clock step during the flight does not bend the log's time line).
        self._offset_ns = time.time_ns() - int(clock.monotonic_s() * 1e9)
        self.writer = FlightLogWriter(settings, clock_wall_ns=self._now_ns)
        for topic, (name, description) in _TOPICS.items():
            self.writer.register_json(topic, name, _schema(name, description))
        self.writer.register_protobuf(T_IMU, IMU_COLUMNS.name, IMU_COLUMNS.descriptor)
        self.writer.attach_config(config_text)
        self._depth_every = depth_every
        self._map_depth = map_depth
        self._frames_seen = 0
        self._handler = _EventHandler(self)
        self._process_cpu0_s = time.process_time()
        self.caller_cpu_s = 0.0
        """Time the callers spent numbering and enqueueing messages (see _recorded: at least their CPU)."""
        self.errors = 0
        """Inputs or outputs that could not be recorded (see _recorded)."""
        self._n = 0
        self._imu: tuple[list[int], list[ImuSample]] = ([], [])
        self._flow: tuple[list[int], list[FlowSample]] = ([], [])
        self._step: tuple[PerceptionInput, int, bool] | None = None
        """The step in progress: its input, its input's number, whether its camera image was written."""

    def _now_ns(self) -> int:
        return self._offset_ns + int(self._clock.monotonic_s() * 1e9)

    def __enter__(self) -> FlightRecorder:
        logging.getLogger().addHandler(self._handler)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        logging.getLogger().removeHandler(self._handler)
        if self._imu[1]:
            self._flush_imu()
        if self._flow[1]:
            self._flush_flow()
        if self._step is not None:  # a step stopped before its output: its input keeps its place in the order
            step, n_input, depth_logged = self._step
            self._step = None
            self.writer.write_built(T_STEP, self._now_ns(), step_payload, n_input, None, step, depth_logged, None)
        if not self.writer.close():
            log.warning("flight log: the writer did not finish within its timeout")
        stats = self.writer.stats()
        process_cpu_s = time.process_time() - self._process_cpu0_s
        log.info("flight log closed: %d messages written, %d lost, %.1f MB in %d file(s); CPU: writer thread "
                 "%.2f s + callers %.2f s = %.1f %% of the daemon's %.2f s since the log opened",
                 stats.messages_written, stats.messages_dropped_queue_full + stats.messages_lost_write_error,
                 stats.bytes_written / 1e6, stats.files_opened, stats.worker_cpu_s, self.caller_cpu_s,
                 100.0 * self.cpu_share(), process_cpu_s)

    def write(self, topic: str, payload: dict[str, Any]) -> None:
        # encoded by the writer thread: every payload here is built fresh for the call and not kept
        self.writer.write_deferred(topic, self._now_ns(), payload)

    def _write_numbered(self, topic: str, build: Callable[..., dict[str, Any]], *args: Any) -> None:
        """The next input or output (numbered now), its payload built by the writer thread from `args`
        (frozen dataclasses): the caller only enqueues."""
        self.writer.write_built(topic, self._now_ns(), _numbered, self._next(), build, *args)

    def _next(self) -> int:
        """The next input's place in the order the daemon used its inputs (`n` in the payloads)."""
        n = self._n
        self._n += 1
        return n

    def write_event(self, payload: dict[str, Any]) -> None:
        """An event, from any thread (a worker's log record too); events take no place in the inputs' order."""
        self.write(T_EVENTS, payload)

    def _flush_imu(self) -> None:
        (order, samples), self._imu = self._imu, ([], [])
        self.writer.write_built(T_IMU, self._offset_ns + int(samples[0].t_rx_s * 1e9), imu_message, order, samples)

    def _flush_flow(self) -> None:
        (order, samples), self._flow = self._flow, ([], [])
        self.writer.write_built(T_FLOW, self._offset_ns + int(samples[0].t_rx_s * 1e9), flow_batch_payload, order,
                                samples)

    def cpu_share(self) -> float:
        """The log's CPU (its callers' enqueueing, timed on their threads, and the writer thread's) as a
        share of the whole process's CPU since the log opened."""
        process_cpu_s = time.process_time() - self._process_cpu0_s
        return (self.caller_cpu_s + self.writer.stats().worker_cpu_s) / max(process_cpu_s, 1e-9)

    @_recorded
    def on_start(self, restored: SavedOffsets | None) -> None:
        self.write(T_START, {"restored": restored is not None,
                             "gyro_offset_q_radps": None if restored is None else restored.gyro_offset_q_radps,
                             "accel_offset_q_mps2": None if restored is None else restored.accel_offset_q_mps2})

    @_recorded
    def on_imu(self, sample: ImuSample) -> None:
        order, samples = self._imu
        order.append(self._n)  # _next(), inlined: 500 calls a second
        self._n += 1
        samples.append(sample)
        if len(samples) >= IMU_BATCH:
            self._flush_imu()

    @_recorded
    def on_status(self, status: Status) -> None:
        self._write_numbered(T_STATUS, status_payload, status)

    @_recorded
    def on_flow(self, sample: FlowSample) -> None:
        self._flow[0].append(self._next())
        self._flow[1].append(sample)
        if len(self._flow[1]) >= FLOW_BATCH:
            self._flush_flow()

    @_recorded
    def on_step_input(self, step: PerceptionInput) -> None:
        depth_logged = False
        if step.frame is not None:
            depth_logged = self._depth_every > 0 and self._frames_seen % self._depth_every == 0
            self._frames_seen += 1
            if depth_logged:  # before the input that names it: the replay has it when it needs it
                self.writer.write_image(T_DEPTH, self._now_ns(), step.frame.depth_mm, "camera",
                                        step.frame.t_device_us * 1000)
        self._step = (step, self._next(), depth_logged)  # written with its output

    @_recorded
    def on_step_output(self, step: PerceptionInput, output: PerceptionOutput) -> None:
        pending, self._step = self._step, None
        if pending is None:
            return  # the recorder was attached during this step: nothing of it is in the log, nor will be
        if pending[0] is not step:
            raise RuntimeError("a perception step's output came for another step than the recorded input")
        if self._map_depth and output.map_depth_mm is not None and step.frame is not None:
            # before the step: the replay runs the step when it reaches the output, and has the image then
            self.writer.write_image(T_MAP_DEPTH, self._now_ns(), output.map_depth_mm, "camera",
                                    step.frame.t_device_us * 1000)
        self.writer.write_built(T_STEP, self._now_ns(), step_payload, pending[1], self._next(), step, pending[2],
                                output)

    @_recorded
    def on_health(self, line: str) -> None:
        self.write(T_HEALTH, {"line": line})
