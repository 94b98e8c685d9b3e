"""`companiond replay LOG.mcap`: the recorded raw inputs through the same estimator, map and avoidance.

The flight log (companiond/recorder.py) holds every IMU sample, FC status and PX4Flow sample in the
order the daemon's estimator used them, and for each perception step the inputs it captured (the
estimate, the operator's command, the frame's stamps, the camera's depth image every
flight_log.depth_every frames, and with flight_log.map_depth every frame as the map read it, pooled)
followed by its outputs. The replay feeds them back in the same order, with the
recorded timestamps, to a fresh EstimationService and a fresh avoidance built by the same factory
from the recorded configuration, and compares:

- at every step input, the replayed estimate with the one the daemon captured (velocity, its
  sigma, yaw rate, roll, pitch, ground distance);
- at every step output, the replayed reference velocity, the avoidance's whole result, the map
  update's counts and the collision probability with the recorded ones;

bit for bit (both sides through the log's own JSON encoding, which keeps every float exact), and
names the first divergence. With `--config`, the inputs run through the changed configuration
instead (the replayed estimate feeds the replayed map), and the report says how the outputs moved.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companiond import recorder as topics
from companiond.config import Config
from companiond.config_files import parse_config
from companiond.estimation import EstimationService
from companiond.flightlog import LogMessage, LogReader, decode_json, encode_json, read_config, run_files
from companiond.perception import PerceptionInput, build_avoidance, perception_step
from drivers.fc.messages import FailsafeFlag, Status
from drivers.px4flow.codec import FlowSample
from drivers.xtion.frames import DepthFrame
from occupancy.avoidance import OperatorCommand

_STATE_FIELDS = ("velocity_h_mps", "velocity_sigma_mps", "yaw_rate_radps", "roll_rad", "pitch_rad",
                 "ground_distance_m")


class ReplayError(Exception):
    """The log cannot be replayed (no configuration in it, an unknown format): the message says why."""


@dataclass(frozen=True, slots=True)
class Divergence:
    """Where a replayed value first differs from the recorded one."""

    topic: str
    sequence: int
    """The writer's sequence number of the recorded message."""
    step: int
    """The perception step (0-based) it belongs to."""
    path: str
    """The field, dotted (result.velocity_h_mps[0])."""
    recorded: Any
    replayed: Any


@dataclass
class ReplayReport:
    files: list[str]
    config_source: str
    """"log" (the recorded configuration) or the --config path."""
    counts: dict[str, int] = field(default_factory=dict)
    imu_samples: int = 0
    inputs_not_replayed: int = 0
    """Inputs read after the first missing one (the batch a crash or a cut lost): not applied."""
    steps: int = 0
    steps_with_frames: int = 0
    estimates_compared: int = 0
    outputs_compared: int = 0
    steps_from_map_depth: int = 0
    """Steps whose frame is the map's pooled one (/perception/depth), not the camera's image."""
    poolings_compared: int = 0
    """Steps with both: the replay's pooling of the camera's image compared with the recorded one."""
    map_replayed: bool = True
    """False when depth frames were not all recorded (neither flight_log.map_depth nor depth_every = 1;
    or a changed configuration pools differently from the recorded one). The map and the
    avoidance still run, the missing frames as steps without a frame, so their outputs are no longer
    the daemon's: against the recording only the estimate is compared from the first missing frame on,
    and a changed configuration is compared with the recorded one replayed alike (`baseline`)."""
    map_depth_unusable: bool = False
    """The map's pooled frames were recorded for another grid than this configuration's (a changed
    occupancy.grid_width_px or camera resolution): only the camera's images could be used."""
    baseline: bool = False
    """The comparison of a changed configuration is against the recorded configuration replayed on the
    same (decimated) inputs, not against the recorded outputs."""
    first_divergence: Divergence | None = None
    estimate_diverged_steps: int = 0
    output_diverged_steps: int = 0
    truncated: bool = False
    reference_t_s: list[float] = field(default_factory=list)
    reference_recorded: list[tuple[float, float, float]] = field(default_factory=list)
    reference_replayed: list[tuple[float, float, float]] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return self.first_divergence is None and self.map_replayed and self.outputs_compared > 0


