"""Emulated flight controller: the FC's side of docs/fc-protocol.md, driven by a motion source.

`FcEmulator` is sans-IO: `receive_data(bytes, t_s)` returns the bytes to answer with, `tick(t_s)`
returns the IMU and status frames due by `t_s`. `serve` (sim/pty_port.py) runs it on a pty. It
behaves as the document's "Behaviour" section says, in every motion mode: the command timeout and
the low-battery failsafe hold for scripted flights too (the script is then abandoned and the
vehicle descends), because the FC's own failsafe is the last line of defence of the product.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.fc.messages import (
    INTEGER_PARAMS,
    LOW_BATTERY_DELAY_S,
    PARAM_BOUNDS,
    PROTOCOL_VERSION,
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    FailsafeFlag,
    Hello,
    Param,
    ParamGet,
    ParamSet,
)
from drivers.fc.protocol import (
    COMPANION_TO_FC,
    NEED_DATA,
    DecoderStats,
    FcEncoder,
    FrameDecoder,
    Malformed,
    MsgId,
    Request,
)
from sim.imu_model import ImuErrorModel
from sim.motion import MotionSource, imu_truth

DEFAULT_PARAMS: dict[Param, float] = {
    Param.ROLL_KP: 6.0,
    Param.ROLL_KD: 0.8,
    Param.PITCH_KP: 6.0,
    Param.PITCH_KD: 0.8,
    Param.YAW_RATE_KP: 5.0,
    Param.YAW_RATE_KI: 1.0,
    Param.COMMAND_TIMEOUT_MS: 500.0,
    Param.THRUST_MAX_N: 30.0,
    Param.LOW_BATTERY_V: 10.5,
}

EmulatorEvent = dict[str, object]


@dataclass(frozen=True, slots=True)
class FcEmulatorSettings:
    """Behaviour of the emulated board."""

    imu_rate_hz: int = 500
    status_rate_hz: float = 10.0
    firmware: tuple[int, int] = (1, 0)
    battery_v: float = 12.4
    """Battery voltage at boot."""
    battery_drain_v_per_s: float = 0.0
    """How fast the voltage falls while armed (0: a battery that never empties)."""
    landing_thrust_rate_nps: float = 6.0
    """How fast thrust ramps down during a controlled descent (N/s)."""
    protocol_version: int = PROTOCOL_VERSION


class FcEmulator:
    """The flight controller's behaviour, bytes in and bytes out."""

    def __init__(self, settings: FcEmulatorSettings, motion: MotionSource, imu: ImuErrorModel,
                 on_event: Callable[[EmulatorEvent], None] = lambda event: None, start_armed: bool = False):
        self.settings = settings
        self.motion = motion
        self.imu = imu
        self._on_event = on_event
        # The FC does not check the companion's sequence numbers (requests are idempotent, retries
        # are renumbered): no frame is held back. A payload it cannot use is answered MALFORMED.
        self._decoder = FrameDecoder(COMPANION_TO_FC, hold_implausible=False, report_malformed=True)
        self._encoder = FcEncoder()
        self.params = dict(DEFAULT_PARAMS)
        self.armed = start_armed
        self.linked = False
        """A HELLO of the FC's own protocol version was the last HELLO received."""
        self.failsafe = FailsafeFlag.NONE
        self.command_timeouts = 0
        self.attitude_ignored = 0
        """ATTITUDE commands received but not obeyed (not linked, disarmed, descending)."""
        self.battery_v = settings.battery_v
        self._imu_index = 0
        self._status_index = 0
        self._t_s = 0.0
        # The command timer runs from arming; booting armed (the companion restarted mid-flight, the
        # FC did not) starts it at boot.
        self._armed_at_s: float | None = 0.0 if start_armed else None
        self._last_command_t_s: float | None = None
        self._low_battery_since_s: float | None = None
        self._thrust_n = 0.0
        self._last_tick_t_s = 0.0

    @property
    def rx_stats(self) -> DecoderStats:
        return self._decoder.stats

    @property
    def rx_frames(self) -> int:
        """Frames with a valid CRC received from the companion, whatever their content."""
        return self._decoder.stats.frames

    @property
    def landing(self) -> bool:
        return bool(self.failsafe & FailsafeFlag.LANDING)

    def set_battery_v(self, volts: float) -> None:
        """What a bench power supply or a draining battery does (fault injection)."""
        self.battery_v = volts
        self._emit("battery", volts=volts)

    def pilot_arm(self) -> bool:
        """Arm as the pilot's switch would (the link need not be up); refused while descending or low."""
        if self.landing or self._battery_low():
            return False
        if not self.armed:
            self._arm("pilot")
        return True

    def pilot_disarm(self) -> None:
        self._disarm("pilot")

    def _emit(self, event: str, **fields: object) -> None:
        self._on_event({"event": event, "t_s": round(self._t_s, 6), **fields})

    # ------------------------------------------------------------------ companion -> FC

    def receive_data(self, data: bytes, t_s: float) -> bytes:
        """Feed bytes from the companion; returns the answers to write back."""
        self._t_s = t_s
        self._decoder.receive_data(data, t_s)
        out = bytearray()
        while (event := self._decoder.next_event()) is not NEED_DATA:
            if isinstance(event, Malformed):
                out += self._answer_malformed(event)
            else:
                assert isinstance(event, Request)
                out += self._handle(event)
        return bytes(out)

    def _handle(self, request: Request) -> bytes:
        message = request.message
        match message:
            case AttitudeCommand():
                self._on_attitude(message, request.t_rx_s)
                return b""
            case Hello():
                self.linked = message.protocol_version == self.settings.protocol_version
                self._emit("hello", protocol_version=message.protocol_version, linked=self.linked)
                major, minor = self.settings.firmware
                return self._encoder.hello_ack(major, minor, self.settings.imu_rate_hz, self.settings.protocol_version)
            case ArmRequest():
                result = self._on_arm(message.action)
                return self._encoder.ack(request.seq, MsgId.ARM, result)
            case ParamGet():
                return self._param_answer(request.seq, message.param, None)
            case ParamSet():
                return self._param_answer(request.seq, message.param, message.value)
        raise AssertionError(f"decoder produced an unexpected message {message!r}")

    def _answer_malformed(self, frame: Malformed) -> bytes:
        """MALFORMED for a request that has an answer; HELLO and ATTITUDE are dropped (counted)."""
        if frame.msg_id == MsgId.ARM:
            return self._encoder.ack(frame.seq, MsgId.ARM, AckResult.MALFORMED)
        if frame.msg_id in (MsgId.PARAM_GET, MsgId.PARAM_SET):
            param_id = frame.payload[0] if frame.payload else 0
            value = self.params[Param(param_id)] if param_id in self._known_params else math.nan
            return self._encoder.param_value(frame.seq, param_id, AckResult.MALFORMED, value)
        if frame.msg_id == MsgId.ATTITUDE:
            self.attitude_ignored += 1
        return b""

    _known_params = frozenset(int(p) for p in Param)

    def _on_attitude(self, command: AttitudeCommand, t_s: float) -> None:
        if not (self.linked and self.armed) or self.landing:
            self.attitude_ignored += 1  # a descending FC owns the set-point; a disarmed one ignores it
            return
        self._last_command_t_s = t_s
        self._thrust_n = min(command.thrust_n, self.params[Param.THRUST_MAX_N])  # clamped, not refused
        self.motion.apply_command(t_s, True, command.roll_rad, command.pitch_rad, command.yaw_rate_radps,
                                  self._thrust_n)

    def _battery_low(self) -> bool:
        threshold = self.params[Param.LOW_BATTERY_V]
        return threshold > 0.0 and self.battery_v < threshold

    def _on_arm(self, action: ArmAction) -> AckResult:
        if action is ArmAction.ARM:
            if not self.linked or self.landing or self._battery_low():
                self._emit("arm_rejected", linked=self.linked, landing=self.landing, battery_v=self.battery_v)
                return AckResult.REJECTED
            if not self.armed:
                self._arm("command")
            return AckResult.OK
        if action is ArmAction.DISARM:
            self._disarm("command")
            return AckResult.OK
        if self.armed:  # LAND; disarmed it is a no-op that succeeds (the companion's safe state)
            if self.motion.on_ground:
                self._disarm("land")
            else:
                self._begin_descent("command")
        return AckResult.OK

    def _arm(self, reason: str) -> None:
        self.armed = True
        self.failsafe = FailsafeFlag.NONE  # latched bits end with a successful ARM
        self._armed_at_s = self._t_s
        self._emit("armed", reason=reason)

    def _disarm(self, reason: str) -> None:
        self.failsafe &= ~FailsafeFlag.LANDING
        if self.armed:
            self.armed = False
            self._thrust_n = 0.0
            self.motion.apply_command(self._t_s, False, 0.0, 0.0, 0.0, 0.0)
            self._emit("disarmed", reason=reason)

    def _begin_descent(self, reason: str) -> None:
        if not self.landing:
            self.failsafe |= FailsafeFlag.LANDING
            self.motion.begin_descent(self._t_s)
            self._emit("landing", reason=reason)

    def _param_answer(self, request_seq: int, param_id: int, value: float | None) -> bytes:
        if param_id not in self._known_params:
            return self._encoder.param_value(request_seq, param_id, AckResult.UNKNOWN_PARAM, math.nan)
        param = Param(param_id)
        result = AckResult.OK
        if value is not None:
            low, high = PARAM_BOUNDS[param]
            if not self.linked:
                result = AckResult.REJECTED
            elif not low <= value <= high or (param in INTEGER_PARAMS and value != round(value)):
                result = AckResult.OUT_OF_RANGE
            else:
                self.params[param] = value
                self._emit("param_set", param=param.name, value=value)
        return self._encoder.param_value(request_seq, param_id, result, self.params[param])

    # ------------------------------------------------------------------ FC -> companion

    def tick(self, t_s: float) -> bytes:
        """Every frame due by `t_s`: IMU samples on the FC's own 500 Hz schedule, status at 10 Hz."""
        self._t_s = t_s
        self._run_failsafes(t_s)
        out = bytearray()
        period_s = 1.0 / self.settings.imu_rate_hz
        while self._imu_index * period_s <= t_s:
            sample_t_s = self._imu_index * period_s
            accel, gyro = self.imu.measure(imu_truth(self.motion, sample_t_s), sample_t_s, motors_on=self.armed)
            out += self._encoder.imu(round(sample_t_s * 1e6), accel, gyro)
            self._imu_index += 1
        status_period_s = 1.0 / self.settings.status_rate_hz
        while self._status_index * status_period_s <= t_s:
            out += self._status(self._status_index * status_period_s)
            self._status_index += 1
        return bytes(out)

    def _status(self, t_s: float) -> bytes:
        last = self._last_command_t_s
        age_ms = 65535 if last is None else max(0, round((t_s - last) * 1000.0))
        return self._encoder.status(
            round(t_s * 1e6), self.battery_v, self.armed, self.failsafe,
            self._decoder.stats.crc_errors, self.rx_frames, self.command_timeouts, age_ms,
        )

    def _run_failsafes(self, t_s: float) -> None:
        dt_s = max(0.0, t_s - self._last_tick_t_s)
        self._last_tick_t_s = t_s
        self._follow_script(t_s)
        if self.armed:
            self.battery_v = max(0.0, self.battery_v - self.settings.battery_drain_v_per_s * dt_s)
        self._check_battery(t_s)
        if not self.armed:
            return
        self._check_command_timeout(t_s)
        if self.landing:
            self._thrust_n = max(0.0, self._thrust_n - self.settings.landing_thrust_rate_nps * dt_s)
            self.motion.apply_command(t_s, True, 0.0, 0.0, 0.0, self._thrust_n)
            if self.motion.on_ground:
                reasons = (("failsafe", FailsafeFlag.COMMAND_TIMEOUT), ("low_battery", FailsafeFlag.LOW_BATTERY))
                self._disarm(next((name for name, flag in reasons if self.failsafe & flag), "land"))

    def _follow_script(self, t_s: float) -> None:
        """A scripted flight arms and disarms the motors as its pilot would (an RC switch)."""
        scripted = self.motion.scripted_armed(t_s)
        if scripted is None or self.landing:
            return
        if scripted and not self.armed:
            self._arm("script")
        elif not scripted and self.armed:
            self._disarm("script")

    def _check_command_timeout(self, t_s: float) -> None:
        if self.landing:
            return
        timeout_s = self.params[Param.COMMAND_TIMEOUT_MS] / 1000.0
        reference = max(v for v in (self._armed_at_s, self._last_command_t_s, 0.0) if v is not None)
        if t_s - reference > timeout_s:
            self.failsafe |= FailsafeFlag.COMMAND_TIMEOUT
            self.command_timeouts += 1
            self._emit("failsafe", reason="command_timeout")
            self._begin_descent("command_timeout")

    def _check_battery(self, t_s: float) -> None:
        if not self._battery_low():
            self._low_battery_since_s = None
            return
        if self._low_battery_since_s is None:
            self._low_battery_since_s = t_s
        if t_s - self._low_battery_since_s < LOW_BATTERY_DELAY_S or self.failsafe & FailsafeFlag.LOW_BATTERY:
            return
        self.failsafe |= FailsafeFlag.LOW_BATTERY
        self._emit("failsafe", reason="low_battery", battery_v=round(self.battery_v, 3))
        if not self.armed:
            return  # flagged in status; ARM is REJECTED while the voltage stays low
        if self.motion.on_ground:
            self._disarm("low_battery")
        else:
            self._begin_descent("low_battery")
