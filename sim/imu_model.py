"""IMU error model of paper eqs. (3)-(4): measured = scale * (true + noise) + offset.

Seeded and deterministic. Noise is white with the given spectral density, sampled at the IMU rate
(sigma = density * sqrt(rate / 2)); optional sinusoidal vibration stands in for the rotors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.fc.messages import STANDARD_GRAVITY_MPS2
from sim.motion import ImuTruth, Vector3

TABLE_I_ACCEL_SCALE: Vector3 = (0.9963, 1.0053, 1.0098)
"""Paper Table I, b_as (dimensionless)."""
TABLE_I_ACCEL_OFFSET_G: Vector3 = (0.0028, 0.0096, 0.0517)
"""Paper Table I, b_ao, read as units of g (the fit is made against |g| = 1; 0.05 g is within the
MPU-6000's +-80 mg zero-g tolerance)."""


@dataclass(frozen=True, slots=True)
class ImuErrors:
    """Biases and noise of one simulated IMU."""

    accel_scale: Vector3 = TABLE_I_ACCEL_SCALE
    accel_offset_g: Vector3 = TABLE_I_ACCEL_OFFSET_G
    gyro_scale: Vector3 = (1.0, 1.0, 1.0)
    gyro_offset_radps: Vector3 = (0.0157, -0.0227, 0.0070)
    """About (0.9, -1.3, 0.4) deg/s: well inside the +-20 deg/s zero-rate tolerance."""
    accel_noise_ug_per_rthz: float = 400.0
    gyro_noise_dps_per_rthz: float = 0.005
    vibration_amplitude_mps2: float = 0.0
    """Rotor vibration (motors on only): sinusoids near the blade-pass frequency ..."""
    vibration_frequency_hz: float = 87.0
    vibration_noise_mps2: float = 0.0
    """... and broadband, 1 sigma per sample (motors on only)."""


class ImuErrorModel:
    """Turns ImuTruth into measurements, sample by sample (block-generated noise for speed)."""

    _BLOCK = 512

    def __init__(self, errors: ImuErrors, rate_hz: float, seed: int):
        self.errors = errors
        self._rng = np.random.default_rng(seed)
        bandwidth = math.sqrt(rate_hz / 2.0)
        self._sigma_accel = errors.accel_noise_ug_per_rthz * 1e-6 * STANDARD_GRAVITY_MPS2 * bandwidth
        self._sigma_gyro = math.radians(errors.gyro_noise_dps_per_rthz) * bandwidth
        self._accel_scale = np.asarray(errors.accel_scale)
        self._accel_offset = np.asarray(errors.accel_offset_g) * STANDARD_GRAVITY_MPS2
        self._gyro_scale = np.asarray(errors.gyro_scale)
        self._gyro_offset = np.asarray(errors.gyro_offset_radps)
        self._noise = np.empty((0, 6))
        self._next = 0

    def _draw(self) -> np.ndarray:
        if self._next >= len(self._noise):
            self._noise = self._rng.standard_normal((self._BLOCK, 6))
            self._noise[:, :3] *= self._sigma_accel
            self._noise[:, 3:] *= self._sigma_gyro
            self._next = 0
        row = self._noise[self._next]
        self._next += 1
        return row

    def measure(self, truth: ImuTruth, t_s: float, motors_on: bool = False) -> tuple[Vector3, Vector3]:
        """(accelerometer, gyroscope) readings in Q for the true motion at time `t_s`."""
        noise = self._draw()
        accel = np.asarray(truth.specific_force_q_mps2) + noise[:3]
        errors = self.errors
        if motors_on and (errors.vibration_amplitude_mps2 or errors.vibration_noise_mps2):
            phase = 2.0 * math.pi * errors.vibration_frequency_hz * t_s
            accel = accel + errors.vibration_amplitude_mps2 * np.array(
                [math.sin(phase), math.cos(1.3 * phase), math.sin(0.7 * phase)])
            accel = accel + self._rng.normal(0.0, errors.vibration_noise_mps2, 3)
        accel = self._accel_scale * accel + self._accel_offset
        gyro = self._gyro_scale * (np.asarray(truth.angular_rate_q_radps) + noise[3:]) + self._gyro_offset
        return (float(accel[0]), float(accel[1]), float(accel[2])), (float(gyro[0]), float(gyro[1]), float(gyro[2]))
