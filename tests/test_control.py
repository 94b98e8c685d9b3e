"""The near-hovering velocity law and the loop that sends it to the FC."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field, replace

import pytest

from companiond.clock import FakeClock
from companiond.control import CommandLoop, ControlSettings, VelocityReference, velocity_command
from drivers.fc.messages import STANDARD_GRAVITY_MPS2, AttitudeCommand, FailsafeFlag, Status
from filters.estimator import VehicleState

SETTINGS = ControlSettings()
WEIGHT_N = SETTINGS.mass_kg * STANDARD_GRAVITY_MPS2


def state(velocity=(0.0, 0.0, 0.0), roll=0.0, pitch=0.0, distance=1.0) -> VehicleState:
    return VehicleState(0.0, velocity, (0.01, 0.01, 0.01), distance, roll, pitch, 0.0, False, (0.0, 0.0, 0.0),
                        (0.0, 0.0, 0.0))


def test_hover_at_the_reference_is_level_with_thrust_equal_to_the_weight():
    command = velocity_command(SETTINGS, VelocityReference(), state())
    assert (command.roll_rad, command.pitch_rad, command.yaw_rate_radps) == (0.0, 0.0, 0.0)
    assert command.thrust_n == pytest.approx(WEIGHT_N)


def test_tilt_is_compensated_in_the_thrust():
    tilted = velocity_command(SETTINGS, VelocityReference(), state(roll=0.2, pitch=-0.1))
    assert tilted.thrust_n == pytest.approx(WEIGHT_N / (math.cos(0.2) * math.cos(0.1)))


@pytest.mark.parametrize("axis, sign", [(0, 1), (0, -1), (1, 1), (1, -1)])
def test_accelerating_toward_the_reference_tilts_the_right_way(axis, sign):
    reference = [0.0, 0.0, 0.0]
    reference[axis] = 0.3 * sign
    command = velocity_command(SETTINGS, VelocityReference(tuple(reference)), state())
    if axis == 0:  # forward: nose down (negative pitch); backward: nose up
        assert math.copysign(1.0, -command.pitch_rad) == sign and command.roll_rad == 0.0
    else:  # right: right wing down (positive roll)
        assert math.copysign(1.0, command.roll_rad) == sign and command.pitch_rad == 0.0
    expected_accel = SETTINGS.velocity_gain_per_s[axis] * 0.3
    tilt = abs(command.pitch_rad if axis == 0 else command.roll_rad)
    assert math.sin(tilt) * command.thrust_n == pytest.approx(SETTINGS.mass_kg * expected_accel, rel=1e-6)


def test_climb_and_descent_change_the_thrust_and_it_never_goes_negative():
    climb = velocity_command(SETTINGS, VelocityReference((0.0, 0.0, -0.5)), state())
    sink = velocity_command(SETTINGS, VelocityReference((0.0, 0.0, 0.5)), state())
    fall = velocity_command(SETTINGS, VelocityReference((0.0, 0.0, 10.0)), state())
    assert climb.thrust_n > WEIGHT_N > sink.thrust_n and fall.thrust_n == 0.0


def test_tilt_saturates_at_the_limit():
    command = velocity_command(SETTINGS, VelocityReference((50.0, -50.0, 0.0)), state())
    limit = math.radians(SETTINGS.max_tilt_deg)
    assert abs(command.roll_rad) == pytest.approx(limit) and abs(command.pitch_rad) <= limit + 1e-12


def test_yaw_rate_passes_through():
    assert velocity_command(SETTINGS, VelocityReference(yaw_rate_radps=0.4), state()).yaw_rate_radps == 0.4


@dataclass
class FakeLink:
    connected: bool = True
    latest_status: Status | None = None
    sent: list[AttitudeCommand] = field(default_factory=list)
    accept: bool = True

    def send_attitude(self, command: AttitudeCommand) -> bool:
        if self.accept:
            self.sent.append(command)
        return self.accept


def status(armed: bool, flags: FailsafeFlag = FailsafeFlag.NONE) -> Status:
    return Status(0, 0.0, 0, 12.0, armed, flags, 0, 0, 0, 0)


def run_loop(link: FakeLink, vehicle: VehicleState, seconds: float,
             settings: ControlSettings = SETTINGS) -> CommandLoop:
    async def main() -> CommandLoop:
        clock = FakeClock()
        loop = CommandLoop(settings, link, clock, lambda: vehicle, VelocityReference)  # type: ignore[arg-type]
        task = asyncio.create_task(loop.run())
        await asyncio.sleep(0)
        for _ in range(round(seconds * settings.rate_hz)):
            await clock.advance(1.0 / settings.rate_hz)
        task.cancel()
        return loop

    return asyncio.run(main())


def test_the_loop_sends_at_its_rate_only_while_the_fc_is_armed_and_obeying():
    assert run_loop(FakeLink(latest_status=None), state(), 1.0).stats.sent == 0
    assert run_loop(FakeLink(latest_status=status(False)), state(), 1.0).stats.sent == 0
    assert run_loop(FakeLink(latest_status=status(True, FailsafeFlag.LANDING)), state(), 1.0).stats.sent == 0
    assert run_loop(FakeLink(connected=False, latest_status=status(True)), state(), 1.0).stats.sent == 0
    link = FakeLink(latest_status=status(True))
    loop = run_loop(link, state(), 1.0)
    assert loop.stats.sent == pytest.approx(100, abs=2)
    assert link.sent[-1].thrust_n == pytest.approx(WEIGHT_N)  # in the air: hold (zero reference)


def test_on_the_ground_the_loop_holds_the_motors_at_idle():
    link = FakeLink(latest_status=status(True))
    loop = run_loop(link, state(distance=0.08), 0.5, replace(SETTINGS, idle_thrust_n=0.5))
    assert loop.stats.idle == loop.stats.sent > 0 and {c.thrust_n for c in link.sent} == {0.5}


def test_a_backed_up_port_is_counted_not_queued():
    link = FakeLink(latest_status=status(True), accept=False)
    loop = run_loop(link, state(), 0.5)
    assert loop.stats.sent == 0 and loop.stats.dropped == pytest.approx(50, abs=2)


def test_a_non_finite_estimate_sends_nothing_and_is_counted_instead_of_stopping_the_daemon():
    link = FakeLink(latest_status=status(True))
    loop = run_loop(link, state(velocity=(math.nan, 0.0, 0.0)), 0.3)
    assert link.sent == [] and loop.stats.not_finite == pytest.approx(30, abs=2)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_the_law_refuses_non_finite_inputs_instead_of_saturating_them_into_a_tilt(bad):
    with pytest.raises(ValueError, match="non-finite"):
        velocity_command(SETTINGS, VelocityReference(), state(velocity=(bad, 0.0, 0.0)))
    with pytest.raises(ValueError, match="non-finite"):
        velocity_command(SETTINGS, VelocityReference((0.0, bad, 0.0)), state())
    with pytest.raises(ValueError, match="non-finite"):
        velocity_command(SETTINGS, VelocityReference(), state(roll=bad))
