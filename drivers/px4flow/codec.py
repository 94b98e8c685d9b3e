"""PX4Flow MAVLink stream -> FlowSample: our own framer (mavlink_framing.py), payloads unpacked here.

OPTICAL_FLOW_RAD (106) is the primary source; OPTICAL_FLOW (100) is used only while no
OPTICAL_FLOW_RAD has arrived for `rad_timeout_s` (older firmware, or a misconfigured stream).
Validity rules (facts.md): integration_time_us = 0 means no good frame in the window; a distance
of 0.0 (or below) means no sonar reading; quality is passed on for the estimator's threshold.
Messages from other systems than the configured PX4Flow (sysid 81, compid 50) are ignored and
counted. Garbage never raises: the framer drops it byte by byte and counts it.

pymavlink supplies only the message definitions (struct layout, field order, CRC_EXTRA); the
messages we use are unpacked with `struct` directly instead of through pymavlink message objects:
the whole path, bytes to FlowSample, runs about 1.7x as fast as pymavlink's parser alone
(`companiond bench --only px4flow`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink

from drivers.px4flow.flow import body_flow_rates
from drivers.px4flow.mavlink_framing import (
    DEFAULT_MAX_BUFFERED_BYTES,
    MAX_FRAME_BYTES,
    MavlinkFramer,
    slotted_constructor,
)

PX4FLOW_SYSID = 81
PX4FLOW_COMPID = 50

MSG_ID_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_ID_OPTICAL_FLOW = mavlink.MAVLINK_MSG_ID_OPTICAL_FLOW
MSG_ID_OPTICAL_FLOW_RAD = mavlink.MAVLINK_MSG_ID_OPTICAL_FLOW_RAD


def _layout(cls: type, expected_fields: list[str]) -> struct.Struct:
    """pymavlink's wire layout of a message, after checking the field order we unpack by.

    The order is fixed by the MAVLink standard; the check turns a broken pymavlink into an
    ImportError instead of silently swapped fields.
    """
    fields = list(cls.ordered_fieldnames)  # type: ignore[attr-defined]
    if fields[: len(expected_fields)] != expected_fields:
        raise ImportError(f"pymavlink's {cls.__name__} has wire order {fields}, expected {expected_fields}")
    return struct.Struct(cls.unpacker.format)  # type: ignore[attr-defined]


_RAD = _layout(mavlink.MAVLink_optical_flow_rad_message, [
    "time_usec", "integration_time_us", "integrated_x", "integrated_y", "integrated_xgyro", "integrated_ygyro",
    "integrated_zgyro", "time_delta_distance_us", "distance", "temperature", "sensor_id", "quality"])
# OPTICAL_FLOW's MAVLink 2 extensions (flow_rate_x/y) follow the base fields and are not used.
_FLOW = _layout(mavlink.MAVLink_optical_flow_message, [
    "time_usec", "flow_comp_m_x", "flow_comp_m_y", "ground_distance", "flow_x", "flow_y", "sensor_id", "quality"])
_RAD_BYTES = _RAD.size
_FLOW_BYTES = _FLOW.size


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


_new_sample = slotted_constructor(FlowSample)


@dataclass
class Px4FlowStats:
    """Counters of the decoder's message rules; the framer's own counters are in `stats_dict`."""

    bytes_received: int = 0
    rad_messages: int = 0
    flow_messages: int = 0
    """OPTICAL_FLOW messages used as the fallback."""
    flow_messages_ignored: int = 0
    """OPTICAL_FLOW messages ignored because OPTICAL_FLOW_RAD is streaming."""
    heartbeats: int = 0
    other_messages: int = 0
    """Frames of other message ids from the PX4Flow (CRC checked, not decoded)."""
    foreign_messages: int = 0
    """From another system or component than the PX4Flow."""
    parse_errors: int = 0
    """Frames the framer refused: failed CRC, impossible length or unknown incompat flag."""
    invalid_values: int = 0
    no_data_windows: int = 0


class Px4FlowDecoder:
    """Bytes in (with their receive time), FlowSamples out."""

    def __init__(self, mount_yaw_deg: int = 0, sensor_compensates: bool = False, rad_timeout_s: float = 0.5,
                 sysid: int = PX4FLOW_SYSID, compid: int = PX4FLOW_COMPID,
                 max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES):
        self._framer = MavlinkFramer(max_buffered_bytes=max_buffered_bytes)
        # Feed the framer at most this much before draining it, so a large read never reaches its
        # cap: whole, byte-by-byte and chunked input then decode identically.
        self._feed_bytes = max_buffered_bytes - MAX_FRAME_BYTES
        self._mount_yaw_deg = mount_yaw_deg
        yaw = math.radians(mount_yaw_deg)
        self._cos_yaw, self._sin_yaw = round(math.cos(yaw)), round(math.sin(yaw))
        self._sensor_compensates = sensor_compensates
        self._rad_timeout_s = rad_timeout_s
        self._sysid, self._compid = sysid, compid
        self._last_rad_rx_s = -math.inf
        self._last_range_t_us: int | None = None
        self.stats = Px4FlowStats()

    def receive_data(self, data: bytes, t_rx_s: float) -> list[FlowSample]:
        """Samples completed by `data`, which arrived at local time `t_rx_s`."""
        self.stats.bytes_received += len(data)
        framer = self._framer
        next_frame = framer.next_frame_fields
        handle, from_rad = self._handle, self._from_rad
        sysid, compid = self._sysid, self._compid
        out: list[FlowSample] = []
        step = self._feed_bytes
        for offset in range(0, len(data), step):
            framer.receive_data(data[offset: offset + step] if len(data) > step else data)
            while (frame := next_frame()) is not None:
                _version, _seq, frame_sysid, frame_compid, msg_id, payload, _signed = frame
                # The PX4Flow's own OPTICAL_FLOW_RAD is nearly every frame: straight to its decoder.
                if msg_id == MSG_ID_OPTICAL_FLOW_RAD and frame_sysid == sysid and frame_compid == compid:
                    sample = from_rad(payload, t_rx_s)
                else:
                    sample = handle(frame_sysid, frame_compid, msg_id, payload, t_rx_s)
                if sample is not None:
                    out.append(sample)
        framed = framer.stats
        self.stats.parse_errors = framed.crc_errors + framed.bad_lengths + framed.incompat_refused
        return out

    def _handle(self, sysid: int, compid: int, msg_id: int, payload: bytes, t_rx_s: float) -> FlowSample | None:
        if sysid != self._sysid or compid != self._compid:
            self.stats.foreign_messages += 1
            return None
        if msg_id == MSG_ID_OPTICAL_FLOW_RAD:
            return self._from_rad(payload, t_rx_s)
        if msg_id == MSG_ID_OPTICAL_FLOW:
            if t_rx_s - self._last_rad_rx_s <= self._rad_timeout_s:
                self.stats.flow_messages_ignored += 1
                return None
            return self._from_flow(payload, t_rx_s)
        if msg_id == MSG_ID_HEARTBEAT:
            self.stats.heartbeats += 1
        else:
            self.stats.other_messages += 1
        return None

    def _from_rad(self, payload: bytes, t_rx_s: float) -> FlowSample | None:
        if len(payload) < _RAD_BYTES:
            payload += bytes(_RAD_BYTES - len(payload))  # MAVLink 2 truncates trailing zeros
        (time_usec, integration_time_us, ix, iy, gx, gy, _gz, time_delta_distance_us, distance, _temperature,
         _sensor_id, quality) = _RAD.unpack_from(payload)
        # One test for five values: the sum of float32 values is finite exactly when each one is.
        if not math.isfinite(ix + iy + gx + gy + distance):
            self.stats.invalid_values += 1
            return None
        self.stats.rad_messages += 1
        self._last_rad_rx_s = t_rx_s
        rates = body_flow_rates(ix, iy, gx, gy, integration_time_us, self._mount_yaw_deg, self._sensor_compensates)
        if rates is None:
            self.stats.no_data_windows += 1
        if distance > 0.0:
            range_m: float | None = distance
            range_t: int | None = time_usec - time_delta_distance_us
            is_new = range_t != self._last_range_t_us
            if is_new:
                self._last_range_t_us = range_t
        else:
            range_m = range_t = None
            is_new = False
        return _new_sample(time_usec, t_rx_s, "optical_flow_rad", rates, quality, integration_time_us * 1e-6,
                          range_m, range_t, is_new)

    def _from_flow(self, payload: bytes, t_rx_s: float) -> FlowSample | None:
        if len(payload) < _FLOW_BYTES:
            payload += bytes(_FLOW_BYTES - len(payload))
        time_usec, comp_x, comp_y, ground_distance, _fx, _fy, _sensor_id, quality = _FLOW.unpack_from(payload)[:8]
        if not math.isfinite(comp_x + comp_y + ground_distance):
            self.stats.invalid_values += 1
            return None
        self.stats.flow_messages += 1
        range_m = ground_distance if ground_distance > 0.0 else None
        rates = None
        if range_m is not None and quality > 0:
            # flow_comp_m_* are sensor-frame velocities scaled by the sonar: undo the scale.
            sensor_vx, sensor_vy = comp_x / range_m, comp_y / range_m
            c, s = self._cos_yaw, self._sin_yaw
            rates = (c * sensor_vx - s * sensor_vy, s * sensor_vx + c * sensor_vy)
        else:
            self.stats.no_data_windows += 1
        return FlowSample(time_usec, t_rx_s, "optical_flow", rates, quality, 0.0, range_m,
                          time_usec if range_m is not None else None, range_m is not None)

    def stats_dict(self) -> dict[str, int]:
        """The decoder's counters, the framer's, and `mavlink_receive_errors` (the framer's error events)."""
        out = asdict(self.stats)
        framed = self._framer.stats
        out.update((key, value) for key, value in asdict(framed).items() if key != "bytes_received")
        out["buffered_bytes"] = self._framer.buffered_bytes
        out["mavlink_receive_errors"] = framed.errors
        return out
