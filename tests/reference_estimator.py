"""Plain-NumPy reference of the estimator kernels, written from the paper's equations for clarity.

It shares nothing with filters/_kernels.py but the packed-array layout, so a kernel bug shows up
as a disagreement on seeded random input.
"""

from __future__ import annotations

import math

import numpy as np

from filters import _kernels as k
from filters.frames import R_h_from_q, euler_rate_matrix


def correct_imu(params, accel, gyro, gyro_offset):
    accel_bar = (np.asarray(accel) - params[k.P_ACC_OFF:k.P_ACC_OFF + 3]) / params[k.P_ACC_SCALE:k.P_ACC_SCALE + 3]
    return accel_bar, np.asarray(gyro) - gyro_offset


def accel_trust(accel_bar, g, lo, hi):
    """Weight of the accelerometer's tilt: 1 within lo g of g, 0 beyond hi g, linear between."""
    departure = abs(float(np.linalg.norm(accel_bar)) - g) / g
    return float(np.clip((hi - departure) / (hi - lo), 0.0, 1.0))


def complementary(roll, pitch, accel_bar, gyro_bar, alpha, dt, limit=math.inf):
    f = accel_bar.copy()
    roll_acc = math.atan2(-f[1], -f[2])
    pitch_acc = math.atan2(f[0], math.hypot(f[1], f[2]))
    rates = euler_rate_matrix(roll, pitch) @ gyro_bar
    roll_pred, pitch_pred = roll + rates[0] * dt, pitch + rates[1] * dt
    new_roll = roll_pred + alpha * np.clip(roll_acc - roll_pred, -limit, limit)
    new_pitch = pitch_pred + alpha * np.clip(pitch_acc - pitch_pred, -limit, limit)
    return new_roll, new_pitch, rates[2]


def transition(n, roll, pitch, accel_bar, accel_offsets, params, dt):
    """A, B u, Q of (15) for n = 4 or (19b)-(19c) for n = 7."""
    R = R_h_from_q(roll, pitch)
    g_h = np.array([0.0, 0.0, params[k.P_G]])
    A = np.eye(n)
    A[3, 2] = -dt
    f = accel_bar - (accel_offsets if n == 4 else 0.0)
    Bu = np.zeros(n)
    Bu[:3] = dt * (R @ f + g_h)
    if n == 7:
        A[:3, 4:7] = -dt * R
    Q = np.zeros((n, n))
    Q[0, 0] = Q[1, 1] = (params[k.P_SIGMA_ACC_XY] * dt) ** 2
    Q[2, 2] = (params[k.P_SIGMA_ACC_Z] * dt) ** 2
    Q[3, 3] = (params[k.P_SIGMA_D_RATE] * dt) ** 2
    if n == 7:
        Q[4:, 4:] = np.eye(3) * params[k.P_SIGMA_BIAS] ** 2 * dt
    return A, Bu, Q


def predict(x, P, A, Bu, Q):
    return A @ x + Bu, A @ P @ A.T + Q


def update(x, P, z, H, R, gate):
    y = z - H @ x
    S = H @ P @ H.T + R
    S_inv = np.linalg.inv(S)
    nis = float(y @ S_inv @ y)
    if gate > 0 and nis > gate:
        return x, P, -nis
    K = P @ H.T @ S_inv
    I_KH = np.eye(len(x)) - K @ H
    return x + K @ y, I_KH @ P @ I_KH.T + K @ R @ K.T, nis


def flow_model(roll, pitch, d_hat, n, rate_x, rate_y, sigma):
    range_hat = d_hat / (math.cos(roll) * math.cos(pitch))
    z = np.array([rate_x, rate_y]) * range_hat
    H = np.zeros((2, n))
    H[:, :3] = R_h_from_q(roll, pitch).T[:2, :]
    return z, H, np.eye(2) * sigma ** 2


def range_model(roll, pitch, n, range_m, age_s, sigma_d):
    d = range_m * math.cos(roll) * math.cos(pitch)
    H = np.zeros((1, n))
    H[0, 2] = age_s  # d(t - age) = d(t) + v_z age
    H[0, 3] = 1.0
    return np.array([d]), H, np.array([[sigma_d ** 2]])


def zero_velocity_model(n, sigma_v, d_ground, sigma_d):
    H = np.zeros((4, n))
    H[:4, :4] = np.eye(4)
    return np.array([0.0, 0.0, 0.0, d_ground]), H, np.diag([sigma_v ** 2] * 3 + [sigma_d ** 2])
