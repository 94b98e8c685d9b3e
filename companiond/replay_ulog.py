"""Replay of a PX4 flight log through the estimator: arrays in, a report out (no I/O, no clock).

`companiond/ulog_read.py` turns a ULog file into a `ReplayInput`; `replay` runs the estimator over
its IMU stream at the log's own rate, splitting the stream at every arming, flow and distance event
so that each reaches the estimator in time order, as on the vehicle; `compare` scores the estimate
against the log's own attitude (PX4's EKF, the best reference a log has) beside two baselines
computed from the same raw samples: the accelerometer's tilt alone and the gyro integrated alone.
The command (`companiond/ulog_command.py`) prints the result and draws it (`companiond/ulog_plot.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filters.estimator import Estimator, EstimatorHealth, EstimatorSettings
from filters.frames import euler_rate_matrix


@dataclass(frozen=True, slots=True)
class TimedFlags:
    """A boolean state logged now and then (vehicle_status, vehicle_land_detected)."""

    t_s: np.ndarray
    value: np.ndarray
    """(k,) bool; the first value holds from the start of the log, each one until the next."""

    def at(self, t_s: np.ndarray) -> np.ndarray:
        index = np.searchsorted(self.t_s, t_s, side="right") - 1
        return self.value[np.maximum(index, 0)]


@dataclass(frozen=True, slots=True)
class FlowSamples:
    t_s: np.ndarray
    rate_q_per_s: np.ndarray
    """(j, 2) rotation-compensated flow as v_q / range along Q x and y, 1/s (NaN: empty window)."""
    quality: np.ndarray


@dataclass(frozen=True, slots=True)
class ReplayInput:
    """What a replay takes from a log; every time in seconds from the log's start."""

    name: str
    duration_s: float
    imu_t_s: np.ndarray
    """(n,) increasing: sensor_combined's gyro time."""
    accel_q_mps2: np.ndarray
    """(n, 3) specific force in Q (FRD), at rest (0, 0, -g)."""
    gyro_q_radps: np.ndarray
    attitude_t_s: np.ndarray
    attitude_q: np.ndarray
    """(m, 4) [w, x, y, z], body -> NED: the reference."""
    attitude_stamped_at_sample: bool
    """attitude_t_s is the time of the IMU sample each estimate is for (timestamp_sample); False: the
    publication time, some milliseconds later (older logs): `compare` then fits that delay."""
    armed: TimedFlags
    landed: TimedFlags | None
    flow: FlowSamples | None = None
    range_t_s: np.ndarray | None = None
    range_m: np.ndarray | None = None
    velocity_t_s: np.ndarray | None = None
    velocity_ned_mps: np.ndarray | None = None
    """(l, 3) the log's own velocity (vehicle_local_position), NED."""
    truncated_at_s: float | None = None
    """Time of the last message read from a file that ends inside a message."""
    warnings: tuple[str, ...] = ()
    """Problems with the data itself (truncated, corrupt): also printed on stderr."""
    notes: tuple[str, ...] = ()
    """Facts that qualify the figures (starts armed, no vehicle_status)."""


@dataclass(frozen=True, slots=True)
class ReplayRun:
    """The estimate after every IMU sample, and the phase the vehicle was in."""

    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    velocity_h_mps: np.ndarray
    flight: np.ndarray
    """(n,) bool: armed and not landed (without vehicle_land_detected: armed)."""
    armings: int
    health: EstimatorHealth


def replay(log: ReplayInput, settings: EstimatorSettings) -> ReplayRun:
    """Run the estimator over the log; lift_off() at each arming, touch_down() at each disarming."""
    est = Estimator(settings)
    armed_now = bool(log.armed.value[0])
    events: list[tuple[float, int, str, int]] = []
    for change in np.flatnonzero(np.diff(log.armed.value.astype(np.int8))) + 1:
        events.append((float(log.armed.t_s[change]), 0, "arm" if log.armed.value[change] else "disarm", 0))
    if log.flow is not None:
        events += [(float(t), 1, "flow", i) for i, t in enumerate(log.flow.t_s)]
    if log.range_t_s is not None:
        events += [(float(t), 1, "range", i) for i, t in enumerate(log.range_t_s)]
    events.sort()
    if armed_now:
        est.lift_off()  # a log that starts armed has no ground phase: the gyro offsets are never averaged
    pieces, start, armings = [], 0, 0
    for t_s, _, kind, i in events + [(math.inf, 2, "end", 0)]:
        stop = int(np.searchsorted(log.imu_t_s, t_s, side="right"))
        if stop > start:
            pieces.append(est.imu_batch(log.imu_t_s[start:stop], log.accel_q_mps2[start:stop],
                                        log.gyro_q_radps[start:stop], motors_off=not armed_now))
            start = stop
        if kind == "arm" and not armed_now:
            est.lift_off()
            armed_now, armings = True, armings + 1
        elif kind == "disarm" and armed_now:
            est.touch_down()
            armed_now = False
        elif kind == "flow" and log.flow is not None:
            rate = log.flow.rate_q_per_s[i]
            est.flow(t_s, float(rate[0]), float(rate[1]), int(log.flow.quality[i]))
        elif kind == "range" and log.range_m is not None:
            est.sonar(t_s, t_s, float(log.range_m[i]))
    flight = log.armed.at(log.imu_t_s).astype(bool)
    if log.landed is not None:
        flight &= ~log.landed.at(log.imu_t_s).astype(bool)
    return ReplayRun(
        roll_rad=np.concatenate([p.roll_rad for p in pieces]),
        pitch_rad=np.concatenate([p.pitch_rad for p in pieces]),
        velocity_h_mps=np.concatenate([p.velocity_h_mps for p in pieces]),
        flight=flight, armings=armings, health=est.health(float(log.imu_t_s[-1])))


