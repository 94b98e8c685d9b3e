"""Motion sources: the ground truth the emulated devices measure, and what they do with commands.

The emulated flight controller asks a motion source for the true specific force and angular rate
at each IMU sample and hands it every attitude command it obeys; the emulated PX4Flow asks it for
the velocity, attitude and height at each internal frame. `AtRest` is a vehicle that never moves;
`Playback` replays a scripted trajectory (sim/trajectory.py) and ignores commands; the simulator
replaces both with quadrotor dynamics behind the same interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from drivers.fc.messages import STANDARD_GRAVITY_MPS2

if TYPE_CHECKING:
    from sim.trajectory import Truth

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ImuTruth:
    """What an ideal IMU would read."""

    specific_force_q_mps2: Vector3
    """Specific force in Q (NED body); level at rest (0, 0, -g)."""
    angular_rate_q_radps: Vector3
    """Angular rate in Q."""


@dataclass(frozen=True, slots=True)
class Kinematics:
    """The true motion at one instant, as the sensors need it."""

    velocity_h_mps: Vector3
    """Velocity in H (z down)."""
    roll_rad: float
    pitch_rad: float
    angular_rate_q_radps: Vector3
    specific_force_q_mps2: Vector3
    height_m: float
    """Height of the downward sensors above the floor."""


class MotionSource(Protocol):
    """Ground truth for the emulated devices."""

    def kinematics(self, t_s: float) -> Kinematics:
        """The true motion at emulator time `t_s`, seconds."""
        ...

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        """The attitude set-point the FC's controller tracks from `t_s` on."""
        ...

    @property
    def on_ground(self) -> bool:
        """True while the vehicle rests on the ground."""
        ...

    def scripted_armed(self, t_s: float) -> bool | None:
        """For a scripted motion, whether its motors run at `t_s` (the FC follows); None otherwise."""
        ...

    def begin_descent(self, t_s: float) -> None:
        """The FC started a controlled descent at `t_s` (LAND or a failsafe): a scripted motion stops
        following its script and levels, slows and sinks to the floor, as the real vehicle would."""
        ...


def imu_truth(source: MotionSource, t_s: float) -> ImuTruth:
    state = source.kinematics(t_s)
    return ImuTruth(state.specific_force_q_mps2, state.angular_rate_q_radps)


class AtRest:
    """A level vehicle that never moves: lifts off (in name) when thrust exceeds its weight.

    Enough for the protocol and the failsafes: the FC can tell airborne from landed, and a
    descent that ramps thrust below the weight ends on the ground.
    """

    def __init__(self, mass_kg: float = 1.3, clearance_m: float = 0.08):
        self.mass_kg = mass_kg
        self._airborne = False
        self.commands_applied = 0
        self.last_thrust_n = 0.0
        self._still = Kinematics((0.0, 0.0, 0.0), 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -STANDARD_GRAVITY_MPS2),
                                 clearance_m)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * STANDARD_GRAVITY_MPS2

    def kinematics(self, t_s: float) -> Kinematics:
        return self._still

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        self.commands_applied += 1
        self.last_thrust_n = thrust_n if armed else 0.0
        self._airborne = armed and thrust_n > self.weight_n

    @property
    def on_ground(self) -> bool:
        return not self._airborne

    def scripted_armed(self, t_s: float) -> bool | None:
        return None

    def begin_descent(self, t_s: float) -> None:
        """Nothing to do: the FC's thrust ramp below the weight is what lands this vehicle."""


