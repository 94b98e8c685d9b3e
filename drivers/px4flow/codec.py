"""PX4Flow MAVLink stream -> FlowSample, with pymavlink used only as a parser.

OPTICAL_FLOW_RAD (106) is the primary source; OPTICAL_FLOW (100) is used only while no
OPTICAL_FLOW_RAD has arrived for `rad_timeout_s` (older firmware, or a misconfigured stream).
Validity rules (facts.md): integration_time_us = 0 means no good frame in the window; a distance
of 0.0 (or below) means no sonar reading; quality is passed on for the estimator's threshold.
Messages from other systems than the configured PX4Flow (sysid 81, compid 50) are ignored and
counted. Garbage never raises: robust parsing turns it into counted parse errors.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink

from drivers.px4flow.flow import body_flow_rates

PX4FLOW_SYSID = 81
PX4FLOW_COMPID = 50


@dataclass(frozen=True, slots=True)
class FlowSample:
    """One optical-flow message, converted for the estimator."""

    t_sensor_us: int
    """PX4Flow clock at the end of the integration window (time_usec)."""
    t_rx_s: float
    """Local monotonic receive time."""
    source: str
    """"optical_flow_rad" or "optical_flow" (the fallback)."""
    rate_q_per_s: tuple[float, float] | None
    """Rotation-compensated flow as (v_x, v_y) / range in Q, 1/s; None when the window had no data."""
    quality: int
    """0 (no texture) .. 255."""
    integration_time_s: float
    range_m: float | None
    """Sonar distance along the sensor axis, metres; None when invalid."""
    range_t_sensor_us: int | None
    """PX4Flow clock when the sonar reading was taken."""
    range_is_new: bool
    """False when the message repeats the previous sonar reading (flow runs faster than the sonar)."""


@dataclass
class Px4FlowStats:
    bytes_received: int = 0
    rad_messages: int = 0
    flow_messages: int = 0
    """OPTICAL_FLOW messages used as the fallback."""
    flow_messages_ignored: int = 0
    """OPTICAL_FLOW messages ignored because OPTICAL_FLOW_RAD is streaming."""
    heartbeats: int = 0
    other_messages: int = 0
    foreign_messages: int = 0
    """From another system or component than the PX4Flow."""
    parse_errors: int = 0
    invalid_values: int = 0
    no_data_windows: int = 0


class Px4FlowDecoder:
    """Bytes in (with their receive time), FlowSamples out."""

    def __init__(self, mount_yaw_deg: int = 0, sensor_compensates: bool = False, rad_timeout_s: float = 0.5,
                 sysid: int = PX4FLOW_SYSID, compid: int = PX4FLOW_COMPID):
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._mount_yaw_deg = mount_yaw_deg
        self._sensor_compensates = sensor_compensates
        self._rad_timeout_s = rad_timeout_s
        self._sysid, self._compid = sysid, compid
        self._last_rad_rx_s = -math.inf
        self._last_range_t_us: int | None = None
        self.stats = Px4FlowStats()

    def receive_data(self, data: bytes, t_rx_s: float) -> list[FlowSample]:
        self.stats.bytes_received += len(data)
        messages = self._parser.parse_buffer(data) or []
        out = []
        for message in messages:
            sample = self._handle(message, t_rx_s)
            if sample is not None:
                out.append(sample)
        return out

    def _handle(self, message, t_rx_s: float) -> FlowSample | None:
        kind = message.get_type()
        if kind in ("BAD_DATA", "BAD_SIGNATURE") or kind.startswith("UNKNOWN"):
            self.stats.parse_errors += 1
            return None
        if (message.get_srcSystem(), message.get_srcComponent()) != (self._sysid, self._compid):
            self.stats.foreign_messages += 1
            return None
        if kind == "OPTICAL_FLOW_RAD":
            return self._from_rad(message, t_rx_s)
        if kind == "OPTICAL_FLOW":
            if t_rx_s - self._last_rad_rx_s <= self._rad_timeout_s:
                self.stats.flow_messages_ignored += 1
                return None
            return self._from_flow(message, t_rx_s)
        if kind == "HEARTBEAT":
            self.stats.heartbeats += 1
        else:
            self.stats.other_messages += 1
        return None

    def _from_rad(self, m, t_rx_s: float) -> FlowSample | None:
        values = (m.integrated_x, m.integrated_y, m.integrated_xgyro, m.integrated_ygyro, m.distance)
        if not all(math.isfinite(v) for v in values):
            self.stats.invalid_values += 1
            return None
        self.stats.rad_messages += 1
        self._last_rad_rx_s = t_rx_s
        rates = body_flow_rates(m.integrated_x, m.integrated_y, m.integrated_xgyro, m.integrated_ygyro,
                                m.integration_time_us, self._mount_yaw_deg, self._sensor_compensates)
        if rates is None:
            self.stats.no_data_windows += 1
        range_m = m.distance if m.distance > 0.0 else None
        range_t = m.time_usec - m.time_delta_distance_us if range_m is not None else None
        is_new = range_t is not None and range_t != self._last_range_t_us
        if is_new:
            self._last_range_t_us = range_t
        return FlowSample(m.time_usec, t_rx_s, "optical_flow_rad", rates, m.quality, m.integration_time_us * 1e-6,
                          range_m, range_t, is_new)

    def _from_flow(self, m, t_rx_s: float) -> FlowSample | None:
        if not all(math.isfinite(v) for v in (m.flow_comp_m_x, m.flow_comp_m_y, m.ground_distance)):
            self.stats.invalid_values += 1
            return None
        self.stats.flow_messages += 1
        range_m = m.ground_distance if m.ground_distance > 0.0 else None
        rates = None
        if range_m is not None and m.quality > 0:
            # flow_comp_m_* are sensor-frame velocities scaled by the sonar: undo the scale.
            sensor_vx, sensor_vy = m.flow_comp_m_x / range_m, m.flow_comp_m_y / range_m
            yaw = math.radians(self._mount_yaw_deg)
            c, s = round(math.cos(yaw)), round(math.sin(yaw))
            rates = (c * sensor_vx - s * sensor_vy, s * sensor_vx + c * sensor_vy)
        else:
            self.stats.no_data_windows += 1
        return FlowSample(m.time_usec, t_rx_s, "optical_flow", rates, m.quality, 0.0, range_m,
                          m.time_usec if range_m is not None else None, range_m is not None)

    def stats_dict(self) -> dict[str, int]:
        out = asdict(self.stats)
        out["mavlink_receive_errors"] = self._parser.total_receive_errors
        return out
