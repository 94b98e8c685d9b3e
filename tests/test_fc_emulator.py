"""The emulated flight controller's own behaviour, sans-IO on synthetic time."""

from __future__ import annotations

import statistics

import pytest

from drivers.fc.messages import (
    STANDARD_GRAVITY_MPS2,
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    FailsafeFlag,
    Hello,
    ImuSample,
    Status,
)
from drivers.fc.protocol import CompanionProtocol, FcEncoder
from sim.fc_emulator import FcEmulator, FcEmulatorSettings
from sim.imu_model import TABLE_I_ACCEL_OFFSET_G, TABLE_I_ACCEL_SCALE, ImuErrorModel, ImuErrors
from sim.motion import AtRest


class Pair:
    """The companion codec wired to an emulated FC, with a hand-driven clock."""

    def __init__(self, timeout_ms: float = 500.0):
        self.events: list[dict] = []
        self.motion = AtRest(mass_kg=1.3)
        self.fc = FcEmulator(FcEmulatorSettings(), self.motion, ImuErrorModel(ImuErrors(), 500, seed=9),
                             on_event=self.events.append)
        self.fc.params[7] = timeout_ms
        self.conn = CompanionProtocol()
        self.t = 0.0
        self.send(Hello())

    def send(self, message):
        _, frame = self.conn.send(message)
        self.conn.receive_data(self.fc.receive_data(frame, self.t), self.t)
        return self.conn.events()

    def run(self, until_s: float, step_s: float = 0.01, command: AttitudeCommand | None = None):
        out = []
        while self.t < until_s - 1e-9:
            self.t += step_s
            if command is not None:
                self.send(command)
            self.conn.receive_data(self.fc.tick(self.t), self.t)
            out += self.conn.events()
        return out

    def names(self):
        return [e["event"] for e in self.events]


def test_imu_at_rest_carries_the_table_i_biases():
    pair = Pair()
    samples = [e for e in pair.run(4.0) if type(e) is ImuSample]
    assert len(samples) == pytest.approx(2000, abs=2)
    for axis, true in enumerate((0.0, 0.0, -STANDARD_GRAVITY_MPS2)):
        mean = statistics.fmean(s.accel_q_mps2[axis] for s in samples)
        expected = TABLE_I_ACCEL_SCALE[axis] * true + TABLE_I_ACCEL_OFFSET_G[axis] * STANDARD_GRAVITY_MPS2
        assert mean == pytest.approx(expected, abs=0.01)
    sigma = statistics.pstdev(s.accel_q_mps2[0] for s in samples)
    assert sigma == pytest.approx(400e-6 * STANDARD_GRAVITY_MPS2 * (250 ** 0.5), rel=0.15)


def test_imu_timestamps_follow_the_fc_schedule():
    pair = Pair()
    samples = [e for e in pair.run(1.0, step_s=0.037) if type(e) is ImuSample]
    steps = {b.t_fc_us - a.t_fc_us for a, b in zip(samples, samples[1:], strict=False)}
    assert steps == {2000}
    assert [s.seq for s in samples] == list(range(len(samples)))


def test_command_timeout_levels_descends_and_disarms():
    pair = Pair(timeout_ms=500)
    assert pair.send(ArmRequest(ArmAction.ARM))[0].result is AckResult.OK
    hover = AttitudeCommand(0.05, 0.0, 0.0, pair.motion.weight_n * 1.1)
    pair.run(1.0, command=hover)
    assert not pair.motion.on_ground and "failsafe" not in pair.names()
    events = pair.run(1.45)  # commands stop: 0.45 s is still inside the timeout
    assert "failsafe" not in pair.names()
    events = pair.run(1.6)
    assert "failsafe" in pair.names()
    status = [e for e in events if type(e) is Status][-1]
    assert status.failsafe_flags & FailsafeFlag.COMMAND_TIMEOUT and status.failsafe_flags & FailsafeFlag.LANDING
    pair.run(1.7, command=hover)  # a landing FC ignores the companion's set-points
    assert pair.fc.failsafe & FailsafeFlag.LANDING and pair.fc.attitude_ignored >= 10
    assert pair.motion.last_thrust_n < hover.thrust_n
    pair.run(6.0)
    assert not pair.fc.armed
    assert pair.events[-1] == {"event": "disarmed", "t_s": pytest.approx(pair.events[-1]["t_s"]), "reason": "failsafe"}
    statuses = [e for e in pair.run(6.3) if type(e) is Status]
    assert statuses and not statuses[-1].armed and statuses[-1].fc_command_timeouts == 1


def test_land_on_the_ground_disarms_at_once():
    pair = Pair()
    pair.send(ArmRequest(ArmAction.ARM))
    assert pair.send(ArmRequest(ArmAction.LAND))[0].result is AckResult.OK
    assert not pair.fc.armed and pair.events[-1]["reason"] == "land"


def test_land_in_the_air_descends_first():
    pair = Pair(timeout_ms=2000)
    pair.send(ArmRequest(ArmAction.ARM))
    pair.run(0.5, command=AttitudeCommand(0, 0, 0, pair.motion.weight_n * 1.2))
    pair.send(ArmRequest(ArmAction.LAND))
    assert pair.fc.armed and pair.fc.failsafe & FailsafeFlag.LANDING
    pair.run(5.0)
    assert not pair.fc.armed and pair.events[-1]["reason"] == "land"


def test_rearming_clears_latched_failsafes():
    pair = Pair(timeout_ms=200)
    pair.send(ArmRequest(ArmAction.ARM))
    pair.run(1.0)
    assert not pair.fc.armed and pair.fc.failsafe & FailsafeFlag.COMMAND_TIMEOUT
    pair.send(ArmRequest(ArmAction.ARM))
    assert pair.fc.armed and pair.fc.failsafe is FailsafeFlag.NONE


def test_garbage_from_the_companion_is_counted_by_the_fc():
    pair = Pair()
    pair.fc.receive_data(b"\xa5\x5a\x04\x42\x00\x00\x01\x02\x03\x04\xff\xff", pair.t)
    statuses = [e for e in pair.run(0.3) if type(e) is Status]
    assert statuses[-1].fc_rx_crc_errors == 1


def test_status_encoder_saturates_out_of_range_fields():
    frame = FcEncoder().status(0, 99.0, False, FailsafeFlag.NONE, 70000, 2**33, 1, 10**6)
    conn = CompanionProtocol()
    conn.receive_data(frame, 0.0)
    (status,) = conn.events()
    assert status.battery_v == pytest.approx(65.535) and status.last_command_age_ms == 65535
