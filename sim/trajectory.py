"""Ground-truth trajectories for the sensor models: a hover and a teleoperated flight like Fig. 7.

A profile is a list of set-points (forward, lateral, vertical speed in H, yaw rate) blended with
smooth ramps; from it we integrate the world motion (NED world, the simulator's internal choice),
derive the acceleration, the attitude a quadrotor must hold to produce it (thrust along -Z_Q), the
body angular rates (inverse of (7)) and the specific force the IMU reads (6). Everything is sampled
at the IMU rate; on the ground the vehicle is level and still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.fc.messages import STANDARD_GRAVITY_MPS2


@dataclass(frozen=True, slots=True)
class Segment:
    """Hold these set-points from `start_s` on (blended into over `ramp_s`)."""

    start_s: float
    forward_mps: float = 0.0
    lateral_mps: float = 0.0
    """Positive right (Y_H)."""
    climb_mps: float = 0.0
    """Positive up (the opposite of H's z)."""
    yaw_rate_radps: float = 0.0
    ramp_s: float = 1.0


@dataclass(frozen=True, slots=True)
class Phases:
    """When the vehicle is on the ground and when its motors run (for the filters' mode logic)."""

    motors_on_s: float
    lift_off_s: float
    touch_down_s: float
    motors_off_s: float


@dataclass(frozen=True)
class Truth:
    """Ground truth sampled at the IMU rate; arrays share the first dimension (N samples)."""

    t_s: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    velocity_h_mps: np.ndarray
    """Velocity in H (z down)."""
    accel_ned_mps2: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    omega_q_radps: np.ndarray
    specific_force_q_mps2: np.ndarray
    height_m: np.ndarray
    """Height of the flow sensor above the floor."""
    phases: Phases

    def index_at(self, t_s: float) -> int:
        return int(min(max(round((t_s - self.t_s[0]) / (self.t_s[1] - self.t_s[0])), 0), len(self.t_s) - 1))

    def on_ground(self, t_s: float) -> bool:
        return not self.phases.lift_off_s <= t_s < self.phases.touch_down_s

    def motors_off(self, t_s: float) -> bool:
        return not self.phases.motors_on_s <= t_s < self.phases.motors_off_s

    def in_flight(self) -> np.ndarray:
        """Mask of the samples after lift-off and before touch-down (with 0.5 s margins)."""
        return (self.t_s >= self.phases.lift_off_s + 0.5) & (self.t_s < self.phases.touch_down_s - 0.5)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _setpoints(t: np.ndarray, segments: list[Segment]) -> np.ndarray:
    out = np.zeros((len(t), 4))
    current = np.zeros(4)
    for segment in segments:
        target = np.array([segment.forward_mps, segment.lateral_mps, segment.climb_mps, segment.yaw_rate_radps])
        w = _smoothstep((t - segment.start_s) / segment.ramp_s)[:, None]
        out = np.where(t[:, None] >= segment.start_s, (1.0 - w) * current + w * target, out)
        current = target
    return out


def build(segments: list[Segment], phases: Phases, duration_s: float, rate_hz: float = 500.0,
          clearance_m: float = 0.08, g: float = STANDARD_GRAVITY_MPS2) -> Truth:
    dt = 1.0 / rate_hz
    t = np.arange(round(duration_s * rate_hz)) * dt
    sp = _setpoints(t, segments)
    yaw = np.cumsum(sp[:, 3]) * dt
    cy, sy = np.cos(yaw), np.sin(yaw)
    v_ned = np.column_stack([cy * sp[:, 0] - sy * sp[:, 1], sy * sp[:, 0] + cy * sp[:, 1], -sp[:, 2]])
    position = np.cumsum(v_ned, axis=0) * dt
    position[:, 2] -= clearance_m
    height = -position[:, 2]
    grounded = (t < phases.lift_off_s) | (t >= phases.touch_down_s)
    if np.any(height[grounded] > clearance_m + 1e-6) or np.any(height < clearance_m - 1e-6):
        raise ValueError("profile leaves the ground outside the flight phase or goes below the floor")
    accel = np.gradient(v_ned, dt, axis=0)
    # Attitude: thrust (-Z_Q) along a - g. In H: f_h = R_z(yaw)^T (a - g_ned) = -F (s_p c_r, -s_r, c_p c_r).
    f_ned = accel - np.array([0.0, 0.0, g])
    f_h = np.column_stack([cy * f_ned[:, 0] + sy * f_ned[:, 1], -sy * f_ned[:, 0] + cy * f_ned[:, 1], f_ned[:, 2]])
    thrust = np.linalg.norm(f_h, axis=1)
    roll = np.arcsin(np.clip(f_h[:, 1] / thrust, -1.0, 1.0))
    pitch = np.arctan2(-f_h[:, 0], -f_h[:, 2])
    roll[grounded] = 0.0
    pitch[grounded] = 0.0
    euler_rates = np.gradient(np.column_stack([roll, pitch, yaw]), dt, axis=0)
    sr, cr, sp_, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    omega = np.column_stack([
        euler_rates[:, 0] - sp_ * euler_rates[:, 2],
        cr * euler_rates[:, 1] + sr * cp * euler_rates[:, 2],
        -sr * euler_rates[:, 1] + cr * cp * euler_rates[:, 2],
    ])
    # Specific force in Q: R_q_from_h f_h, with R_h_from_q = R_y(pitch) R_x(roll).
    specific_force = np.empty_like(f_h)
    for i in range(len(t)):
        R = _r_h_from_q(roll[i], pitch[i])
        specific_force[i] = R.T @ f_h[i]
    v_h = np.column_stack([cy * v_ned[:, 0] + sy * v_ned[:, 1], -sy * v_ned[:, 0] + cy * v_ned[:, 1], v_ned[:, 2]])
    return Truth(t, position, v_ned, v_h, accel, roll, pitch, yaw, omega, specific_force,
                 height, phases)


def _r_h_from_q(roll: float, pitch: float) -> np.ndarray:
    sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


def hover(rate_hz: float = 500.0) -> Truth:
    """3 s on the ground (motors off), climb to about 1 m, hover 20 s, land."""
    segments = [Segment(4.0, climb_mps=0.46), Segment(6.0, climb_mps=0.0), Segment(26.0, climb_mps=-0.46),
                Segment(28.0, climb_mps=0.0)]
    return build(segments, Phases(3.0, 4.0, 30.0, 31.0), 32.0, rate_hz)


def teleoperated(rate_hz: float = 500.0) -> Truth:
    """Like the paper's Fig. 7: a zig-zag corridor at up to 0.5 m/s, a u-turn, and back."""
    segments = [
        Segment(4.0, climb_mps=0.46),
        Segment(6.0),
        Segment(8.0, forward_mps=0.5, lateral_mps=0.3, ramp_s=1.5),
        Segment(10.5, forward_mps=0.5, lateral_mps=-0.3, ramp_s=1.5),
        Segment(13.0, forward_mps=0.4, lateral_mps=0.3, ramp_s=1.5),
        Segment(15.5, forward_mps=0.2, yaw_rate_radps=math.pi / 2.5, ramp_s=1.0),  # 180 deg
        Segment(18.0, forward_mps=0.2, ramp_s=1.0),
        Segment(19.0, forward_mps=0.5, lateral_mps=-0.3, ramp_s=1.5),
        Segment(21.5, forward_mps=0.5, lateral_mps=0.3, ramp_s=1.5),
        Segment(24.0, forward_mps=0.0, ramp_s=1.5),
        Segment(26.0, climb_mps=-0.46),
        Segment(28.0),
    ]
    return build(segments, Phases(3.0, 4.0, 30.0, 31.0), 32.0, rate_hz)


TUMBLE_ATTITUDES_RAD = [(0.0, 0.0), (math.pi, 0.0), (0.0, math.pi / 2 - 0.05), (0.0, -math.pi / 2 + 0.05),
                        (math.pi / 2, 0.0), (-math.pi / 2, 0.0), (0.6, 0.5)]


def tumble(rate_hz: float = 500.0, hold_s: float = 3.0, turn_s: float = 1.5) -> Truth:
    """The accelerometer-calibration routine: held still on each face in turn, turned by hand between.

    On the ground and motors off throughout; the faces are the six of TUMBLE_ATTITUDES_RAD plus one
    oblique orientation (pitch stops 3 degrees short of 90 to stay clear of the Euler singularity).
    """
    dt = 1.0 / rate_hz
    keys: list[tuple[float, float, float]] = []  # (time, roll, pitch)
    t = 0.0
    for roll, pitch in TUMBLE_ATTITUDES_RAD:
        keys += [(t, roll, pitch), (t + hold_s, roll, pitch)]
        t += hold_s + turn_s
    times = np.arange(round((t - turn_s + hold_s / 2) * rate_hz)) * dt
    key_t = np.array([k[0] for k in keys])
    roll = np.interp(times, key_t, [k[1] for k in keys])
    pitch = np.interp(times, key_t, [k[2] for k in keys])
    yaw = np.zeros_like(times)
    euler_rates = np.gradient(np.column_stack([roll, pitch, yaw]), dt, axis=0)
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    omega = np.column_stack([euler_rates[:, 0] - sp * euler_rates[:, 2],
                             cr * euler_rates[:, 1] + sr * cp * euler_rates[:, 2],
                             -sr * euler_rates[:, 1] + cr * cp * euler_rates[:, 2]])
    g = STANDARD_GRAVITY_MPS2
    specific_force = g * np.column_stack([sp, -cp * sr, -cp * cr])
    zeros = np.zeros((len(times), 3))
    end = float(times[-1]) + 1.0
    return Truth(times, zeros, zeros, zeros, zeros, roll, pitch, yaw, omega, specific_force,
                 np.full(len(times), 0.08), Phases(end, end, end, end))
