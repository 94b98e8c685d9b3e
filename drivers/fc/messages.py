"""Typed messages of the flight-controller protocol, version 1 (docs/fc-protocol.md).

Every message is a frozen, slotted dataclass. Vectors are in frame Q (body, NED: x forward, y right,
z down) and in SI units. Wire layouts live in `protocol.py`; this module only says what a message means.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

PROTOCOL_VERSION = 1
STANDARD_GRAVITY_MPS2 = 9.80665


class ArmAction(enum.IntEnum):
    """What an ArmRequest asks of the flight controller."""

    DISARM = 0
    """Stop the motors at once (only safe on the ground)."""
    ARM = 1
    """Spin up to idle; attitude commands are obeyed from now on."""
    LAND = 2
    """The FC's own controlled descent: level, ramp thrust down, disarm on touchdown."""


class AckResult(enum.IntEnum):
    """Outcome of a request, as reported by the flight controller (docs/fc-protocol.md, "Behaviour")."""

    OK = 0
    REJECTED = 1
    """Well formed but not allowed in the FC's current state: ARM or PARAM_SET before a HELLO of the
    FC's version, ARM during a controlled descent, ARM while the battery is below LOW_BATTERY_V."""
    UNKNOWN_PARAM = 2
    """PARAM_GET / PARAM_SET of a parameter id the FC does not have."""
    OUT_OF_RANGE = 3
    """PARAM_SET outside the parameter's bounds, or not integral for an integer parameter."""
    MALFORMED = 4
    """The payload has the wrong length for its id, a NaN/inf value, or an unknown enum value."""


class FailsafeFlag(enum.IntFlag):
    """Bits of Status.failsafe_flags. COMMAND_TIMEOUT and LOW_BATTERY latch until the next successful
    ARM; LANDING is set while a controlled descent runs and cleared when it ends (disarmed)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    """Armed and no attitude command for the FC's command timeout: levelling, descending, disarming."""
    LOW_BATTERY = 2
    """The battery stayed below LOW_BATTERY_V for LOW_BATTERY_DELAY_S: descending (or disarmed on the ground)."""
    LANDING = 4
    """A controlled descent (LAND request or failsafe) is in progress."""


class Param(enum.IntEnum):
    """Low-level controller settings readable and writable over the control channel."""

    ROLL_KP = 1
    ROLL_KD = 2
    PITCH_KP = 3
    PITCH_KD = 4
    YAW_RATE_KP = 5
    YAW_RATE_KI = 6
    COMMAND_TIMEOUT_MS = 7
    THRUST_MAX_N = 8
    LOW_BATTERY_V = 9
    """Battery voltage below which the FC lands (0 disables the check)."""


# Bounds the FC enforces on each parameter (inclusive); out of range -> AckResult.OUT_OF_RANGE.
PARAM_BOUNDS: dict[Param, tuple[float, float]] = {
    Param.ROLL_KP: (0.0, 50.0),
    Param.ROLL_KD: (0.0, 10.0),
    Param.PITCH_KP: (0.0, 50.0),
    Param.PITCH_KD: (0.0, 10.0),
    Param.YAW_RATE_KP: (0.0, 20.0),
    Param.YAW_RATE_KI: (0.0, 20.0),
    Param.COMMAND_TIMEOUT_MS: (100.0, 2000.0),
    Param.THRUST_MAX_N: (1.0, 60.0),
    Param.LOW_BATTERY_V: (0.0, 60.0),
}

INTEGER_PARAMS: frozenset[Param] = frozenset({Param.COMMAND_TIMEOUT_MS})
"""Parameters that take only integral values (a float32 on the wire, like every parameter)."""

LOW_BATTERY_DELAY_S = 1.0
"""How long the battery must stay below LOW_BATTERY_V before the FC acts: motor load sags the
voltage for moments without the battery being empty."""


# ---------------------------------------------------------------- flight controller -> companion


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One accelerometer + gyroscope sample, sensor channel, 500 Hz."""

    seq: int
    """Sensor-channel sequence number, uint16, wraps."""
    t_fc_us: int
    """FC clock at sampling, microseconds, unwrapped from the 32-bit wire value."""
    t_rx_s: float
    """Local monotonic time at which the frame's last byte arrived."""
    accel_q_mps2: tuple[float, float, float]
    """Specific force in Q; level and at rest it reads (0, 0, -g)."""
    gyro_q_radps: tuple[float, float, float]
    """Angular rate in Q, positive by the right-hand rule about each axis."""