def _bits_equal(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b) or (math.isnan(a) and math.isnan(b))
    return type(a) is type(b) and a == b


def first_difference(recorded: Any, replayed: Any, path: str = "") -> tuple[str, Any, Any] | None:
    """The first field (dotted path) where two decoded JSON values differ, bit for bit; None if none."""
    if isinstance(recorded, dict) and isinstance(replayed, dict):
        for key in list(recorded) + [k for k in replayed if k not in recorded]:
            if key not in recorded or key not in replayed:
                return (f"{path}.{key}".lstrip("."), recorded.get(key), replayed.get(key))
            found = first_difference(recorded[key], replayed[key], f"{path}.{key}")
            if found is not None:
                return found
        return None
    if isinstance(recorded, list) and isinstance(replayed, list):
        if len(recorded) != len(replayed):
            return (path.lstrip("."), recorded, replayed)
        for i, (a, b) in enumerate(zip(recorded, replayed, strict=True)):
            found = first_difference(a, b, f"{path}[{i}]")
            if found is not None:
                return found
        return None
    return None if _bits_equal(recorded, replayed) else (path.lstrip("."), recorded, replayed)


def _as_logged(payload: dict[str, Any]) -> dict[str, Any]:
    """A replayed payload as the log would hold it (tuples as lists, the same float text)."""
    return decode_json(encode_json(payload))


def load_logged_config(files: Sequence[str]) -> Config:
    text = read_config(files[0])
    if text is None:
        raise ReplayError(f"{files[0]}: no configuration recorded in the log")
    try:
        return parse_config(tomllib.loads(text), f"{files[0]} (recorded configuration)")
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        raise ReplayError(f"{files[0]}: the recorded configuration does not load here: {exc}") from None


def with_overrides(config_text: str, overrides: Sequence[str], source: str) -> Config:
    """The configuration `config_text` with each "dotted.key=value" applied (value in TOML syntax:
    0.3, true, "text", [1, 2]); ConfigError (one line per problem) or ValueError for a bad override."""
    data = tomllib.loads(config_text)
    for override in overrides:
        key, sep, value = override.partition("=")
        path = [part.strip() for part in key.split(".")]
        if not sep or not all(path):
            raise ValueError(f"--set {override!r}: expected dotted.key=value, e.g. avoidance.max_speed_xy_mps=0.4")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"--set {override!r}: the value is not TOML ({exc})") from None
        section = data
        for part in path[:-1]:
            section = section.setdefault(part, {})
            if not isinstance(section, dict):
                raise ValueError(f"--set {override!r}: {part} is not a section")
        section[path[-1]] = parsed
    return parse_config(data, source)


def status_frame(p: dict[str, Any]) -> Status:
    fields = {k: v for k, v in p.items() if k != "n"}
    return Status(**{**fields, "failsafe_flags": FailsafeFlag(p["failsafe_flags"])})


def flow_sample(p: dict[str, Any]) -> FlowSample:
    rate = p["rate_q_per_s"]
    return FlowSample(**{**p, "rate_q_per_s": None if rate is None else tuple(rate)})


def _part(message: LogMessage, part: str) -> dict[str, Any]:
    """The input or the output of a /perception/step message (or a format 2 message of either, less
    its place `n`)."""
    if message.topic == topics.T_STEP:
        return message.payload[part]
    return {key: value for key, value in message.payload.items() if key != "n"}


def _messages(files: Sequence[str], report: ReplayReport) -> Iterator[LogMessage]:
    """The run's messages in file order (= the order the daemon enqueued them); a file cut short is
    read up to its last complete chunk (report.truncated)."""
    for path in files:
        with LogReader(path) as reader:
            for message in reader.messages():
                report.counts[message.topic] = report.counts.get(message.topic, 0) + 1
                yield message
            report.truncated |= bool(reader.truncated)


