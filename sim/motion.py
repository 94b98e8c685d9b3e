"""Motion sources: the ground truth the emulated devices measure, and what they do with commands.

The emulated flight controller asks a motion source for the true specific force and angular rate
at each IMU sample and hands it every attitude command it obeys; the emulated PX4Flow asks it for
the velocity, attitude and height at each internal frame. `AtRest` is a vehicle that never moves;
`Playback` replays a scripted trajectory (sim/trajectory.py) and ignores commands; the simulator
replaces both with quadrotor dynamics behind the same interface.
"""

from __future__ import annotations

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


class Playback:
    """Replays a scripted trajectory from t = 0; after its end, rests in its last state."""

    def __init__(self, truth: Truth):
        self.truth = truth
        self.commands_applied = 0
        self._t_s = 0.0

    def kinematics(self, t_s: float) -> Kinematics:
        self._t_s = t_s
        tr = self.truth
        i = tr.index_at(t_s)
        return Kinematics(tuple(tr.velocity_h_mps[i]), float(tr.roll_rad[i]), float(tr.pitch_rad[i]),
                          tuple(tr.omega_q_radps[i]), tuple(tr.specific_force_q_mps2[i]), float(tr.height_m[i]))

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        self.commands_applied += 1  # scripted: commands do not change the motion

    @property
    def on_ground(self) -> bool:
        return self.truth.on_ground(self._t_s)

    def scripted_armed(self, t_s: float) -> bool | None:
        return not self.truth.motors_off(t_s)
