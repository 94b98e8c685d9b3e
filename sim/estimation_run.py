"""Fly the estimator through the sensor models on a ground-truth trajectory, without any I/O.

Used by the accuracy benchmark and the tests: the IMU (model (3)-(4), quantised like the FC
protocol), the PX4Flow (integrated flow + gyro, quality, dropouts) and the sonar feed an Estimator
exactly as the daemon would, with lift-off and touch-down at the profile's phases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.fc.protocol import ACCEL_MPS2_PER_LSB, GYRO_RADPS_PER_LSB
from drivers.px4flow.flow import body_flow_rates
from filters.estimator import Estimator, EstimatorSettings
from sim.imu_model import TABLE_I_ACCEL_OFFSET_G, TABLE_I_ACCEL_SCALE, ImuErrorModel, ImuErrors
from sim.motion import ImuTruth, Playback, Vector3
from sim.px4flow_model import Px4FlowErrors, Px4FlowModel
from sim.trajectory import Truth

# Paper Table I with a small drift since calibration (the paper's motivation for (19)).
DRIFTED_IMU = ImuErrors(accel_offset_g=(0.0028 + 0.002, 0.0096 - 0.003, 0.0517 + 0.006),
                        vibration_amplitude_mps2=0.4, vibration_noise_mps2=0.3)


def _quantised(v: Vector3, lsb: float) -> Vector3:
    """`v` rounded to whole multiples of `lsb`, as the FC protocol's integer fields carry it."""
    x, y, z = v
    return round(x / lsb) * lsb, round(y / lsb) * lsb, round(z / lsb) * lsb


@dataclass(frozen=True)
class EstimationRun:
    truth: Truth
    t_s: np.ndarray
    velocity_h_mps: np.ndarray
    ground_distance_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    estimator: Estimator

    def velocity_error(self) -> np.ndarray:
        return self.velocity_h_mps - self.truth.velocity_h_mps

    def attitude_error_rad(self) -> np.ndarray:
        return np.column_stack([self.roll_rad - self.truth.roll_rad, self.pitch_rad - self.truth.pitch_rad])


CALIBRATED = EstimatorSettings(accel_scale=TABLE_I_ACCEL_SCALE, accel_offset_g=TABLE_I_ACCEL_OFFSET_G)
"""The estimator as configured for the simulated board: its calibration is Table I (what `companiond
calibrate accel` finds for it), the drift since then is left for (19)."""


def fly(truth: Truth, settings: EstimatorSettings = CALIBRATED, imu_errors: ImuErrors = DRIFTED_IMU,
        flow_errors: Px4FlowErrors = Px4FlowErrors(), flow_rate_hz: float = 50.0, sonar_rate_hz: float = 10.0,
        seed: int = 1) -> EstimationRun:
    rate_hz = 1.0 / (truth.t_s[1] - truth.t_s[0])
    imu = ImuErrorModel(imu_errors, rate_hz, seed)
    flow = Px4FlowModel(Playback(truth), flow_errors, seed + 1000)
    estimator = Estimator(settings)
    n = len(truth.t_s)
    velocity = np.empty((n, 3))
    distance = np.empty(n)
    attitude = np.empty((n, 2))
    flow_period = round(rate_hz / flow_rate_hz)
    sonar_period = round(rate_hz / sonar_rate_hz)
    flown = False
    for i in range(n):
        t = float(truth.t_s[i])
        on_ground = truth.on_ground(t)
        if not on_ground and estimator.on_ground:
            estimator.lift_off()
            flown = True
        elif on_ground and not estimator.on_ground and flown:
            estimator.touch_down()
        motors_on = not truth.motors_off(t)
        accel, gyro = imu.measure(ImuTruth(tuple(truth.specific_force_q_mps2[i]), tuple(truth.omega_q_radps[i])),
                                  t, motors_on)
        accel = _quantised(accel, ACCEL_MPS2_PER_LSB)
        gyro = _quantised(gyro, GYRO_RADPS_PER_LSB)
        estimator.imu(t, t, accel, gyro, motors_off=not motors_on)
        if i and i % flow_period == 0:
            with_sonar = i % sonar_period == 0
            window = flow.window(t - flow_period / rate_hz, t, t if with_sonar else None)
            rates = body_flow_rates(window.integrated_x, window.integrated_y, window.integrated_xgyro,
                                    window.integrated_ygyro, window.integration_time_us, flow_errors.mount_yaw_deg)
            if rates is not None:
                estimator.flow(t, rates[0], rates[1], window.quality)
            if with_sonar:
                estimator.sonar(t, t, window.distance_m)
        state = estimator.state()
        velocity[i] = state.velocity_h_mps
        distance[i] = state.ground_distance_m
        attitude[i] = state.roll_rad, state.pitch_rad
    return EstimationRun(truth, truth.t_s, velocity, distance, attitude[:, 0], attitude[:, 1], estimator)


def accuracy(run: EstimationRun) -> dict[str, float]:
    """Error statistics over the flight phase, in the benchmark's keys."""
    mask = run.truth.in_flight()
    error = run.velocity_error()[mask]
    attitude = run.attitude_error_rad()[mask]
    out = {}
    for axis, name in enumerate("xyz"):
        out[f"velocity_error_mean_{name}"] = float(np.mean(error[:, axis]))
        out[f"velocity_error_std_{name}"] = float(np.std(error[:, axis]))
    out["attitude_error_rms_deg"] = math.degrees(float(np.sqrt(np.mean(attitude ** 2))))
    return out