class Replay:
    """One pass over a run's files; `run()` returns the report."""

    def __init__(self, path: str, config: Config | None = None, config_source: str = "log",
                 use_map_depth: bool = True):
        """use_map_depth=False: the map's pooled frames are ignored (only the camera's images are used):
        the baseline of a configuration that pools differently, for which they do not fit."""
        self.files = run_files(path) or [path]
        self.config = config or load_logged_config(self.files)
        self.report = ReplayReport(self.files, config_source)
        self.compare = config is None
        self.estimation = EstimationService(self.config.estimator.to_settings(self.config.fc.imu_rate_hz), None)
        self.avoidance = build_avoidance(self.config)
        self._depth: dict[int, np.ndarray] = {}
        """The camera's images by device stamp (us), written just before the step input that uses them."""
        self._map_depth: dict[int, np.ndarray] = {}
        """The map's pooled frames by device stamp, written just before the step's output."""
        grid = self.avoidance.map.grid_camera
        self._map_depth_shape = (grid.height, grid.width)
        self._use_map_depth = use_map_depth
        self._pending: tuple[PerceptionInput, dict[str, Any] | None] | None = None
        self._next_n = 0

    def _diverged(self, message: LogMessage, found: tuple[str, Any, Any]) -> None:
        if self.report.first_divergence is None:
            path, recorded, replayed = found
            self.report.first_divergence = Divergence(message.topic, message.sequence, self.report.steps - 1, path,
                                                      recorded, replayed)

    def _step_input(self, message: LogMessage) -> None:
        """Capture the step's inputs on the replayed estimate (compared); the step runs at its output,
        when the map's pooled frame, written just before the output, has been read too."""
        p, report = _part(message, "input"), self.report
        report.steps += 1
        frame = None
        if p["frame"] is not None:
            report.steps_with_frames += 1
            depth = self._depth.pop(p["frame"]["t_device_us"], None) if p["depth_logged"] else None
            if depth is not None:
                frame = DepthFrame(depth, p["frame"]["t_device_us"], p["frame"]["t_rx_s"], p["frame"]["index"])
            # images of earlier frames no step used (a step refused them) are not needed any more
            for stale in [t for t in self._depth if t < p["frame"]["t_device_us"]]:
                del self._depth[stale]
        command = OperatorCommand(tuple(p["command"]["velocity_h_mps"]), p["command"]["yaw_rate_radps"])
        # The daemon's own capture, on the replayed estimate: with the recorded configuration that is the
        # recorded estimate (compared here); with another, it is what that configuration estimates, and
        # the map flies on it.
        step = PerceptionInput.capture(p["t_s"], p["dt_s"], frame, self.estimation.state(), command)
        if self.compare:
            report.estimates_compared += 1
            replayed = _as_logged({name: getattr(step, name) for name in _STATE_FIELDS})
            found = first_difference({name: p[name] for name in _STATE_FIELDS}, replayed)
            if found is not None:
                report.estimate_diverged_steps += 1
                self._diverged(message, (f"estimate.{found[0]}", found[1], found[2]))
        self._pending = (step, p["frame"])

    def _with_map_frame(self, step: PerceptionInput, stamps: dict[str, Any] | None
                        ) -> tuple[PerceptionInput, np.ndarray | None]:
        """The step with the frame the map read, and the recorded pooled frame to check the step's own
        pooling against (when the camera's image is the frame). The frame: the camera's image (captured
        already), else the map's pooled frame; without either (or with one pooled for another grid) a
        step without a frame, and the map is no longer the daemon's."""
        if stamps is None:
            return step, None
        t_device_us = stamps["t_device_us"]
        pooled = self._map_depth.pop(t_device_us, None)
        for stale in [t for t in self._map_depth if t < t_device_us]:
            del self._map_depth[stale]
        if pooled is not None and pooled.shape != self._map_depth_shape:
            self.report.map_depth_unusable = True
            pooled = None
        if step.frame is not None:
            return step, pooled
        if pooled is None or not self._use_map_depth:
            self.report.map_replayed = False
            return step, None
        self.report.steps_from_map_depth += 1
        # a writeable copy: the kernels are compiled for writeable frames, the reader's are read-only
        return replace(step, frame=DepthFrame(np.array(pooled), t_device_us, stamps["t_rx_s"], stamps["index"])), None

    def _step_output(self, message: LogMessage) -> None:
        report = self.report
        if self._pending is None:
            return  # the log began between a step's input and its output
        step, stamps = self._pending
        self._pending = None
        step, recorded_pooling = self._with_map_frame(step, stamps)
        output = perception_step(self.avoidance, step)
        replayed = _as_logged(topics.step_output_payload(output))
        report.reference_t_s.append(step.t_s)
        recorded = _part(message, "output")
        report.reference_recorded.append(tuple(recorded["reference"]["velocity_h_mps"]))
        report.reference_replayed.append(tuple(replayed["reference"]["velocity_h_mps"]))
        if self.compare and report.map_replayed:  # past a missing frame the map is not the daemon's
            report.outputs_compared += 1
            found = first_difference(recorded, replayed)
            if found is None and recorded_pooling is not None and output.map_depth_mm is not None:
                # the camera's image, pooled here, against the daemon's pooling of it
                report.poolings_compared += 1
                differing = int(np.count_nonzero(recorded_pooling != output.map_depth_mm))
                if differing:
                    found = ("map_depth_mm", "recorded pooled frame", f"{differing} pixels differ")
            if found is not None:
                report.output_diverged_steps += 1
                self._diverged(message, found)

    def run(self) -> ReplayReport:
        """Read the run's messages and apply its inputs in their recorded order `n` (file order differs:
        IMU and flow samples come in batches), each as soon as every input before it has been read."""
        pending: dict[int, tuple[str, Any]] = {}
        for message in _messages(self.files, self.report):
            topic, p = message.topic, message.payload
            if topic == topics.T_IMU:
                for n, sample in zip(p["n"], topics.imu_samples(p), strict=True):
                    pending[n] = ("imu", sample)
            elif topic == topics.T_FLOW:
                for n, sample in zip(p["n"], p["samples"], strict=True):
                    pending[n] = ("flow", flow_sample(sample))
            elif topic == topics.T_STATUS:
                pending[p["n"]] = ("status", status_frame(p))
            elif topic == topics.T_STEP:
                pending[p["n"]] = (topics.T_STEP_INPUT, message)
                if p["n_output"] is not None:  # None: the daemon stopped during the step
                    pending[p["n_output"]] = (topics.T_STEP_OUTPUT, message)
            elif topic in (topics.T_STEP_INPUT, topics.T_STEP_OUTPUT):  # format 2: two messages a step
                pending[p["n"]] = (topic, message)
            elif topic in (topics.T_DEPTH, topics.T_MAP_DEPTH) and message.image is not None:
                stamp = message.image_timestamp_ns
                if stamp is not None:
                    (self._depth if topic == topics.T_DEPTH else self._map_depth)[stamp // 1000] = message.image
            elif topic == topics.T_START and p["restored"]:
                self.estimation.estimator.restore_offsets(tuple(p["gyro_offset_q_radps"]),
                                                          tuple(p["accel_offset_q_mps2"]))
            while self._next_n in pending:
                self._apply(*pending.pop(self._next_n))
                self._next_n += 1
        # A log cut short (or a crash) loses the batch in progress: what follows the first missing input
        # cannot be applied in its order, and is not replayed.
        self.report.inputs_not_replayed = len(pending)
        return self.report

    def _apply(self, kind: str, item: Any) -> None:
        service = self.estimation
        if kind == "imu":
            service.on_imu(item)
            self.report.imu_samples += 1
        elif kind == "flow":
            service.on_flow(item)
        elif kind == "status":
            service.on_status(item)
        elif kind == topics.T_STEP_INPUT:
            self._step_input(item)
        else:
            self._step_output(item)


def format_report(report: ReplayReport) -> str:
    lines = [f"replay of {len(report.files)} file(s): {', '.join(report.files)}",
             f"configuration: {report.config_source}",
             "messages: " + ", ".join(f"{topic} {n}" for topic, n in sorted(report.counts.items())),
             f"IMU samples: {report.imu_samples}; perception steps: {report.steps} ({report.steps_with_frames} "
             f"with a depth frame, {report.steps_from_map_depth} of them replayed from the map's pooled frame)"]
    if report.truncated:
        lines.append(f"the log is cut short (no footer): replayed up to its last complete chunk; "
                     f"{report.inputs_not_replayed} inputs after the first lost one not replayed")
    if not report.map_replayed:
        lines.append("depth frames are missing (flight_log.map_depth off and depth_every > 1, or pooled for "
                     "another grid than this configuration's): the map and the avoidance ran without them, "
                     "so from the first of them on only the estimate is compared with the recording"
                     + ("; the changed configuration is compared with the recorded one replayed alike"
                        if report.baseline else ""))
    if report.config_source == "log":
        lines.append(f"compared bit for bit: {report.estimates_compared} estimates, {report.outputs_compared} "
                     f"step outputs, {report.poolings_compared} pooled frames; diverged: "
                     f"{report.estimate_diverged_steps} estimates, {report.output_diverged_steps} outputs")
        d = report.first_divergence
        if d is None:
            lines.append("IDENTICAL: every replayed output matches the recorded one bit for bit"
                         if report.identical else "nothing diverged, but the map was not replayed")
        else:
            lines.append(f"FIRST DIVERGENCE at step {d.step} ({d.topic}, sequence {d.sequence}): {d.path}: "
                         f"recorded {d.recorded!r}, replayed {d.replayed!r}")
    elif report.reference_recorded:
        recorded, replayed = np.asarray(report.reference_recorded), np.asarray(report.reference_replayed)
        diff = np.linalg.norm(replayed[:, :2] - recorded[:, :2], axis=1)
        speed_rec, speed_new = np.linalg.norm(recorded[:, :2], axis=1), np.linalg.norm(replayed[:, :2], axis=1)
        against = "the recorded configuration replayed alike" if report.baseline else "the recorded flight"
        lines += [f"reference velocity (horizontal) against {against} over {len(diff)} steps:",
                  f"  differs in {np.count_nonzero(diff > 1e-12)} steps; |difference| mean {diff.mean():.4f} m/s, "
                  f"p95 {np.percentile(diff, 95):.4f}, max {diff.max():.4f}",
                  f"  mean speed recorded {speed_rec.mean():.4f} m/s, replayed {speed_new.mean():.4f} m/s"]
    return "\n".join(lines)


def against_baseline(changed: ReplayReport, baseline: ReplayReport) -> ReplayReport:
    """`changed`, its references compared with the recorded configuration's replayed on the same inputs
    (a decimated log: the recorded outputs came from frames the replay does not have)."""
    if baseline.reference_t_s != changed.reference_t_s:
        raise ReplayError("the baseline replay stepped differently from the changed one (a bug)")
    changed.reference_recorded = list(baseline.reference_replayed)
    changed.baseline = True
    return changed


def main(path: str, config: Config | None, config_source: str, plot_path: str | None = None) -> int:
    """Exit 0 when identical (or, with a changed configuration, replayed); 1 on a divergence; 2 when
    the log cannot be replayed."""
    try:
        report = Replay(path, config, config_source).run()
        if config is not None and not report.map_replayed:
            baseline = Replay(path, use_map_depth=not report.map_depth_unusable).run()
            report = against_baseline(report, baseline)
    except (ReplayError, OSError, ValueError) as exc:
        print(f"companiond replay: {exc}")
        return 2
    print(format_report(report))
    if plot_path and report.reference_recorded:
        from companiond.replay_plot import write_reference_plot

        write_reference_plot(plot_path, report.reference_t_s, report.reference_recorded, report.reference_replayed)
        print(f"plot: {plot_path}")
    if config is None:
        return 0 if report.identical else 1
    return 0