@dataclass(frozen=True, slots=True)
class HelloAck:
    """The FC's answer to Hello: the handshake completes when versions agree."""

    seq: int
    """Control-channel sequence number."""
    t_rx_s: float
    """Local monotonic receive time."""
    protocol_version: int
    """Protocol version the FC speaks."""
    firmware_major: int
    """FC firmware major version."""
    firmware_minor: int
    """FC firmware minor version."""
    imu_rate_hz: int
    """Nominal IMU sample rate."""


@dataclass(frozen=True, slots=True)
class Status:
    """Low-rate FC status (about 10 Hz)."""

    seq: int
    """Control-channel sequence number."""
    t_rx_s: float
    """Local monotonic receive time."""
    t_fc_us: int
    """FC clock, microseconds, unwrapped."""
    battery_v: float
    """Battery voltage, volts."""
    armed: bool
    """Motors armed."""
    failsafe_flags: FailsafeFlag
    """Latched failsafe bits."""
    fc_rx_crc_errors: int
    """Frames the FC dropped for a bad CRC (its own counter, uint16, wraps)."""
    fc_rx_frames: int
    """Frames with a valid CRC the FC received from the companion, whatever their content (uint32, wraps)."""
    fc_command_timeouts: int
    """How often the FC's command timeout fired since boot."""
    last_command_age_ms: int
    """Milliseconds since the FC last accepted (obeyed) an attitude command; 65535 before the first
    one since boot, and saturating there. Commands it ignores (disarmed, descending) do not count."""


@dataclass(frozen=True, slots=True)
class Ack:
    """The FC's answer to an ArmRequest."""

    seq: int
    """Control-channel sequence number."""
    t_rx_s: float
    """Local monotonic receive time."""
    request_seq: int
    """Sequence number of the request answered."""
    request_msg_id: int
    """Message id of the request answered."""
    result: AckResult
    """Outcome."""


@dataclass(frozen=True, slots=True)
class ParamValue:
    """The FC's answer to ParamGet or ParamSet: the value now in force."""

    seq: int
    """Control-channel sequence number."""
    t_rx_s: float
    """Local monotonic receive time."""
    request_seq: int
    """Sequence number of the request answered."""
    param: int
    """Parameter id (a Param value if known)."""
    result: AckResult
    """Outcome; on error `value` is the unchanged current value (NaN if the id is unknown)."""
    value: float
    """Value in force after the request."""


# ---------------------------------------------------------------- companion -> flight controller


@dataclass(frozen=True, slots=True)
class Hello:
    """Opens the control channel; the FC answers HelloAck."""

    protocol_version: int = PROTOCOL_VERSION
    """Protocol version the companion speaks."""


@dataclass(frozen=True, slots=True)
class AttitudeCommand:
    """Set-points for the FC's near-hovering attitude controller."""

    roll_rad: float
    """Roll set-point, radians, positive right wing down."""
    pitch_rad: float
    """Pitch set-point, radians, positive nose up."""
    yaw_rate_radps: float
    """Yaw-rate set-point about Z_Q, rad/s, positive clockwise seen from above."""
    thrust_n: float
    """Total thrust magnitude, newtons, >= 0 (acts along -Z_Q)."""


@dataclass(frozen=True, slots=True)
class ArmRequest:
    """Arm, disarm or land; the FC answers Ack."""

    action: ArmAction
    """Requested action."""


@dataclass(frozen=True, slots=True)
class ParamGet:
    """Read one parameter; the FC answers ParamValue."""

    param: int
    """Parameter id."""


@dataclass(frozen=True, slots=True)
class ParamSet:
    """Write one parameter; the FC answers ParamValue with the value in force."""

    param: int
    """Parameter id."""
    value: float
    """Requested value."""


FcEvent = ImuSample | HelloAck | Status | Ack | ParamValue
CompanionMessage = Hello | AttitudeCommand | ArmRequest | ParamGet | ParamSet
