"""The flight controller's behaviour as docs/fc-protocol.md states it, checked on the emulator sans-IO.

Every answer the document lists (OK, REJECTED, UNKNOWN_PARAM, OUT_OF_RANGE, MALFORMED), every
failsafe (command timeout, low battery) in every motion mode, and the status counters.
"""

from __future__ import annotations

import math
import struct

import pytest

from drivers.fc.messages import (
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    FailsafeFlag,
    Hello,
    Param,
    ParamGet,
    ParamSet,
    Status,
)
from drivers.fc.protocol import FC_TO_COMPANION, CompanionProtocol, FrameDecoder, FrameEncoder, MsgId
from sim import trajectory
from sim.fc_emulator import FcEmulator, FcEmulatorSettings
from sim.imu_model import ImuErrorModel, ImuErrors
from sim.motion import AtRest, MotionSource, Playback


class Bench:
    """A companion codec wired to the emulated FC on a hand-driven clock; raw frames allowed."""

    def __init__(self, motion: MotionSource | None = None, battery_v: float = 12.4, hello: bool = True,
                 battery_drain_v_per_s: float = 0.0):
        self.events: list[dict] = []
        self.motion = motion or AtRest()
        self.fc = FcEmulator(FcEmulatorSettings(battery_v=battery_v, battery_drain_v_per_s=battery_drain_v_per_s),
                             self.motion, ImuErrorModel(ImuErrors(), 500, seed=2), on_event=self.events.append)
        self.conn = CompanionProtocol()
        self.raw = FrameEncoder()
        self.decoder = FrameDecoder(FC_TO_COMPANION)
        self.t = 0.0
        if hello:
            self.request(Hello())

    def request(self, message):
        """Send through the companion codec (which refuses commands before its handshake)."""
        if not isinstance(message, Hello) and self.conn.state.value != "connected":
            self.conn.state = type(self.conn.state).CONNECTED  # what the FC does with it is under test
        _, frame = self.conn.send(message)
        return self.feed(frame)

    def frame(self, msg_id: int, payload: bytes):
        """Send a hand-made frame (valid CRC, any payload)."""
        return self.feed(self.raw.frame(msg_id, payload)[1])

    def feed(self, data: bytes):
        self.decoder.receive_data(self.fc.receive_data(data, self.t), self.t)
        return self.decoder.events()

    def run(self, until_s: float, command: AttitudeCommand | None = None, step_s: float = 0.01) -> list[Status]:
        statuses = []
        while self.t < until_s - 1e-9:
            self.t += step_s
            if command is not None:
                self.request(command)
            self.decoder.receive_data(self.fc.tick(self.t), self.t)
            statuses += [e for e in self.decoder.events() if isinstance(e, Status)]
        return statuses

    def answer(self, message):
        (event,) = self.request(message)
        return event

    def reasons(self, name: str) -> list[object]:
        return [e.get("reason") for e in self.events if e["event"] == name]


HOVER = AttitudeCommand(0.0, 0.0, 0.0, 1.3 * 9.80665 * 1.1)


# ---------------------------------------------------------------- answers


def test_before_a_hello_arm_and_param_set_are_rejected_and_attitude_ignored():
    bench = Bench(hello=False)
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.REJECTED
    value = bench.answer(ParamSet(Param.ROLL_KP, 7.0))
    assert (value.result, value.value) == (AckResult.REJECTED, 6.0)
    assert bench.answer(ParamGet(Param.ROLL_KP)).result is AckResult.OK  # reading is always allowed
    assert bench.answer(ArmRequest(ArmAction.LAND)).result is AckResult.OK  # safety actions always work
    assert bench.answer(ArmRequest(ArmAction.DISARM)).result is AckResult.OK
    bench.request(HOVER)
    assert bench.fc.attitude_ignored == 1 and not bench.fc.armed
    bench.request(Hello())
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.OK


