"""Reading a PX4 ULog into a `ReplayInput`: the file edge of `companiond replay-ulog`.

pyulog (the optional extra `companiond[ulog]`) parses the file. It is lenient by design: a log cut
short (power lost in flight, a copy interrupted) parses without complaint up to the cut, so
`incomplete_message_at` walks the message headers itself to tell a truncated file from a complete
one. A truncated log is still replayed, with a warning, as long as enough of it is left.

Topics, as PX4 names them: sensor_combined (IMU), vehicle_attitude (the reference), vehicle_status
(arming_state 2 = armed; actuator_armed.armed only in a log without it), vehicle_land_detected
(landed), and for velocity optical_flow (older PX4:
integrals as MAVLink OPTICAL_FLOW_RAD) or vehicle_optical_flow (newer), distance_sensor and
vehicle_local_position.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from companiond.replay_ulog import FlowSamples, ReplayInput, TimedFlags
from drivers.px4flow.flow import body_flow_rates

EX_DATAERR = 65
EX_NOINPUT = 66
EX_UNAVAILABLE = 69
"""sysexits.h: bad data, no input file, a needed component (pyulog) missing."""

MIN_IMU_SAMPLES = 100
MIN_ATTITUDE_SAMPLES = 10
TOPICS = ["sensor_combined", "vehicle_attitude", "vehicle_status", "actuator_armed", "vehicle_land_detected",
          "optical_flow", "vehicle_optical_flow", "distance_sensor", "vehicle_local_position"]
ARMING_STATE_ARMED = 2
DOWNWARD_FACING = 25
"""distance_sensor.orientation of a range finder looking down (ROTATION_DOWNWARD_FACING)."""
_HEADER_BYTES = 16


class LogError(Exception):
    """The log cannot be replayed; `exit_code` is the sysexits code, the message one line."""

    def __init__(self, exit_code: int, message: str):
        super().__init__(message)
        self.exit_code = exit_code


def incomplete_message_at(data: bytes | mmap.mmap) -> int | None:
    """Offset of a last message that the end of the file cuts short; None if the file ends between two.

    ULog messages are [uint16 size][uint8 type][size bytes] after the 16-byte file header.
    """
    offset, end, size_at = _HEADER_BYTES, len(data), struct.Struct("<H").unpack_from
    while offset + 3 <= end:
        following = offset + 3 + size_at(data, offset)[0]
        if following > end:
            return offset
        offset = following
    return offset if offset < end else None


def flow_rates_q(pixel_x_rad: np.ndarray, pixel_y_rad: np.ndarray, gyro_x_rad: np.ndarray,
                 gyro_y_rad: np.ndarray, integration_us: np.ndarray) -> np.ndarray:
    """(j, 2) v_q / range from PX4 flow integrals (body axes already: mount yaw 0, not compensated);
    NaN for a window without data."""
    rates = np.full((len(pixel_x_rad), 2), np.nan)
    for i in range(len(pixel_x_rad)):
        rate = body_flow_rates(float(pixel_x_rad[i]), float(pixel_y_rad[i]), float(gyro_x_rad[i]),
                               float(gyro_y_rad[i]), int(integration_us[i]))
        if rate is not None:
            rates[i] = rate
    return rates


def read_ulog(path: str) -> ReplayInput:
    """The replay's input from the file at `path`; LogError (exit code + one line) when it cannot be had."""
    name = os.path.basename(path)
    ulog, cut_at = _parse(path, name)
    log = _Log(ulog, name)
    if cut_at is not None and not ulog.has_data_appended:  # appended data would make the walk meaningless
        log.truncated_at_s = log.seconds_of(int(ulog.last_timestamp))
        log.warnings.append(f"truncated at {log.truncated_at_s:.1f} s (the file ends inside a message, at byte "
                            f"{cut_at}): replayed up to there")
    if ulog.file_corruption:
        log.warnings.append("corrupt data inside the log: pyulog skipped it and read on")
    try:
        return log.to_input()
    except KeyError as exc:  # a topic logged without a field this reader needs: a PX4 version it does not know
        raise log.error(f"a logged topic lacks the field {exc}") from None


