"""Emulated flight controller: the FC's side of docs/fc-protocol.md, driven by a motion source.

`FcEmulator` is sans-IO: `receive_data(bytes, t_s)` returns the bytes to answer with, `tick(t_s)`
returns the IMU and status frames due by `t_s`. `serve_pty` (sim/pty_port.py) runs it on a pty.
It enforces its own command timeout like the real board: armed and no attitude command for
COMMAND_TIMEOUT_MS -> level, descend, disarm on touchdown, and say so in status.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.fc.messages import (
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
from drivers.fc.protocol import COMPANION_TO_FC, NEED_DATA, FcEncoder, FrameDecoder, MsgId, Request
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
}

EmulatorEvent = dict[str, object]


@dataclass(frozen=True, slots=True)
class FcEmulatorSettings:
    """Behaviour of the emulated board."""

    imu_rate_hz: int = 500
    status_rate_hz: float = 10.0
    firmware: tuple[int, int] = (1, 0)
    battery_v: float = 12.4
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
        self._decoder = FrameDecoder(COMPANION_TO_FC)
        self._encoder = FcEncoder()
        self.params = dict(DEFAULT_PARAMS)
        self.armed = start_armed
        self.failsafe = FailsafeFlag.NONE
        self.command_timeouts = 0
        self.rx_frames = 0
        self._imu_index = 0
        self._status_index = 0
        # Booting armed (a companion restart mid-session) starts the command timeout at boot.
        self._last_command_t_s: float | None = 0.0 if start_armed else None
        self._t_s = 0.0
        self._thrust_n = 0.0
        self._attitude = (0.0, 0.0, 0.0)
        self._last_tick_t_s = 0.0

    @property
    def rx_stats(self):
        return self._decoder.stats

    def _emit(self, event: str, **fields: object) -> None:
        self._on_event({"event": event, "t_s": round(self._t_s, 6), **fields})

    # ------------------------------------------------------------------ companion -> FC

    def receive_data(self, data: bytes, t_s: float) -> bytes:
        """Feed bytes from the companion; returns the answers to write back."""
        self._t_s = t_s
        self._decoder.receive_data(data, t_s)
        out = bytearray()
        while (request := self._decoder.next_event()) is not NEED_DATA:
            assert isinstance(request, Request)
            self.rx_frames += 1
            out += self._handle(request)
        return bytes(out)

    def _handle(self, request: Request) -> bytes:
        message = request.message
        match message:
            case AttitudeCommand():
                self._on_attitude(message, request.t_rx_s)
                return b""
            case Hello():
                self._emit("hello", protocol_version=message.protocol_version)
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

    def _on_attitude(self, command: AttitudeCommand, t_s: float) -> None:
        self._last_command_t_s = t_s
        if not self.armed or self.failsafe & FailsafeFlag.LANDING:
            return  # a landing FC owns the set-point; a disarmed one ignores it
        self._thrust_n = min(command.thrust_n, self.params[Param.THRUST_MAX_N])
        self._attitude = (command.roll_rad, command.pitch_rad, command.yaw_rate_radps)
        self.motion.apply_command(t_s, True, *self._attitude, self._thrust_n)

    def _on_arm(self, action: ArmAction) -> AckResult:
        if action is ArmAction.ARM:
            if not self.armed:
                self.armed = True
                self.failsafe = FailsafeFlag.NONE
                self._last_command_t_s = self._t_s
                self._emit("armed")
            return AckResult.OK
        if action is ArmAction.DISARM:
            self._disarm("command")
            return AckResult.OK
        if self.armed:  # LAND
            if self.motion.on_ground:
                self._disarm("land")
            else:
                self.failsafe |= FailsafeFlag.LANDING
                self._emit("landing", reason="command")
        return AckResult.OK

    def _disarm(self, reason: str) -> None:
        if self.armed:
            self.armed = False
            self._thrust_n = 0.0
            self.motion.apply_command(self._t_s, False, 0.0, 0.0, 0.0, 0.0)
            self._emit("disarmed", reason=reason)

    def _param_answer(self, request_seq: int, param_id: int, value: float | None) -> bytes:
        try:
            param = Param(param_id)
        except ValueError:
            return self._encoder.param_value(request_seq, param_id, AckResult.UNKNOWN_PARAM, math.nan)
        result = AckResult.OK
        if value is not None:
            low, high = PARAM_BOUNDS[param]
            if low <= value <= high:
                self.params[param] = value
                self._emit("param_set", param=param.name, value=value)
            else:
                result = AckResult.OUT_OF_RANGE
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
        age_ms = 65535 if self._last_command_t_s is None else round((t_s - self._last_command_t_s) * 1000.0)
        return self._encoder.status(
            round(t_s * 1e6), self.settings.battery_v, self.armed, self.failsafe,
            self._decoder.stats.crc_errors, self.rx_frames, self.command_timeouts, max(0, age_ms),
        )

    def _run_failsafes(self, t_s: float) -> None:
        dt_s = max(0.0, t_s - self._last_tick_t_s)
        self._last_tick_t_s = t_s
        scripted = self.motion.scripted_armed(t_s)
        if scripted is not None:
            # A scripted flight owns the motors: arming follows the script, no command timeout.
            if scripted and not self.armed:
                self.armed = True
                self._emit("armed", reason="script")
            elif not scripted and self.armed:
                self.armed = False
                self._emit("disarmed", reason="script")
            return
        if not self.armed:
            return
        timeout_s = self.params[Param.COMMAND_TIMEOUT_MS] / 1000.0
        last = self._last_command_t_s
        if not self.failsafe & FailsafeFlag.COMMAND_TIMEOUT and (last is None or t_s - last > timeout_s):
            self.failsafe |= FailsafeFlag.COMMAND_TIMEOUT | FailsafeFlag.LANDING
            self.command_timeouts += 1
            self._emit("failsafe", reason="command_timeout")
        if self.failsafe & FailsafeFlag.LANDING:
            self._thrust_n = max(0.0, self._thrust_n - self.settings.landing_thrust_rate_nps * dt_s)
            self._attitude = (0.0, 0.0, 0.0)
            self.motion.apply_command(t_s, True, 0.0, 0.0, 0.0, self._thrust_n)
            if self.motion.on_ground:
                self._disarm("failsafe" if self.failsafe & FailsafeFlag.COMMAND_TIMEOUT else "land")