def test_a_hello_of_another_version_unlinks_the_fc():
    bench = Bench()
    (ack,) = bench.request(Hello(protocol_version=7))
    assert ack.protocol_version == 1  # the FC answers with its own version
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.REJECTED


@pytest.mark.parametrize("payload", [b"", b"\x01\x02", bytes([3]), bytes([255])])
def test_arm_with_a_bad_payload_is_answered_malformed(payload):
    bench = Bench()
    (ack,) = bench.frame(MsgId.ARM, payload)
    assert (ack.request_msg_id, ack.result) == (MsgId.ARM, AckResult.MALFORMED)
    assert not bench.fc.armed


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_param_set_with_a_non_finite_value_is_answered_malformed_with_the_value_in_force(value):
    bench = Bench()
    (answer,) = bench.frame(MsgId.PARAM_SET, struct.pack("<Bf", Param.ROLL_KP, value))
    assert (answer.param, answer.result, answer.value) == (Param.ROLL_KP, AckResult.MALFORMED, 6.0)
    assert bench.fc.params[Param.ROLL_KP] == 6.0


def test_param_requests_of_the_wrong_length_are_answered_malformed():
    bench = Bench()
    (short_set,) = bench.frame(MsgId.PARAM_SET, bytes([Param.ROLL_KP]))
    assert (short_set.result, short_set.value) == (AckResult.MALFORMED, 6.0)
    (empty_get,) = bench.frame(MsgId.PARAM_GET, b"")
    assert empty_get.result is AckResult.MALFORMED and math.isnan(empty_get.value)


def test_malformed_attitude_and_hello_get_no_answer_and_change_nothing():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    assert bench.frame(MsgId.ATTITUDE, struct.pack("<4f", math.nan, 0, 0, 10)) == []
    assert bench.frame(MsgId.ATTITUDE, struct.pack("<4f", 0, 0, 0, -1)) == []
    assert bench.frame(MsgId.ATTITUDE, b"\x00" * 3) == []
    assert bench.frame(MsgId.HELLO, b"") == []
    assert bench.fc.attitude_ignored == 3
    assert bench.run(0.1)[-1].last_command_age_ms == 65535  # none was obeyed


def test_param_bounds_integers_and_unknown_ids():
    bench = Bench()
    assert bench.answer(ParamSet(Param.COMMAND_TIMEOUT_MS, 150.7)).result is AckResult.OUT_OF_RANGE
    assert bench.answer(ParamSet(Param.COMMAND_TIMEOUT_MS, 150.0)).value == 150.0
    assert bench.answer(ParamSet(Param.COMMAND_TIMEOUT_MS, 99.0)).result is AckResult.OUT_OF_RANGE
    assert bench.answer(ParamSet(Param.ROLL_KP, 50.0)).result is AckResult.OK  # bounds are inclusive
    unknown = bench.answer(ParamSet(200, 1.0))
    assert unknown.result is AckResult.UNKNOWN_PARAM and math.isnan(unknown.value)
    assert bench.answer(ParamGet(Param.LOW_BATTERY_V)).value == 10.5


def test_thrust_above_the_limit_is_clamped_not_refused():
    bench = Bench()
    bench.answer(ParamSet(Param.THRUST_MAX_N, 20.0))
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.run(0.1, command=AttitudeCommand(0.0, 0.0, 0.0, 55.0))
    assert bench.motion.last_thrust_n == 20.0


def test_arm_is_rejected_while_descending_and_succeeds_after_touchdown():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.run(0.5, command=HOVER)
    assert bench.answer(ArmRequest(ArmAction.LAND)).result is AckResult.OK
    assert bench.fc.landing
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.REJECTED
    bench.run(3.0)
    assert not bench.fc.armed and not bench.fc.landing
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.OK