class ControlledDescent:
    """The motion after the FC takes over mid-flight: the velocity in H settles critically damped
    (time constant `tau_s`) from its value at the take-over to `descent_mps` straight down, with the
    attitude that produces that acceleration (thrust along -Z_Q; no step in attitude at the start),
    until the sensors are at `clearance_m`: then at rest, level."""

    def __init__(self, t0_s: float, start: Kinematics, clearance_m: float, descent_mps: float = 0.5,
                 tau_s: float = 0.5):
        self.t0_s = t0_s
        self._v0 = start.velocity_h_mps
        self._h0 = start.height_m
        self._clearance_m = clearance_m
        self._final = (0.0, 0.0, descent_mps)
        self._tau_s = tau_s
        self._rest = Kinematics((0.0, 0.0, 0.0), 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -STANDARD_GRAVITY_MPS2),
                                clearance_m)

    def height_m(self, t_s: float) -> float:
        # v(t) = v_end + (v0 - v_end)(1 + t/tau) e^(-t/tau); its integral from 0 is
        # v_end t + (v0 - v_end)(2 tau - (2 tau + t) e^(-t/tau)).
        t, tau, v_end = max(0.0, t_s - self.t0_s), self._tau_s, self._final[2]
        return self._h0 - (v_end * t + (self._v0[2] - v_end) * (2.0 * tau - (2.0 * tau + t) * math.exp(-t / tau)))

    def landed(self, t_s: float) -> bool:
        return self.height_m(t_s) <= self._clearance_m

    def _tilt(self, t_s: float) -> tuple[float, float, tuple[float, float, float], tuple[float, float, float]]:
        """(roll, pitch, velocity in H, specific force in H) at `t_s`, while airborne."""
        t, tau = max(0.0, t_s - self.t0_s), self._tau_s
        decay = math.exp(-t / tau)
        velocity = tuple(end + (v0 - end) * (1.0 + t / tau) * decay
                         for v0, end in zip(self._v0, self._final, strict=True))
        accel = [-(v0 - end) * t / tau ** 2 * decay for v0, end in zip(self._v0, self._final, strict=True)]
        f_h = (accel[0], accel[1], accel[2] - STANDARD_GRAVITY_MPS2)
        thrust = math.sqrt(f_h[0] ** 2 + f_h[1] ** 2 + f_h[2] ** 2)
        return math.asin(f_h[1] / thrust), math.atan2(-f_h[0], -f_h[2]), velocity, f_h  # type: ignore[return-value]

    def kinematics(self, t_s: float) -> Kinematics:
        if self.landed(t_s):
            return self._rest
        roll, pitch, velocity, f_h = self._tilt(t_s)
        step = 1e-3
        roll_next, pitch_next, _, _ = self._tilt(t_s + step)
        roll_rate, pitch_rate = (roll_next - roll) / step, (pitch_next - pitch) / step
        # Body rates of a yaw-free motion (the inverse of (7) with zero yaw rate).
        omega = (roll_rate, math.cos(roll) * pitch_rate, -math.sin(roll) * pitch_rate)
        sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
        # f_q = R_h_from_q^T f_h with R_h_from_q = R_y(pitch) R_x(roll).
        f_q = (cp * f_h[0] - sp * f_h[2],
               sp * sr * f_h[0] + cr * f_h[1] + cp * sr * f_h[2],
               sp * cr * f_h[0] - sr * f_h[1] + cp * cr * f_h[2])
        return Kinematics(velocity, roll, pitch, omega, f_q, self.height_m(t_s))


class Playback:
    """Replays a scripted trajectory from t = 0; after its end, rests in its last state."""

    def __init__(self, truth: Truth):
        self.truth = truth
        self.commands_applied = 0
        self._t_s = 0.0
        self.descent: ControlledDescent | None = None
        """Set once the FC took over: the script is abandoned from then on."""

    def kinematics(self, t_s: float) -> Kinematics:
        self._t_s = t_s
        if self.descent is not None and t_s >= self.descent.t0_s:
            return self.descent.kinematics(t_s)
        tr = self.truth
        i = tr.index_at(t_s)
        return Kinematics(tuple(tr.velocity_h_mps[i]), float(tr.roll_rad[i]), float(tr.pitch_rad[i]),
                          tuple(tr.omega_q_radps[i]), tuple(tr.specific_force_q_mps2[i]), float(tr.height_m[i]))

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        self.commands_applied += 1  # scripted: commands do not change the motion

    @property
    def on_ground(self) -> bool:
        if self.descent is not None:
            return self.descent.landed(self._t_s)
        return self.truth.on_ground(self._t_s)

    def scripted_armed(self, t_s: float) -> bool | None:
        if self.descent is not None:
            return None  # the FC owns the motors now
        return not self.truth.motors_off(t_s)

    def begin_descent(self, t_s: float) -> None:
        if self.descent is None and not self.truth.on_ground(t_s):
            self.descent = ControlledDescent(t_s, self.kinematics(t_s), float(self.truth.height_m[0]))
