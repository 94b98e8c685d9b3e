"""Motion sources: the ground truth an emulated device measures, and what it does with commands.

The emulated flight controller asks a motion source for the true specific force and angular rate in
Q at each IMU sample and hands it every attitude command it obeys. For now the only source is a
vehicle at rest; the simulator replaces it with quadrotor dynamics behind the same interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from drivers.fc.messages import STANDARD_GRAVITY_MPS2

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ImuTruth:
    """What an ideal IMU would read."""

    specific_force_q_mps2: Vector3
    """Specific force in Q (NED body); level at rest (0, 0, -g)."""
    angular_rate_q_radps: Vector3
    """Angular rate in Q."""


class MotionSource(Protocol):
    """Ground truth for the emulated devices."""

    def imu_truth(self, t_s: float) -> ImuTruth:
        """True specific force and angular rate at time `t_s` (emulator time, seconds)."""
        ...

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        """The attitude set-point the FC's controller tracks from `t_s` on."""
        ...

    @property
    def on_ground(self) -> bool:
        """True while the vehicle rests on the ground."""
        ...


class AtRest:
    """A level vehicle that never moves: lifts off (in name) when thrust exceeds its weight.

    Enough for the protocol and the failsafes: the FC can tell airborne from landed, and a
    descent that ramps thrust below the weight ends on the ground.
    """

    def __init__(self, mass_kg: float = 1.3):
        self.mass_kg = mass_kg
        self._airborne = False
        self.commands_applied = 0
        self.last_thrust_n = 0.0

    @property
    def weight_n(self) -> float:
        return self.mass_kg * STANDARD_GRAVITY_MPS2

    def imu_truth(self, t_s: float) -> ImuTruth:
        return ImuTruth((0.0, 0.0, -STANDARD_GRAVITY_MPS2), (0.0, 0.0, 0.0))

    def apply_command(self, t_s: float, armed: bool, roll_rad: float, pitch_rad: float,
                      yaw_rate_radps: float, thrust_n: float) -> None:
        self.commands_applied += 1
        self.last_thrust_n = thrust_n if armed else 0.0
        self._airborne = armed and thrust_n > self.weight_n

    @property
    def on_ground(self) -> bool:
        return not self._airborne