def test_land_and_disarm_while_disarmed_succeed_and_change_nothing():
    bench = Bench()
    assert bench.answer(ArmRequest(ArmAction.LAND)).result is AckResult.OK
    assert bench.answer(ArmRequest(ArmAction.DISARM)).result is AckResult.OK
    assert not bench.fc.armed and bench.fc.failsafe is FailsafeFlag.NONE and bench.reasons("disarmed") == []


def test_land_on_the_ground_disarms_without_setting_landing():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.answer(ArmRequest(ArmAction.LAND))
    status = bench.run(0.2)[-1]
    assert not status.armed and status.failsafe_flags is FailsafeFlag.NONE


# ---------------------------------------------------------------- status counters


def test_last_command_age_counts_from_the_last_obeyed_command_only():
    bench = Bench()
    assert bench.run(0.2)[-1].last_command_age_ms == 65535  # none since boot
    bench.run(0.5, command=HOVER)  # disarmed: ignored
    assert bench.run(0.6)[-1].last_command_age_ms == 65535
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.run(0.8, command=HOVER)
    age = bench.run(1.0)[-1].last_command_age_ms
    assert 150 <= age <= 260
    bench.answer(ArmRequest(ArmAction.DISARM))
    bench.run(1.2, command=HOVER)  # ignored again: the age keeps growing
    assert bench.run(1.3)[-1].last_command_age_ms >= age + 250


def test_rx_frames_counts_every_frame_with_a_valid_crc():
    bench = Bench()  # one HELLO
    bench.frame(0x3F, b"unknown id")
    bench.frame(MsgId.ARM, b"")
    bench.feed(b"\xa5\x5a\x01\x43\x00\x00\x01\xde\xad")  # bad CRC: not counted
    status = bench.run(0.2)[-1]
    assert status.fc_rx_frames == 3 and status.fc_rx_crc_errors == 1


# ---------------------------------------------------------------- failsafes


def test_command_timeout_starts_at_boot_when_the_fc_boots_armed():
    motion = AtRest()
    fc = FcEmulator(FcEmulatorSettings(), motion, ImuErrorModel(ImuErrors(), 500, seed=1), start_armed=True)
    fc.tick(0.49)
    assert not fc.failsafe & FailsafeFlag.COMMAND_TIMEOUT
    fc.tick(0.52)
    assert fc.failsafe & FailsafeFlag.COMMAND_TIMEOUT and fc.command_timeouts == 1


@pytest.mark.parametrize("profile", ["hover", "teleoperated"])
def test_the_command_timeout_holds_in_scripted_flights_and_lands_the_vehicle(profile):
    truth = getattr(trajectory, profile)()
    motion = Playback(truth)
    bench = Bench(motion=motion)
    flying_s = truth.phases.lift_off_s + 2.0
    bench.run(flying_s, command=HOVER)  # the companion keeps it alive while the script flies
    assert bench.fc.armed and not bench.fc.failsafe and not motion.on_ground
    height_before = motion.kinematics(bench.t).height_m
    statuses = bench.run(flying_s + 0.6)  # the companion falls silent
    assert statuses[-1].failsafe_flags & FailsafeFlag.COMMAND_TIMEOUT
    assert statuses[-1].failsafe_flags & FailsafeFlag.LANDING and statuses[-1].armed
    assert motion.descent is not None and motion.scripted_armed(bench.t) is None  # script abandoned
    bench.run(flying_s + 0.6 + height_before / 0.5 + 2.0)
    assert motion.on_ground and not bench.fc.armed and bench.reasons("disarmed") == ["failsafe"]
    rest = motion.kinematics(bench.t)
    assert rest.velocity_h_mps == (0.0, 0.0, 0.0) and rest.height_m == pytest.approx(truth.height_m[0])