# ---------------------------------------------------------------------------------------- geometry

def wrap_pi(angle_rad: np.ndarray) -> np.ndarray:
    """Into (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle_rad, 2.0 * np.pi)


def euler_from_quaternion(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ZYX Euler angles (roll, pitch, yaw) of body -> NED quaternions [w, x, y, z], as PX4 computes them."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def accel_tilt(accel_q_mps2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch of the specific force alone (10) with a_q = 0: right only when not accelerating."""
    ax, ay, az = accel_q_mps2[:, 0], accel_q_mps2[:, 1], accel_q_mps2[:, 2]
    return np.arctan2(-ay, -az), np.arctan2(ax, np.hypot(ay, az))


def integrate_gyro(t_s: np.ndarray, gyro_q_radps: np.ndarray, start: int, roll0_rad: float,
                   pitch0_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch from sample `start` on by Euler-rate integration (7)-(8) of the raw gyro (NaN before)."""
    roll, pitch = np.full(len(t_s), np.nan), np.full(len(t_s), np.nan)
    r, p = roll0_rad, pitch0_rad
    roll[start], pitch[start] = r, p
    dt = np.diff(t_s, prepend=t_s[0])
    for i in range(start + 1, len(t_s)):  # sequential by nature
        rates = euler_rate_matrix(r, p) @ gyro_q_radps[i]
        r, p = r + dt[i] * rates[0], p + dt[i] * rates[1]
        roll[i], pitch[i] = r, p
    return roll, pitch


# ---------------------------------------------------------------------------------------- report

@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Of estimate minus reference, in the unit its field names."""

    samples: int
    rms: float
    max_abs: float
    mean: float


@dataclass(frozen=True, slots=True)
class AttitudeErrors:
    roll_deg: ErrorStats | None
    """None when the phase has no sample."""
    pitch_deg: ErrorStats | None


@dataclass(frozen=True, slots=True)
class PhaseReport:
    phase: str
    """"all", "ground" (disarmed, or landed) or "flight" (armed and not landed)."""
    samples: int
    """vehicle_attitude timestamps compared."""
    estimator: AttitudeErrors
    accel_tilt: AttitudeErrors
    gyro_integration: AttitudeErrors
    velocity_h_mps: tuple[ErrorStats | None, ErrorStats | None, ErrorStats | None] | None
    """x, y, z in H against vehicle_local_position; None without flow to estimate it from."""


@dataclass(frozen=True, slots=True)
class ReplayReport:
    log_name: str
    duration_s: float
    imu_samples: int
    imu_rate_hz: float
    """From the median step."""
    imu_gaps: int
    """Steps longer than 1.5 median steps."""
    largest_imu_step_s: float
    starts_armed: bool
    armings: int
    attitude_delay_s: float
    """Subtracted from vehicle_attitude's time stamps before comparing: 0 where the log has
    timestamp_sample, else the best fit in [0, MAX_ATTITUDE_DELAY_S]."""
    truncated_at_s: float | None
    phases: tuple[PhaseReport, ...]
    velocity_note: str | None
    """Why there is no velocity comparison, if there is none."""
    health: EstimatorHealth
    warnings: tuple[str, ...]
    notes: tuple[str, ...]


def error_stats(error: np.ndarray) -> ErrorStats | None:
    if error.size == 0:
        return None
    return ErrorStats(int(error.size), float(np.sqrt(np.mean(error ** 2))), float(np.max(np.abs(error))),
                      float(np.mean(error)))


def imu_rate_hz(t_s: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t_s)))


MAX_ATTITUDE_DELAY_S = 0.02
"""Longest publication delay of vehicle_attitude fitted in a log without timestamp_sample."""


