"""Emulated PX4Flow: MAVLink 1 from sysid 81 / compid 50, written by pymavlink's own encoder.

`Px4FlowEmulator` is sans-IO like the FC emulator: `tick(t_s)` returns the bytes due by `t_s`
(OPTICAL_FLOW_RAD at the configured rate, optionally OPTICAL_FLOW, a HEARTBEAT each second), and
`receive_data` swallows whatever the companion writes (the real sensor ignores it too).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from drivers.px4flow.codec import PX4FLOW_COMPID, PX4FLOW_SYSID
from drivers.px4flow.flow import body_flow_rates
from sim.px4flow_model import FOCAL_LENGTH_PX, Px4FlowModel


@dataclass(frozen=True, slots=True)
class Px4FlowEmulatorSettings:
    flow_rate_hz: float = 50.0
    """BFLOW_RATE; the firmware default is 10 Hz, 50 Hz is recommended (docs/px4flow.md)."""
    sonar_rate_hz: float = 10.0
    messages: str = "rad"
    """"rad" (OPTICAL_FLOW_RAD), "flow" (OPTICAL_FLOW only, like old firmware) or "both"."""


class Px4FlowEmulator:
    def __init__(self, model: Px4FlowModel, settings: Px4FlowEmulatorSettings = Px4FlowEmulatorSettings()):
        self.model = model
        self.settings = settings
        self._mav = mavlink.MAVLink(None, srcSystem=PX4FLOW_SYSID, srcComponent=PX4FLOW_COMPID)
        self._flow_index = 1
        self._sonar_index = 0
        self._heartbeat_index = 0
        self._sonar: tuple[float, float] = (0.0, 0.0)  # (time, reading)
        self.bytes_ignored = 0

    def receive_data(self, data: bytes, t_s: float) -> bytes:
        self.bytes_ignored += len(data)
        return b""

    def _pack(self, message) -> bytes:
        frame = message.pack(self._mav, force_mavlink1=True)
        self._mav.seq = (self._mav.seq + 1) % 256  # pack() alone does not count, send() would
        return frame

    def tick(self, t_s: float) -> bytes:
        out = bytearray()
        period = 1.0 / self.settings.flow_rate_hz
        while self._flow_index * period <= t_s:
            t1 = self._flow_index * period
            sonar_period = 1.0 / self.settings.sonar_rate_hz
            while self._sonar_index * sonar_period <= t1:
                sonar_t = self._sonar_index * sonar_period
                self._sonar = (sonar_t, self.model.sonar(sonar_t))
                self._sonar_index += 1
            out += self._flow_messages(t1 - period, t1)
            self._flow_index += 1
        while self._heartbeat_index <= t_s:
            out += self._pack(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            self._heartbeat_index += 1
        return bytes(out)

    def _flow_messages(self, t0: float, t1: float) -> bytes:
        w = self.model.window(t0, t1)
        sonar_t, distance = self._sonar
        time_usec = round(t1 * 1e6)
        delta_distance_us = round((t1 - sonar_t) * 1e6)
        out = b""
        if self.settings.messages in ("rad", "both"):
            out += self._pack(mavlink.MAVLink_optical_flow_rad_message(
                time_usec, 0, w.integration_time_us, w.integrated_x, w.integrated_y, w.integrated_xgyro,
                w.integrated_ygyro, w.integrated_zgyro, w.temperature_cdeg, w.quality, delta_distance_us, distance))
        if self.settings.messages in ("flow", "both"):
            rates = body_flow_rates(w.integrated_x, w.integrated_y, w.integrated_xgyro, w.integrated_ygyro,
                                    w.integration_time_us, 0)
            sensor = (0.0, 0.0) if rates is None else rates
            scale = distance if distance > 0.0 else 0.0
            out += self._pack(mavlink.MAVLink_optical_flow_message(
                time_usec, 0, round(w.integrated_x * FOCAL_LENGTH_PX), round(w.integrated_y * FOCAL_LENGTH_PX),
                sensor[0] * scale, sensor[1] * scale, w.quality if rates is not None else 0,
                distance if distance > 0.0 else -1.0))
        return out
