"""PX4Flow sensor model: integrated optical flow with integrated gyro, quality, dropouts, and sonar.

From a ground truth (sim/trajectory.py) over an integration window it produces what the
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
from sim.trajectory import Truth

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
    def __init__(self, truth: Truth, errors: Px4FlowErrors = Px4FlowErrors(), seed: int = 7):
        self.truth = truth
        self.errors = errors
        self._rng = np.random.default_rng(seed)
        self._last_sonar: tuple[float, float] | None = None

    def sonar(self, t_s: float) -> float:
        """A sonar range at time `t_s` (0.0 = invalid)."""
        e, tr = self.errors, self.truth
        i = tr.index_at(t_s)
        true_range = tr.height_m[i] / (math.cos(tr.roll_rad[i]) * math.cos(tr.pitch_rad[i]))
        if self._rng.random() < e.sonar_outlier_probability:
            measured = self._rng.uniform(e.sonar_min_m, e.sonar_max_m)
        else:
            measured = true_range + self._rng.normal(0.0, e.sonar_noise_m)
        measured = round(measured, 3)
        return measured if e.sonar_min_m <= measured <= e.sonar_max_m else 0.0

    def window(self, t0_s: float, t1_s: float, sonar_t_s: float | None = None) -> FlowWindow:
        """Integrate flow over [t0, t1) of the truth; a fresh sonar reading if `sonar_t_s` is given."""
        e, tr = self.errors, self.truth
        i0, i1 = tr.index_at(t0_s), max(tr.index_at(t1_s), tr.index_at(t0_s) + 1)
        dt = tr.t_s[1] - tr.t_s[0]
        frames = max(1, round((t1_s - t0_s) * INTERNAL_RATE_HZ))
        distance = self.sonar(sonar_t_s) if sonar_t_s is not None else 0.0
        time_usec = round(t1_s * 1e6)
        if self._rng.random() < e.dropout_probability:
            return FlowWindow(time_usec, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 3500, 0, 0, distance)
        omega = tr.omega_q_radps[i0:i1]
        cr, cp = np.cos(tr.roll_rad[i0:i1]), np.cos(tr.pitch_rad[i0:i1])
        ranges = tr.height_m[i0:i1] / (cr * cp)
        v_q = np.empty((i1 - i0, 3))
        for k, i in enumerate(range(i0, i1)):
            sr, sp = math.sin(tr.roll_rad[i]), math.sin(tr.pitch_rad[i])
            R = np.array([[cp[k], sp * sr, sp * cr[k]], [0.0, cr[k], -sr], [-sp, cp[k] * sr, cp[k] * cr[k]]])
            v_q[k] = R.T @ tr.velocity_h_mps[i]
        trans = np.array([sensor_flow_from_body(v[0] / r, v[1] / r, e.mount_yaw_deg) for v, r in zip(v_q, ranges)])
        rot_sensor = self._sensor_axes(omega)
        flow_rate = trans + rot_sensor[:, :2]
        # Saturation of the block matcher: +-8.5 px per internal frame.
        limit = MAX_FLOW_PX_PER_FRAME / FOCAL_LENGTH_PX * INTERNAL_RATE_HZ
        saturated = bool(np.any(np.abs(flow_rate) > limit))
        flow_rate = np.clip(flow_rate, -limit, limit)
        integration_s = (i1 - i0) * dt
        pixel_sigma = e.pixel_noise_px / FOCAL_LENGTH_PX * math.sqrt(frames)
        integrated = flow_rate.sum(axis=0) * dt + self._rng.normal(0.0, pixel_sigma, 2)
        gyro = (rot_sensor.sum(axis=0) * dt + np.asarray(self._sensor_axes(np.asarray([e.gyro_offset_radps]))[0]) * integration_s
                + self._rng.normal(0.0, e.gyro_noise_radps * math.sqrt(integration_s * dt), 3))
        quality = int(np.clip(self._rng.normal(e.quality_nominal, e.quality_spread), 1, 255))
        if saturated:
            quality = min(quality, 20)
        return FlowWindow(time_usec, round(integration_s * 1e6), float(integrated[0]), float(integrated[1]),
                          float(gyro[0]), float(gyro[1]), float(gyro[2]), 3500, quality,
                          0 if sonar_t_s is None else round((t1_s - sonar_t_s) * 1e6), distance)

    def _sensor_axes(self, omega_q: np.ndarray) -> np.ndarray:
        """Body rates expressed on the sensor's axes (the mounting yaw about Z_Q)."""
        yaw = math.radians(self.errors.mount_yaw_deg)
        c, s = round(math.cos(yaw)), round(math.sin(yaw))
        return np.column_stack([c * omega_q[:, 0] + s * omega_q[:, 1], -s * omega_q[:, 0] + c * omega_q[:, 1], omega_q[:, 2]])