def test_the_descent_is_a_consistent_motion():
    """What the emulated IMU and flow see during a failsafe descent: thrust along -Z_Q, smooth."""
    truth = trajectory.teleoperated()
    motion = Playback(truth)
    t0 = truth.phases.lift_off_s + 5.0
    start = motion.kinematics(t0)
    motion.begin_descent(t0)
    previous = motion.kinematics(t0)
    # The script may be accelerating at the take-over: the tilt steps once by that much (a few degrees).
    assert abs(previous.roll_rad - start.roll_rad) < 0.1 and abs(previous.pitch_rad - start.pitch_rad) < 0.1
    fastest_descent = 0.0
    for k in range(1, 500):
        state = motion.kinematics(t0 + k * 0.01)
        if motion.descent.landed(t0 + k * 0.01):
            break
        fx, fy, fz = state.specific_force_q_mps2
        assert abs(fx) < 1e-9 and abs(fy) < 1e-9 and -11.0 < fz < -7.0  # thrust along -Z_Q, near hover
        assert abs(state.velocity_h_mps[0] - previous.velocity_h_mps[0]) < 0.05  # no jumps
        assert abs(state.roll_rad - previous.roll_rad) < 0.02 and abs(state.pitch_rad - previous.pitch_rad) < 0.02
        assert state.height_m < start.height_m
        fastest_descent = max(fastest_descent, state.velocity_h_mps[2])
        previous = state
    else:
        raise AssertionError("the descent did not reach the floor within 5 s")
    assert abs(previous.velocity_h_mps[0]) < abs(start.velocity_h_mps[0]) * 0.1 + 1e-3
    assert 0.4 < fastest_descent <= 0.5


def test_low_battery_lands_the_vehicle_after_the_delay_and_rejects_arming():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.run(0.5, command=HOVER)
    assert not bench.motion.on_ground
    bench.fc.set_battery_v(10.2)
    statuses = bench.run(1.3, command=HOVER)  # 0.8 s below the threshold: a sag, not yet a failsafe
    assert not statuses[-1].failsafe_flags & FailsafeFlag.LOW_BATTERY
    statuses = bench.run(1.7, command=HOVER)
    assert statuses[-1].failsafe_flags & FailsafeFlag.LOW_BATTERY
    bench.run(4.0)
    assert not bench.fc.armed and bench.reasons("disarmed") == ["low_battery"]
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.REJECTED
    bench.fc.set_battery_v(12.6)  # a fresh battery
    assert bench.answer(ArmRequest(ArmAction.ARM)).result is AckResult.OK
    assert bench.fc.failsafe is FailsafeFlag.NONE  # latched bits end with a successful ARM


def test_a_short_voltage_sag_does_not_trigger_the_failsafe():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.run(0.3, command=HOVER)
    bench.fc.set_battery_v(10.0)
    bench.run(1.0, command=HOVER)
    bench.fc.set_battery_v(11.8)
    bench.run(3.0, command=HOVER)
    assert bench.fc.armed and bench.fc.failsafe is FailsafeFlag.NONE


def test_a_draining_battery_eventually_lands_and_low_battery_v_zero_disables_the_check():
    drained = Bench(battery_v=11.0, battery_drain_v_per_s=1.0)
    drained.answer(ArmRequest(ArmAction.ARM))
    drained.run(3.0, command=HOVER)
    assert drained.fc.failsafe & FailsafeFlag.LOW_BATTERY
    disabled = Bench(battery_v=9.0)
    disabled.answer(ParamSet(Param.LOW_BATTERY_V, 0.0))
    assert disabled.answer(ArmRequest(ArmAction.ARM)).result is AckResult.OK
    disabled.run(2.0, command=HOVER)
    assert disabled.fc.failsafe is FailsafeFlag.NONE


def test_low_battery_on_the_ground_disarms_at_once():
    bench = Bench()
    bench.answer(ArmRequest(ArmAction.ARM))
    bench.fc.set_battery_v(9.9)
    bench.run(1.5, command=AttitudeCommand(0.0, 0.0, 0.0, 0.0))
    assert not bench.fc.armed and bench.reasons("disarmed") == ["low_battery"]