def _parse(path: str, name: str) -> tuple[Any, int | None]:
    """pyulog's ULog of the file and where a message cut short by the end of the file starts, if one is."""
    try:
        with open(path, "rb") as handle:
            cut_at = None
            if os.fstat(handle.fileno()).st_size >= _HEADER_BYTES:  # shorter: pyulog says it is no ULog
                with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    cut_at = incomplete_message_at(data)
    except OSError as exc:
        raise LogError(EX_NOINPUT, f"{path}: cannot open: {exc.strerror or exc}") from None
    try:
        from pyulog import ULog
    except ImportError:
        raise LogError(EX_UNAVAILABLE, "reading ULog files needs pyulog: pip install 'companiond[ulog]'") from None
    try:
        # pyulog prints its warnings on stdout, which --json keeps for the one JSON object.
        with contextlib.redirect_stdout(io.StringIO()):
            return ULog(path, TOPICS), cut_at
    except Exception as exc:  # a third-party parser fed untrusted bytes: any failure means "not a usable ULog"
        raise LogError(EX_DATAERR, f"{name}: not a ULog file, or unreadable ({exc})") from None


class _Log:
    """One parsed log: its topics by name, times in seconds from its start, what was noticed on the way."""

    def __init__(self, ulog: Any, name: str):
        self.ulog, self.name, self.start_us = ulog, name, int(ulog.start_timestamp)
        self.truncated_at_s: float | None = None
        self.warnings: list[str] = []
        self.notes: list[str] = []

    def topic(self, name: str) -> dict[str, np.ndarray] | None:
        """The first instance (of distance_sensor: the first looking down); None if never logged."""
        found = [d for d in self.ulog.data_list if d.name == name]
        if name == "distance_sensor":
            found.sort(key=lambda d: int(d.data.get("orientation", [DOWNWARD_FACING])[0]) != DOWNWARD_FACING)
        return found[0].data if found else None

    def seconds_of(self, timestamp_us: int) -> float:
        return (timestamp_us - self.start_us) * 1e-6

    def seconds(self, fields: dict[str, np.ndarray]) -> np.ndarray:
        return (fields["timestamp"].astype(np.int64) - self.start_us) * 1e-6

    def error(self, what: str) -> LogError:
        cut = f" (truncated at {self.truncated_at_s:.1f} s)" if self.truncated_at_s is not None else ""
        return LogError(EX_DATAERR, f"{self.name}: {what}{cut}")

    def to_input(self) -> ReplayInput:
        imu, attitude = self.topic("sensor_combined"), self.topic("vehicle_attitude")
        if imu is None:
            raise self.error("no sensor_combined: nothing to replay")
        if attitude is None:
            raise self.error("no vehicle_attitude: the estimate cannot be compared")
        imu_t = self.seconds(imu)
        if np.any(np.diff(imu_t) < 0):
            self.warnings.append("sensor_combined timestamps out of order: sorted")
        order = np.argsort(imu_t, kind="stable")
        imu_t = imu_t[order]
        # PX4 stamps an estimate with its publication time; newer logs also carry the time of the IMU
        # sample it is the estimate for (timestamp_sample), which is the one to compare at.
        stamped_at_sample = "timestamp_sample" in attitude
        attitude_t = self.seconds({"timestamp": attitude["timestamp_sample"]} if stamped_at_sample else attitude)
        if len(imu_t) < MIN_IMU_SAMPLES or np.median(np.diff(imu_t)) <= 0.0:
            raise self.error(f"too few IMU samples ({len(imu_t)}; at least {MIN_IMU_SAMPLES} needed)")
        compared = np.count_nonzero((attitude_t >= imu_t[0]) & (attitude_t <= imu_t[-1]))
        if compared < MIN_ATTITUDE_SAMPLES:
            raise self.error(f"too few vehicle_attitude samples within the IMU stream ({compared}; at least "
                             f"{MIN_ATTITUDE_SAMPLES} needed)")
        armed = self._armed()
        land = self.topic("vehicle_land_detected")
        distance = self.topic("distance_sensor")
        velocity_t, velocity = self._velocity()
        return ReplayInput(
            name=self.name, duration_s=self.seconds_of(int(self.ulog.last_timestamp)),
            imu_t_s=imu_t, accel_q_mps2=_columns(imu, "accelerometer_m_s2", 3)[order],
            gyro_q_radps=_columns(imu, "gyro_rad", 3)[order],
            attitude_t_s=attitude_t, attitude_q=_columns(attitude, "q", 4),
            attitude_stamped_at_sample=stamped_at_sample, armed=armed,
            landed=None if land is None else TimedFlags(self.seconds(land), land["landed"].astype(bool)),
            flow=_flow(self.topic("vehicle_optical_flow"), self.topic("optical_flow"), self.seconds, imu_t,
                       _columns(imu, "gyro_rad", 3)[order]),
            range_t_s=None if distance is None else self.seconds(distance),
            range_m=None if distance is None else _distances(distance),
            velocity_t_s=velocity_t, velocity_ned_mps=velocity, truncated_at_s=self.truncated_at_s,
            warnings=tuple(self.warnings), notes=tuple(self.notes))

    def _armed(self) -> TimedFlags:
        status, actuators = self.topic("vehicle_status"), self.topic("actuator_armed")
        if status is not None:
            armed = TimedFlags(self.seconds(status), status["arming_state"] == ARMING_STATE_ARMED)
        elif actuators is not None:
            self.notes.append("no vehicle_status: armed as actuator_armed says")
            armed = TimedFlags(self.seconds(actuators), actuators["armed"].astype(bool))
        else:
            self.notes.append("no vehicle_status: treated as disarmed throughout")
            armed = TimedFlags(np.zeros(1), np.zeros(1, dtype=bool))
        if bool(armed.value[0]):
            self.notes.append("the log starts armed: no ground phase, so the gyro offsets were never averaged")
        return armed

    def _velocity(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """vehicle_local_position's velocity (NED) where PX4 marked it valid."""
        position = self.topic("vehicle_local_position")
        if position is None:
            return None, None
        valid = np.ones(len(position["timestamp"]), dtype=bool)
        for flag in ("v_xy_valid", "v_z_valid"):
            if flag in position:
                valid &= position[flag].astype(bool)
        velocity = np.column_stack([position[axis][valid].astype(np.float64) for axis in ("vx", "vy", "vz")])
        return self.seconds(position)[valid], velocity


def _columns(fields: dict[str, np.ndarray], name: str, n: int) -> np.ndarray:
    return np.column_stack([fields[f"{name}[{i}]"].astype(np.float64) for i in range(n)])


def _distances(distance: dict[str, np.ndarray]) -> np.ndarray:
    """current_distance, with readings PX4 marks invalid (signal_quality 0) as 0.0: the estimator counts them."""
    out = distance["current_distance"].astype(np.float64)
    if "signal_quality" in distance:
        out[distance["signal_quality"] == 0] = 0.0
    return out


def _imu_delta_angle(imu_t_s: np.ndarray, gyro_q_radps: np.ndarray, end_s: np.ndarray,
                     span_s: np.ndarray) -> np.ndarray:
    """(j, 2) the IMU's own rotation about x and y over each window [end - span, end]."""
    turned = np.vstack([np.zeros((1, 2)), np.cumsum(gyro_q_radps[1:, :2] * np.diff(imu_t_s)[:, None], axis=0)])
    return np.column_stack([np.interp(end_s, imu_t_s, turned[:, axis]) - np.interp(end_s - span_s, imu_t_s,
                                                                                   turned[:, axis])
                            for axis in range(2)])


def _flow(newer: dict[str, np.ndarray] | None, older: dict[str, np.ndarray] | None,
          seconds: Callable[[dict[str, np.ndarray]], np.ndarray], imu_t_s: np.ndarray,
          gyro_q_radps: np.ndarray) -> FlowSamples | None:
    """vehicle_optical_flow (PX4 >= 1.13) if logged, else optical_flow; same sign conventions.
    vehicle_optical_flow's delta_angle is NaN for a sensor without a gyro: the IMU's rotation over the
    window takes its place (as PX4 itself does)."""
    if newer is not None:
        t_s, span_s = seconds(newer), newer["integration_timespan_us"].astype(np.float64) * 1e-6
        delta = np.column_stack([newer["delta_angle[0]"], newer["delta_angle[1]"]]).astype(np.float64)
        missing = ~np.isfinite(delta).all(axis=1)
        if missing.any():
            delta[missing] = _imu_delta_angle(imu_t_s, gyro_q_radps, t_s[missing], span_s[missing])
        rates = flow_rates_q(newer["pixel_flow[0]"], newer["pixel_flow[1]"], delta[:, 0], delta[:, 1],
                             newer["integration_timespan_us"])
        return FlowSamples(t_s, rates, newer["quality"].astype(np.int64))
    if older is not None:
        rates = flow_rates_q(older["pixel_flow_x_integral"], older["pixel_flow_y_integral"],
                             older["gyro_x_rate_integral"], older["gyro_y_rate_integral"],
                             older["integration_timespan"])
        return FlowSamples(seconds(older), rates, older["quality"].astype(np.int64))
    return None