def _at(t_s: np.ndarray, angle_rad: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """The angle interpolated at `at_s` (through +-pi without a jump)."""
    return wrap_pi(np.interp(at_s, t_s, np.unwrap(angle_rad)))


def attitude_delay_s(log: ReplayInput, run: ReplayRun) -> float:
    """The delay of the log's attitude time stamps behind the IMU samples they are for: 0 when stamped
    at the sample, else the 1 ms step in [0, MAX_ATTITUDE_DELAY_S] that fits the estimate best. In
    sample.ulg (no timestamp_sample) it is 8 ms; at 3 rad/s that alone was 0.3 degrees of "error"."""
    if log.attitude_stamped_at_sample:
        return 0.0
    t = log.imu_t_s
    ref_roll, ref_pitch, _ = euler_from_quaternion(log.attitude_q)
    best, best_cost = 0.0, math.inf
    for delay in np.arange(0.0, MAX_ATTITUDE_DELAY_S + 1e-9, 0.001):
        at = log.attitude_t_s - delay
        ok = (at >= t[0]) & (at <= t[-1])
        cost = float(np.mean(wrap_pi(_at(t, run.roll_rad, at[ok]) - ref_roll[ok]) ** 2
                             + wrap_pi(_at(t, run.pitch_rad, at[ok]) - ref_pitch[ok]) ** 2)) if ok.any() else math.inf
        if cost < best_cost:
            best, best_cost = float(delay), cost
    return best


def compare(log: ReplayInput, run: ReplayRun) -> ReplayReport:
    """Errors at every vehicle_attitude time within the IMU stream (the estimate interpolated there; the
    baselines at the last sample at or before it), per phase, for the estimator and both baselines."""
    t = log.imu_t_s
    delay = attitude_delay_s(log, run)
    at = log.attitude_t_s - delay
    inside = (at >= t[0]) & (at <= t[-1])
    if not inside.any():
        raise ValueError("no vehicle_attitude sample within the IMU stream: nothing to compare")
    index = np.searchsorted(t, at[inside], side="right") - 1
    ref_roll, ref_pitch, _ = euler_from_quaternion(log.attitude_q[inside])
    tilt_roll, tilt_pitch = accel_tilt(log.accel_q_mps2[index])
    gyro_roll, gyro_pitch = integrate_gyro(t, log.gyro_q_radps, int(index[0]), float(ref_roll[0]),
                                           float(ref_pitch[0]))
    sources = {"estimator": (_at(t, run.roll_rad, at[inside]), _at(t, run.pitch_rad, at[inside])),
               "accel_tilt": (tilt_roll, tilt_pitch), "gyro_integration": (gyro_roll[index], gyro_pitch[index])}
    errors = {name: (np.degrees(wrap_pi(r - ref_roll)), np.degrees(wrap_pi(p - ref_pitch)))
              for name, (r, p) in sources.items()}
    velocity_error, velocity_flight, note = _velocity_errors(log, run)
    attitude_masks = _phase_masks(run.flight[index])
    velocity_masks = None if velocity_flight is None else _phase_masks(velocity_flight)
    phases = []
    for phase, mask in attitude_masks.items():
        by_source = {name: AttitudeErrors(error_stats(r[mask]), error_stats(p[mask]))
                     for name, (r, p) in errors.items()}
        velocity = None
        if velocity_error is not None and velocity_masks is not None:
            x, y, z = (error_stats(velocity_error[velocity_masks[phase], axis]) for axis in range(3))
            velocity = (x, y, z)
        phases.append(PhaseReport(phase, int(mask.sum()), by_source["estimator"], by_source["accel_tilt"],
                                  by_source["gyro_integration"], velocity))
    steps = np.diff(t)
    return ReplayReport(
        log_name=log.name, duration_s=log.duration_s, imu_samples=len(t), imu_rate_hz=imu_rate_hz(t),
        imu_gaps=int(np.sum(steps > 1.5 * np.median(steps))), largest_imu_step_s=float(steps.max()),
        starts_armed=bool(log.armed.value[0]), armings=run.armings, attitude_delay_s=delay,
        truncated_at_s=log.truncated_at_s,
        phases=tuple(phases), velocity_note=note, health=run.health, warnings=log.warnings,
        notes=log.notes)


def _phase_masks(flight: np.ndarray) -> dict[str, np.ndarray]:
    return {"all": np.ones_like(flight), "ground": ~flight, "flight": flight}


def _velocity_errors(log: ReplayInput, run: ReplayRun) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """Estimate minus the log's velocity rotated into H (yaw of the log's attitude), and the flight mask."""
    if log.flow is None or log.range_t_s is None:
        return None, None, "the log has no optical flow / distance sensor"
    if log.velocity_t_s is None or log.velocity_ned_mps is None:
        return None, None, "the log has no vehicle_local_position velocity to compare with"
    t = log.imu_t_s
    inside = (log.velocity_t_s >= max(t[0], log.attitude_t_s[0])) & (log.velocity_t_s <= t[-1])
    times = log.velocity_t_s[inside]
    if times.size == 0:
        return None, None, "no vehicle_local_position velocity within the IMU stream"
    index = np.searchsorted(t, times, side="right") - 1
    _, _, yaw = euler_from_quaternion(log.attitude_q[np.searchsorted(log.attitude_t_s, times, side="right") - 1])
    v = log.velocity_ned_mps[inside]
    c, s = np.cos(yaw), np.sin(yaw)
    v_h = np.column_stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]])
    return run.velocity_h_mps[index] - v_h, run.flight[index], None
