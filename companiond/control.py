"""Near-hovering velocity control: a reference velocity in H becomes an attitude and thrust command.

The paper's chain (section VI): the companion turns the (avoidance-corrected) reference velocity
into roll, pitch, yaw-rate and thrust set-points for the flight controller's attitude loop, at
100 Hz. The law is the authors' near-hovering controller (facts.md, TeleKyb): a = K_d (v_d - v),
T = m (g - a_z) / (cos(roll) cos(pitch)), roll_d = asin(m a_y / T), pitch_d = -asin(m a_x / (T cos(roll_d))),
both saturated at sin(max_tilt). H is yaw-aligned, so yaw does not enter.

`velocity_command` is pure; `CommandLoop` is the daemon's critical task that sends it while the
FC is armed and obeying, which also keeps the FC's own command timeout from firing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.fc.messages import STANDARD_GRAVITY_MPS2, AttitudeCommand, FailsafeFlag
from drivers.timing import Clock

if TYPE_CHECKING:  # the config imports ControlSettings: keep this module light
    from drivers.fc.link import FcLink
    from filters.estimator import VehicleState

log = logging.getLogger(__name__)

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ControlSettings:
    """The velocity controller and the command loop."""

    rate_hz: float = 100.0
    """Attitude commands per second while the FC is armed."""
    mass_kg: float = 1.3
    """Vehicle mass (the paper's platform: about 1.3 kg)."""
    velocity_gain_per_s: Vector3 = (7.5, 7.5, 7.5)
    """K_d on x, y, z of H."""
    max_tilt_deg: float = 30.0
    """Saturation of the roll and pitch set-points."""
    airborne_distance_m: float = 0.25
    """Estimated ground distance above which the vehicle counts as flying: below it, and until the
    operator modes exist, the loop holds the motors at idle instead of hovering."""
    idle_thrust_n: float = 0.0
    """Thrust commanded while armed on the ground (the FC spins the motors at its idle)."""


@dataclass(frozen=True, slots=True)
class VelocityReference:
    """What the vehicle should do, in H."""

    velocity_h_mps: Vector3 = (0.0, 0.0, 0.0)
    """Reference velocity in H (z down: positive is a descent)."""
    yaw_rate_radps: float = 0.0
    """Reference yaw rate about Z_H."""


def velocity_command(settings: ControlSettings, reference: VelocityReference, state: VehicleState) -> AttitudeCommand:
    """The near-hovering law: attitude and thrust that drive `state`'s velocity to `reference`.

    ValueError when an input is NaN or infinite: the saturations below would otherwise turn a NaN
    into a full tilt (min/max with NaN return the limit).
    """
    inputs = (*state.velocity_h_mps, state.roll_rad, state.pitch_rad, *reference.velocity_h_mps,
              reference.yaw_rate_radps)
    if not all(math.isfinite(v) for v in inputs):
        raise ValueError(f"velocity command from non-finite inputs: state {state!r}, reference {reference!r}")
    g, m = STANDARD_GRAVITY_MPS2, settings.mass_kg
    kx, ky, kz = settings.velocity_gain_per_s
    v, vd = state.velocity_h_mps, reference.velocity_h_mps
    ax, ay, az = kx * (vd[0] - v[0]), ky * (vd[1] - v[1]), kz * (vd[2] - v[2])
    tilt_cos = max(math.cos(state.roll_rad) * math.cos(state.pitch_rad), 0.5)
    thrust_n = max(0.0, m * (g - az) / tilt_cos)
    limit = math.sin(math.radians(settings.max_tilt_deg))
    if thrust_n <= 0.0:
        return AttitudeCommand(0.0, 0.0, reference.yaw_rate_radps, 0.0)
    roll = math.asin(_clip(m * ay / thrust_n, limit))
    pitch = -math.asin(_clip(m * ax / (thrust_n * math.cos(roll)), limit))
    return AttitudeCommand(roll, pitch, reference.yaw_rate_radps, thrust_n)


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


@dataclass
class CommandStats:
    sent: int = 0
    idle: int = 0
    """Commands sent at idle thrust (armed on the ground)."""
    dropped: int = 0
    """Not written: the port's write buffer was over its cap (FcLink counts them too)."""
    not_finite: int = 0
    """Not sent: the estimate gave a NaN or infinite command. Sending nothing lets the FC's own
    command timeout land the vehicle if it lasts; raising would stop the daemon instead."""


class CommandLoop:
    """Sends an attitude command every 1/rate_hz while the FC is connected, armed and not descending."""

    def __init__(self, settings: ControlSettings, link: FcLink, clock: Clock, state: Callable[[], VehicleState],
                 reference: Callable[[], VelocityReference]):
        self.settings = settings
        self._link = link
        self._clock = clock
        self._state = state
        self._reference = reference
        self.stats = CommandStats()

    def _obeying(self) -> bool:
        status = self._link.latest_status
        return (self._link.connected and status is not None and status.armed
                and not status.failsafe_flags & FailsafeFlag.LANDING)

    def command_now(self) -> AttitudeCommand | None:
        """The command to send now, or None while the FC would not obey one."""
        if not self._obeying():
            return None
        state = self._state()
        if state.ground_distance_m < self.settings.airborne_distance_m:
            self.stats.idle += 1
            return AttitudeCommand(0.0, 0.0, 0.0, self.settings.idle_thrust_n)
        try:
            return velocity_command(self.settings, self._reference(), state)
        except ValueError as exc:
            if not self.stats.not_finite:
                log.error("%s: not sent (the FC's timeout lands the vehicle if this lasts)", exc)
            self.stats.not_finite += 1
            return None

    async def run(self) -> None:
        """Never returns; a failure (a bug, the link gone) is critical for the daemon."""
        period_s = 1.0 / self.settings.rate_hz
        while True:
            command = self.command_now()
            if command is not None:
                if self._link.send_attitude(command):
                    self.stats.sent += 1
                else:
                    self.stats.dropped += 1
            await self._clock.sleep(period_s)
