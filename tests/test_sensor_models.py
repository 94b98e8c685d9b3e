"""Sensor models and trajectories: seeded, deterministic, and physically consistent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from filters.frames import R_h_from_q
from sim import trajectory
from sim.imu_model import ImuErrorModel, ImuErrors
from sim.motion import ImuTruth


def test_imu_model_is_seeded():
    truth = ImuTruth((0.0, 0.0, -9.81), (0.0, 0.0, 0.0))
    a = [ImuErrorModel(ImuErrors(), 500, seed=5).measure(truth, 0.0) for _ in range(2)]
    b = ImuErrorModel(ImuErrors(), 500, seed=6).measure(truth, 0.0)
    assert a[0] == a[1] and b != a[0]


def test_imu_model_applies_eq3_and_vibration_only_with_motors_on():
    errors = ImuErrors(accel_noise_ug_per_rthz=0.0, gyro_noise_dps_per_rthz=0.0, vibration_noise_mps2=0.5)
    model = ImuErrorModel(errors, 500, seed=1)
    truth = ImuTruth((1.0, -2.0, -9.81), (0.1, 0.0, 0.0))
    accel, gyro = model.measure(truth, 0.0, motors_on=False)
    expected = np.array(errors.accel_scale) * [1.0, -2.0, -9.81] + np.array(errors.accel_offset_g) * 9.80665
    np.testing.assert_allclose(accel, expected, rtol=1e-12)
    np.testing.assert_allclose(gyro, np.array([0.1, 0.0, 0.0]) + errors.gyro_offset_radps, rtol=1e-12)
    vibrating, _ = model.measure(truth, 0.0, motors_on=True)
    assert not np.allclose(vibrating, expected, atol=0.01)


@pytest.mark.parametrize("profile", ["hover", "teleoperated"])
def test_trajectory_is_consistent(profile):
    truth = getattr(trajectory, profile)()
    dt = truth.t_s[1] - truth.t_s[0]
    # velocity integrates to position
    np.testing.assert_allclose(np.cumsum(truth.velocity_ned_mps, axis=0)[-1] * dt,
                               truth.position_ned_m[-1] - [0, 0, -0.08], atol=1e-9)
    # the specific force is thrust only: no component along X_Q or Y_Q in flight (thrust along -Z_Q)
    flying = truth.in_flight()
    assert np.max(np.abs(truth.specific_force_q_mps2[flying, :2])) < 0.02
    # and it equals R^T (a - g) in H
    i = int(np.argmax(np.abs(truth.accel_ned_mps2[:, 0])))
    yaw = truth.yaw_rad[i]
    a_h = np.array([[math.cos(yaw), math.sin(yaw), 0], [-math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]) @ (
        truth.accel_ned_mps2[i] - [0, 0, 9.80665])
    np.testing.assert_allclose(R_h_from_q(truth.roll_rad[i], truth.pitch_rad[i]).T @ a_h,
                               truth.specific_force_q_mps2[i], atol=1e-9)
    assert truth.height_m.min() == pytest.approx(0.08)


def test_teleoperated_profile_is_like_fig7():
    truth = trajectory.teleoperated()
    assert np.max(truth.velocity_h_mps[:, 0]) == pytest.approx(0.5, abs=0.01)
    assert np.max(np.abs(truth.velocity_h_mps[:, 1])) == pytest.approx(0.3, abs=0.01)
    assert math.degrees(truth.yaw_rad[-1]) == pytest.approx(180.0, abs=1.0)  # the u-turn


def test_tumble_holds_each_face_still():
    truth = trajectory.tumble()
    mid_holds = [truth.index_at(1.5 + k * 4.5) for k in range(7)]
    for i in mid_holds:
        assert np.linalg.norm(truth.omega_q_radps[i]) == 0.0
        assert np.linalg.norm(truth.specific_force_q_mps2[i]) == pytest.approx(9.80665)
