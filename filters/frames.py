"""Every frame of the paper and every conversion between them, in one place.

- W: world, NWU (the paper's); the simulator uses an NED world internally (`R_ned_from_nwu`).
- Q: body, NED: x forward, y right, z down.
- H: horizontal robot-centric: origin at Q, z down along gravity, x the heading projected on the
  horizontal plane. R_h_from_q = R_y(theta) R_x(phi) (paper section III). H is NED-like, so a
  positive H z-velocity is a descent and the ground distance d obeys d_dot = -v_z.
- C: camera (x right, y down, z along the optical axis); M: cylindrical over H (rho, psi, z).

Names say the direction: `R_h_from_q @ v_q` is v expressed in H. Angles in radians.
"""

from __future__ import annotations

import math

import numpy as np


def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


R_ned_from_nwu = rot_x(math.pi)
"""The paper's R_x(pi): NED <-> NWU (its own inverse)."""


def R_h_from_q(roll: float, pitch: float) -> np.ndarray:
    """Body (Q) to horizontal (H): R_y(pitch) R_x(roll)."""
    return rot_y(pitch) @ rot_x(roll)


def R_nwu_from_q(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Paper eq. (1): R_Q^W = R_x(pi) R_z(yaw) R_y(pitch) R_x(roll)."""
    return R_ned_from_nwu @ rot_z(yaw) @ R_h_from_q(roll, pitch)


def euler_rate_matrix(roll: float, pitch: float) -> np.ndarray:
    """Paper eq. (8): D(eta), mapping body rates to [roll, pitch, yaw] rates."""
    sr, cr = math.sin(roll), math.cos(roll)
    tp, cp = math.tan(pitch), math.cos(pitch)
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def body_rates_from_euler_rates(roll: float, pitch: float, euler_rates: np.ndarray) -> np.ndarray:
    """Inverse of (7): omega_q = D(eta)^-1 eta_dot."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    d_inv = np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])
    return d_inv @ euler_rates


def gravity_specific_force_q(roll: float, pitch: float, g: float) -> np.ndarray:
    """Paper eq. (9) with a_q = 0: what a still accelerometer reads in Q."""
    return g * np.array([math.sin(pitch), -math.cos(pitch) * math.sin(roll), -math.cos(pitch) * math.cos(roll)])


def tilt_from_specific_force(f_q: np.ndarray) -> tuple[float, float]:
    """Paper eq. (10): roll and pitch of the measured gravity direction."""
    roll = math.atan2(-f_q[1], -f_q[2])
    pitch = math.atan2(f_q[0], math.hypot(f_q[1], f_q[2]))
    return roll, pitch


def range_from_height(height_m: float, roll: float, pitch: float) -> float:
    """Distance along a down-looking sensor's axis (body z) to a flat floor `height_m` below."""
    return height_m / (math.cos(roll) * math.cos(pitch))


def cylindrical_from_h(p_h: np.ndarray) -> tuple[float, float, float]:
    """H (x, y, z) -> M (rho, psi, z); psi in (-pi, pi], measured from X_H towards Y_H."""
    return math.hypot(p_h[0], p_h[1]), math.atan2(p_h[1], p_h[0]), float(p_h[2])


def h_from_cylindrical(rho: float, psi: float, z: float) -> np.ndarray:
    return np.array([rho * math.cos(psi), rho * math.sin(psi), z])
