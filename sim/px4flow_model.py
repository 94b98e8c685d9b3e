"""PX4Flow sensor model: integrated optical flow with integrated gyro, quality, dropouts, and sonar.

From a motion source (sim/motion.py) over an integration window it produces what the
OPTICAL_FLOW_RAD message carries. Flow is computed at 400 Hz inside the sensor and integrated
between messages; each internal frame adds pixel noise (as an angle: pixels / focal length) and
saturates at +-8.5 px. The sensor's own gyro has a small residual offset. The sonar runs at about
10 Hz with noise and 1 mm resolution, reports 0.0 outside 0.12-3.5 m, and now and then returns a
spurious echo. Seeded and deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.px4flow.flow import sensor_flow_from_body
from sim.motion import Kinematics, MotionSource

FOCAL_LENGTH_PX = 666.7
INTERNAL_RATE_HZ = 400.0
MAX_FLOW_PX_PER_FRAME = 8.5


@dataclass(frozen=True, slots=True)
class Px4FlowErrors:
    pixel_noise_px: float = 0.15
    """Per internal frame, 1 sigma."""
    gyro_noise_radps: float = 0.005
    gyro_offset_radps: tuple[float, float, float] = (0.0008, -0.0006, 0.0004)
    quality_nominal: int = 190
    quality_spread: int = 25
    dropout_probability: float = 0.02
    """Chance that a window has no good frame (integration_time_us = 0, quality 0)."""
    sonar_noise_m: float = 0.004
    sonar_outlier_probability: float = 0.01
    sonar_min_m: float = 0.12
    sonar_max_m: float = 3.5
    mount_yaw_deg: int = 0


@dataclass(frozen=True, slots=True)
class FlowWindow:
    """The OPTICAL_FLOW_RAD fields of one message."""

    time_usec: int
    integration_time_us: int
    integrated_x: float
    integrated_y: float
    integrated_xgyro: float
    integrated_ygyro: float
    integrated_zgyro: float
    temperature_cdeg: int
    quality: int
    time_delta_distance_us: int
    distance_m: float
    """Sonar range along the sensor axis; 0.0 when invalid."""


class Px4FlowModel:
    def __init__(self, motion: MotionSource, errors: Px4FlowErrors = Px4FlowErrors(), seed: int = 7):
        self.motion = motion
        self.errors = errors
        self._rng = np.random.default_rng(seed)

    def sonar(self, t_s: float) -> float:
        """A sonar range at time `t_s` (0.0 = invalid)."""
        e = self.errors
        state = self.motion.kinematics(t_s)
        true_range = state.height_m / (math.cos(state.roll_rad) * math.cos(state.pitch_rad))
        if self._rng.random() < e.sonar_outlier_probability:
            measured = self._rng.uniform(e.sonar_min_m, e.sonar_max_m)
        else:
            measured = true_range + self._rng.normal(0.0, e.sonar_noise_m)
        measured = round(measured, 3)
        return measured if e.sonar_min_m <= measured <= e.sonar_max_m else 0.0

    def _frame_rates(self, state: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """(translational + rotational flow about the sensor's x, y; body rates on the sensor axes)."""
        cr, sr = math.cos(state.roll_rad), math.sin(state.roll_rad)
        cp, sp = math.cos(state.pitch_rad), math.sin(state.pitch_rad)
        R = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
        v_q = R.T @ np.asarray(state.velocity_h_mps)
        range_m = state.height_m / (cr * cp)
        translational = sensor_flow_from_body(v_q[0] / range_m, v_q[1] / range_m, self.errors.mount_yaw_deg)
        rotation = self._sensor_axes(np.asarray(state.angular_rate_q_radps))
        return np.asarray(translational) + rotation[:2], rotation

    def window(self, t0_s: float, t1_s: float, sonar_t_s: float | None = None) -> FlowWindow:
        """Integrate flow over [t0, t1), frame by frame at 400 Hz; a sonar reading if `sonar_t_s` is given."""
        e = self.errors
        frames = max(1, round((t1_s - t0_s) * INTERNAL_RATE_HZ))
        frame_s = (t1_s - t0_s) / frames
        distance = self.sonar(sonar_t_s) if sonar_t_s is not None else 0.0
        time_usec = round(t1_s * 1e6)
        age_us = 0 if sonar_t_s is None else round((t1_s - sonar_t_s) * 1e6)
        if self._rng.random() < e.dropout_probability:
            return FlowWindow(time_usec, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 3500, 0, age_us, distance)
        limit = MAX_FLOW_PX_PER_FRAME / FOCAL_LENGTH_PX * INTERNAL_RATE_HZ
        integrated = np.zeros(2)
        gyro = np.zeros(3)
        saturated = False
        pixel_sigma = e.pixel_noise_px / FOCAL_LENGTH_PX
        offset = self._sensor_axes(np.asarray(e.gyro_offset_radps))
        for f in range(frames):
            flow_rate, rotation = self._frame_rates(self.motion.kinematics(t0_s + (f + 0.5) * frame_s))
            saturated |= bool(np.any(np.abs(flow_rate) > limit))
            integrated += np.clip(flow_rate, -limit, limit) * frame_s + self._rng.normal(0.0, pixel_sigma, 2)
            gyro += (rotation + offset) * frame_s + self._rng.normal(0.0, e.gyro_noise_radps * frame_s, 3)
        quality = int(np.clip(self._rng.normal(e.quality_nominal, e.quality_spread), 1, 255))
        if saturated:
            quality = min(quality, 20)
        return FlowWindow(time_usec, round((t1_s - t0_s) * 1e6), float(integrated[0]), float(integrated[1]),
                          float(gyro[0]), float(gyro[1]), float(gyro[2]), 3500, quality, age_us, distance)

    def _sensor_axes(self, omega_q: np.ndarray) -> np.ndarray:
        """A body vector expressed on the sensor's axes (the mounting yaw about Z_Q)."""
        yaw = math.radians(self.errors.mount_yaw_deg)
        c, s = round(math.cos(yaw)), round(math.sin(yaw))
        return np.array([c * omega_q[0] + s * omega_q[1], -s * omega_q[0] + c * omega_q[1], omega_q[2]])
