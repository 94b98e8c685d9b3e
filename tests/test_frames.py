"""Every frame conversion of filters/frames.py against an independent construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from filters import frames


def test_basic_rotations_are_right_handed():
    np.testing.assert_allclose(frames.rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(frames.rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(frames.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_ned_nwu_flip_is_its_own_inverse():
    np.testing.assert_allclose(frames.R_ned_from_nwu @ frames.R_ned_from_nwu, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(frames.R_ned_from_nwu @ [1, 1, 1], [1, -1, -1], atol=1e-15)


def test_paper_eq1_world_rotation_reduces_to_yaw_and_flip():
    R = frames.R_nwu_from_q(0.0, 0.0, 0.3)
    np.testing.assert_allclose(R, frames.R_ned_from_nwu @ frames.rot_z(0.3), atol=1e-15)


@pytest.mark.parametrize("roll, pitch", [(0.1, -0.2), (-0.4, 0.3), (0.0, 0.0)])
def test_still_accelerometer_reading_matches_eq9_and_inverts_with_eq10(roll, pitch):
    f = frames.gravity_specific_force_q(roll, pitch, 9.81)
    # independent construction: specific force = -R_q_from_h g_h with g_h = (0, 0, g) (NED)
    expected = -frames.R_h_from_q(roll, pitch).T @ np.array([0.0, 0.0, 9.81])
    np.testing.assert_allclose(f, expected, atol=1e-12)
    assert frames.tilt_from_specific_force(f) == pytest.approx((roll, pitch), abs=1e-12)


def test_euler_rate_matrix_inverts():
    rng = np.random.default_rng(1)
    for _ in range(20):
        roll, pitch = rng.uniform(-1, 1, 2)
        rates = rng.normal(size=3)
        omega = frames.body_rates_from_euler_rates(roll, pitch, rates)
        np.testing.assert_allclose(frames.euler_rate_matrix(roll, pitch) @ omega, rates, atol=1e-12)


def test_euler_rates_integrate_the_rotation():
    """D(eta) is consistent with R_h_from_q: integrating body rates reproduces the Euler angles."""
    roll, pitch, yaw = 0.2, -0.1, 0.0
    omega = np.array([0.3, -0.2, 0.1])
    dt = 1e-5
    R = frames.rot_z(yaw) @ frames.R_h_from_q(roll, pitch)
    skew = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    R_next = R @ (np.eye(3) + skew * dt)
    rates = frames.euler_rate_matrix(roll, pitch) @ omega
    r2, p2, y2 = roll + rates[0] * dt, pitch + rates[1] * dt, yaw + rates[2] * dt
    np.testing.assert_allclose(frames.rot_z(y2) @ frames.R_h_from_q(r2, p2), R_next, atol=1e-9)


def test_range_along_a_tilted_sensor_axis():
    assert frames.range_from_height(1.0, 0.0, 0.0) == 1.0
    assert frames.range_from_height(1.0, math.radians(60), 0.0) == pytest.approx(2.0)


def test_cylindrical_round_trip():
    p = np.array([-1.0, 2.0, 0.3])
    rho, psi, z = frames.cylindrical_from_h(p)
    assert rho == pytest.approx(math.sqrt(5)) and -math.pi < psi <= math.pi
    np.testing.assert_allclose(frames.h_from_cylindrical(rho, psi, z), p, atol=1e-12)
