"""Sans-IO codec of the flight-controller serial protocol, version 1 (docs/fc-protocol.md).

Bytes go in with `receive_data`, typed events come out of `next_event` (or NEED_DATA); messages go
in to `send` and bytes come out. Nothing here touches a port or a clock: the caller passes the local
receive time with the bytes.

Frame: sync A5 5A | length u8 | msg_id u8 | seq u16 | payload (length bytes) | CRC-16/CCITT-FALSE u16,
little-endian, CRC over length..payload. A bad CRC drops one byte and hunts for the next sync.
"""

from __future__ import annotations

import collections
import enum
import math
import struct
from binascii import crc_hqx
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field

from drivers.fc.messages import (
    PROTOCOL_VERSION,
    STANDARD_GRAVITY_MPS2,
    Ack,
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    CompanionMessage,
    FailsafeFlag,
    FcEvent,
    Hello,
    HelloAck,
    ImuSample,
    ParamGet,
    ParamSet,
    ParamValue,
    Status,
)

SYNC = b"\xa5\x5a"
HEADER_SIZE = 6
CRC_SIZE = 2
MAX_PAYLOAD = 64
MAX_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
DEFAULT_MAX_BUFFERED_BYTES = 4096

# Fixed IMU scaling of protocol version 1: the MPU-6000's +-8 g and +-1000 deg/s ranges.
ACCEL_LSB_PER_G = 4096.0
GYRO_LSB_PER_DPS = 32.8
ACCEL_MPS2_PER_LSB = STANDARD_GRAVITY_MPS2 / ACCEL_LSB_PER_G
GYRO_RADPS_PER_LSB = math.radians(1.0) / GYRO_LSB_PER_DPS


class MsgId(enum.IntEnum):
    """Message ids; below 0x40 is the sensor channel, the rest the control channel."""

    IMU = 0x01
    HELLO = 0x40
    HELLO_ACK = 0x41
    ATTITUDE = 0x42
    ARM = 0x43
    PARAM_GET = 0x44
    PARAM_SET = 0x45
    STATUS = 0x50
    ACK = 0x51
    PARAM_VALUE = 0x52


class Channel(enum.IntEnum):
    """The two logical channels sharing the port; each has its own sequence counter per direction."""

    SENSOR = 0
    CONTROL = 1


def channel_of(msg_id: int) -> Channel:
    """The logical channel a message id belongs to."""
    return Channel.SENSOR if msg_id < 0x40 else Channel.CONTROL


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA = _NeedData()
"""Returned by next_event when the buffer holds no complete frame."""


class LocalProtocolError(Exception):
    """This side tried something the protocol does not allow (our fault, not the peer's)."""


@dataclass
class DecoderStats:
    """Counters of one decoder; exact, never reset."""

    bytes_received: int = 0
    frames: int = 0
    """Frames with a valid CRC, whatever their content."""
    crc_errors: int = 0
    resyncs: int = 0
    """Times the decoder lost frame alignment and had to hunt for the next sync."""
    bytes_discarded: int = 0
    oversize_frames: int = 0
    """Headers announcing more than MAX_PAYLOAD bytes."""
    unknown_ids: int = 0
    malformed_payloads: int = 0
    """Known id, wrong payload length."""
    invalid_values: int = 0
    """Decoded, but a value was NaN, infinite or out of its enum: rejected."""
    seq_gaps: int = 0
    """Plausible forward jumps of a channel's sequence number (frames of known ids only)."""
    frames_lost: int = 0
    """Sum of the frames missing at those gaps."""
    seq_resyncs: int = 0
    """Implausible jumps (backwards, or more than MAX_PLAUSIBLE_GAP forwards) that the next frame
    confirmed: the peer restarted or the line was out for long. Nothing is counted as lost."""
    seq_outliers: int = 0
    """Frames whose sequence number fitted neither the stream before nor the frame after: spurious
    (e.g. garbage that passed the CRC by chance). Dropped where the decoder holds suspects."""
    buffer_overflows: int = 0
    """Times unread bytes exceeded the cap and the oldest were dropped."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class _Unwrap32:
    """Unwraps a 32-bit microsecond counter into a monotonic Python int (small steps back allowed)."""

    __slots__ = ("_last_raw", "_value")

    def __init__(self) -> None:
        self._last_raw: int | None = None
        self._value = 0

    def __call__(self, raw: int) -> int:
        if self._last_raw is None:
            self._value = raw
        else:
            delta = (raw - self._last_raw) & 0xFFFFFFFF
            if delta >= 0x80000000:
                delta -= 0x100000000
            self._value += delta
        self._last_raw = raw
        return self._value


# A payload decoder turns (seq, t_rx_s, buffer, offset, clock unwrapper) into an event, or None when
# a value is invalid (NaN, unknown enum): the frame is then counted as rejected.
Buffer = bytes | bytearray
PayloadDecoder = Callable[[int, float, Buffer, int, _Unwrap32], object | None]


@dataclass(frozen=True, slots=True)
class PayloadSpec:
    """How one message id is laid out on the wire."""

    size: int
    decode: PayloadDecoder


_IMU = struct.Struct("<I6h")
_HELLO = struct.Struct("<B")
_HELLO_ACK = struct.Struct("<BBBH")
_ATTITUDE = struct.Struct("<4f")
_ARM = struct.Struct("<B")
_PARAM_GET = struct.Struct("<B")
_PARAM_SET = struct.Struct("<Bf")
_STATUS = struct.Struct("<IHBBHIHH")
_ACK = struct.Struct("<HBB")
_PARAM_VALUE = struct.Struct("<HBBf")

_ACK_RESULTS = frozenset(int(r) for r in AckResult)
_ARM_ACTIONS = frozenset(int(a) for a in ArmAction)
_FAILSAFE_MASK = int(FailsafeFlag.COMMAND_TIMEOUT | FailsafeFlag.LOW_BATTERY | FailsafeFlag.LANDING)


def _decode_imu(seq: int, t_rx_s: float, buf: Buffer, off: int, unwrap: _Unwrap32) -> ImuSample:
    t, ax, ay, az, gx, gy, gz = _IMU.unpack_from(buf, off)
    a = ACCEL_MPS2_PER_LSB
    g = GYRO_RADPS_PER_LSB
    return ImuSample(seq, unwrap(t), t_rx_s, (ax * a, ay * a, az * a), (gx * g, gy * g, gz * g))


def _decode_hello_ack(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> HelloAck:
    version, major, minor, rate = _HELLO_ACK.unpack_from(buf, off)
    return HelloAck(seq, t_rx_s, version, major, minor, rate)


def _decode_status(seq: int, t_rx_s: float, buf: Buffer, off: int, unwrap: _Unwrap32) -> Status | None:
    t, mv, armed, flags, crc_err, rx_frames, timeouts, age = _STATUS.unpack_from(buf, off)
    if armed > 1 or flags & ~_FAILSAFE_MASK:
        return None
    return Status(seq, t_rx_s, unwrap(t), mv / 1000.0, bool(armed), FailsafeFlag(flags), crc_err,
                  rx_frames, timeouts, age)


def _decode_ack(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Ack | None:
    request_seq, request_id, result = _ACK.unpack_from(buf, off)
    if result not in _ACK_RESULTS:
        return None
    return Ack(seq, t_rx_s, request_seq, request_id, AckResult(result))


def _decode_param_value(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> ParamValue | None:
    request_seq, param, result, value = _PARAM_VALUE.unpack_from(buf, off)
    if result not in _ACK_RESULTS or (result == AckResult.OK and not math.isfinite(value)):
        return None
    return ParamValue(seq, t_rx_s, request_seq, param, AckResult(result), value)


@dataclass(frozen=True, slots=True)
class Request:
    """A companion message as the flight controller receives it."""

    seq: int
    """Control-channel sequence number, echoed in the answer."""
    t_rx_s: float
    """Receive time on the FC side."""
    message: CompanionMessage
    """The decoded message."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _decode_hello(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Request:
    return Request(seq, t_rx_s, Hello(_HELLO.unpack_from(buf, off)[0]))


def _decode_attitude(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Request | None:
    roll, pitch, yaw_rate, thrust = _ATTITUDE.unpack_from(buf, off)
    if not _finite(roll, pitch, yaw_rate, thrust) or thrust < 0.0:
        return None
    return Request(seq, t_rx_s, AttitudeCommand(roll, pitch, yaw_rate, thrust))


def _decode_arm(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Request | None:
    (action,) = _ARM.unpack_from(buf, off)
    if action not in _ARM_ACTIONS:
        return None
    return Request(seq, t_rx_s, ArmRequest(ArmAction(action)))


def _decode_param_get(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Request:
    return Request(seq, t_rx_s, ParamGet(_PARAM_GET.unpack_from(buf, off)[0]))


def _decode_param_set(seq: int, t_rx_s: float, buf: Buffer, off: int, _u: _Unwrap32) -> Request | None:
    param, value = _PARAM_SET.unpack_from(buf, off)
    if not math.isfinite(value):
        return None
    return Request(seq, t_rx_s, ParamSet(param, value))


FC_TO_COMPANION: Mapping[int, PayloadSpec] = {
    MsgId.IMU: PayloadSpec(_IMU.size, _decode_imu),
    MsgId.HELLO_ACK: PayloadSpec(_HELLO_ACK.size, _decode_hello_ack),
    MsgId.STATUS: PayloadSpec(_STATUS.size, _decode_status),
    MsgId.ACK: PayloadSpec(_ACK.size, _decode_ack),
    MsgId.PARAM_VALUE: PayloadSpec(_PARAM_VALUE.size, _decode_param_value),
}

COMPANION_TO_FC: Mapping[int, PayloadSpec] = {
    MsgId.HELLO: PayloadSpec(_HELLO.size, _decode_hello),
    MsgId.ATTITUDE: PayloadSpec(_ATTITUDE.size, _decode_attitude),
    MsgId.ARM: PayloadSpec(_ARM.size, _decode_arm),
    MsgId.PARAM_GET: PayloadSpec(_PARAM_GET.size, _decode_param_get),
    MsgId.PARAM_SET: PayloadSpec(_PARAM_SET.size, _decode_param_set),
}


@dataclass(frozen=True, slots=True)
class Malformed:
    """A frame of a known id whose payload has the wrong length or an invalid value.

    Only decoders built with `report_malformed=True` return it (the flight controller's side, which
    answers MALFORMED to a request it cannot use); the companion's decoder counts and drops them.
    """

    seq: int
    """Sequence number of the frame (echoed in an answer)."""
    t_rx_s: float
    """Receive time."""
    msg_id: int
    """Message id of the frame."""
    payload: bytes
    """The payload as received."""


MAX_PLAUSIBLE_GAP = 1000
"""A forward sequence jump above this many frames (2 s of IMU at 500 Hz, longer than any timeout of
the link) is not believed from one frame: see FrameDecoder."""


@dataclass
class _Pending:
    """A frame held back until the next frame of its channel says whether its sequence is believable."""

    msg_id: int
    seq: int
    t_rx_s: float
    payload: bytes


class FrameDecoder:
    """Reassembles frames from a byte stream and decodes those listed in `specs`.

    Sequence numbers are tracked per channel for known message ids only. A frame whose number is
    implausible (backwards, or more than MAX_PLAUSIBLE_GAP ahead) is held back when
    `hold_implausible` is set: if the next frame of its channel continues from it, the peer really
    jumped (restart, long outage: `seq_resyncs`) and both are delivered; if the next frame continues
    the old stream, the held one was spurious (`seq_outliers`) and is dropped, so garbage that passed
    the CRC by chance reaches neither the counters of lost frames nor the listeners. Without
    `hold_implausible` (the FC's side: it does not check the companion's numbers) a jump is a resync.
    """

    def __init__(self, specs: Mapping[int, PayloadSpec], max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES,
                 *, hold_implausible: bool = True, report_malformed: bool = False):
        if max_buffered_bytes < MAX_FRAME:
            raise ValueError(f"max_buffered_bytes must be >= {MAX_FRAME}")
        self._specs = dict(specs)
        self._max_buffered = max_buffered_bytes
        self._hold = hold_implausible
        self._report_malformed = report_malformed
        self._buf = bytearray()
        self._pos = 0
        self._t_rx_s = 0.0
        self._in_sync = True
        self._last_seq: list[int | None] = [None, None]
        self._held: list[_Pending | None] = [None, None]
        self._ready: collections.deque[object] = collections.deque()
        self._unwrap = _Unwrap32()
        self.stats = DecoderStats()

    @property
    def buffered_bytes(self) -> int:
        return len(self._buf) - self._pos

    def receive_data(self, data: bytes, t_rx_s: float) -> None:
        """Buffer bytes that arrived at local time `t_rx_s` (stamped on frames they complete)."""
        self.stats.bytes_received += len(data)
        self._t_rx_s = t_rx_s
        buf = self._buf
        if self._pos:
            del buf[: self._pos]
            self._pos = 0
        buf += data
        excess = len(buf) - self._max_buffered
        if excess > 0:
            del buf[:excess]
            self.stats.buffer_overflows += 1
            self._discard(excess)

    def _discard(self, count: int) -> None:
        self.stats.bytes_discarded += count
        if self._in_sync:
            self._in_sync = False
            self.stats.resyncs += 1

    def next_event(self) -> object:
        """The next decoded event, or NEED_DATA."""
        if self._ready:
            return self._ready.popleft()
        buf = self._buf
        n = len(buf)
        stats = self.stats
        while True:
            pos = self._pos
            available = n - pos
            if available == 0:
                return NEED_DATA
            if buf[pos] != 0xA5 or (available > 1 and buf[pos + 1] != 0x5A):
                # Out of alignment: drop everything up to the next sync at once, even when short.
                j = buf.find(SYNC, pos + 1)
                if j < 0:
                    # Keep a trailing A5: it may be the first half of the next sync.
                    j = n - 1 if buf[n - 1] == 0xA5 else n
                self._discard(j - pos)
                self._pos = j
                continue
            if available < HEADER_SIZE + CRC_SIZE:
                return NEED_DATA
            length = buf[pos + 2]
            if length > MAX_PAYLOAD:
                stats.oversize_frames += 1
                self._discard(1)
                self._pos = pos + 1
                continue
            end = pos + HEADER_SIZE + length + CRC_SIZE
            if end > n:
                return NEED_DATA
            if crc_hqx(buf[pos + 2 : end - 2], 0xFFFF) != buf[end - 2] | (buf[end - 1] << 8):
                stats.crc_errors += 1
                self._discard(1)
                self._pos = pos + 1
                continue
            self._pos = end
            self._in_sync = True
            stats.frames += 1
            msg_id = buf[pos + 3]
            spec = self._specs.get(msg_id)
            if spec is None:
                stats.unknown_ids += 1
                continue
            seq = buf[pos + 4] | (buf[pos + 5] << 8)
            channel = 0 if msg_id < 0x40 else 1
            last = self._last_seq[channel]
            gap = 0 if last is None else (seq - last - 1) & 0xFFFF
            held = self._held[channel]
            if held is None and gap == 0:
                self._last_seq[channel] = seq
            elif held is None and gap <= MAX_PLAUSIBLE_GAP:
                stats.seq_gaps += 1
                stats.frames_lost += gap
                self._last_seq[channel] = seq
            elif not self._hold:
                stats.seq_resyncs += 1
                self._last_seq[channel] = seq
            elif not self._settle_held(channel, msg_id, seq, buf, pos, length):
                continue
            event = self._decode(spec, msg_id, seq, self._t_rx_s, buf, pos + HEADER_SIZE, length)
            if event is None:
                continue
            if self._ready:  # a held frame was confirmed just now: it goes first
                self._ready.append(event)
                return self._ready.popleft()
            return event

    def _settle_held(self, channel: int, msg_id: int, seq: int, buf: bytearray, pos: int, length: int) -> bool:
        """Sequence bookkeeping when a frame is implausible or a held one is waiting; True to deliver."""
        stats = self.stats
        held = self._held[channel]
        last = self._last_seq[channel]
        assert last is not None
        if held is not None:
            self._held[channel] = None
            if (seq - held.seq) & 0xFFFF == 1:  # the jump is real: deliver the held frame, then this one
                stats.seq_resyncs += 1
                self._last_seq[channel] = seq
                spec = self._specs[held.msg_id]
                event = self._decode(spec, held.msg_id, held.seq, held.t_rx_s, held.payload, 0, len(held.payload))
                if event is not None:
                    self._ready.append(event)
                return True
            stats.seq_outliers += 1  # the held frame fitted nothing: spurious, dropped
            gap = (seq - last - 1) & 0xFFFF
            if gap <= MAX_PLAUSIBLE_GAP:
                if gap:
                    stats.seq_gaps += 1
                    stats.frames_lost += gap
                self._last_seq[channel] = seq
                return True
        payload = bytes(buf[pos + HEADER_SIZE : pos + HEADER_SIZE + length])
        self._held[channel] = _Pending(msg_id, seq, self._t_rx_s, payload)
        return False

    def _decode(self, spec: PayloadSpec, msg_id: int, seq: int, t_rx_s: float, buf: Buffer,
                offset: int, length: int) -> object | None:
        """The event of one frame, or None (counted) when its payload is unusable."""
        if length != spec.size:
            self.stats.malformed_payloads += 1
        else:
            event = spec.decode(seq, t_rx_s, buf, offset, self._unwrap)
            if event is not None:
                return event
            self.stats.invalid_values += 1
        if self._report_malformed:
            return Malformed(seq, t_rx_s, msg_id, bytes(buf[offset : offset + length]))
        return None

    def events(self) -> list[object]:
        """Every complete event now buffered."""
        out = []
        while (event := self.next_event()) is not NEED_DATA:
            out.append(event)
        return out


class FrameEncoder:
    """Frames payloads, numbering each channel on its own."""

    def __init__(self) -> None:
        self._next_seq = [0, 0]

    def frame(self, msg_id: int, payload: bytes) -> tuple[int, bytes]:
        """(sequence number used, frame bytes)."""
        if len(payload) > MAX_PAYLOAD:
            raise LocalProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
        channel = channel_of(msg_id)
        seq = self._next_seq[channel]
        self._next_seq[channel] = (seq + 1) & 0xFFFF
        body = bytes((len(payload), msg_id, seq & 0xFF, seq >> 8)) + payload
        return seq, SYNC + body + crc_hqx(body, 0xFFFF).to_bytes(2, "little")


def _require_finite(message: object, *values: float) -> None:
    if not _finite(*values):
        raise LocalProtocolError(f"refusing to send non-finite values: {message!r}")


def encode_companion_payload(message: CompanionMessage) -> tuple[int, bytes]:
    """(msg_id, payload) of a companion -> FC message; raises LocalProtocolError on bad values."""
    match message:
        case AttitudeCommand(roll, pitch, yaw_rate, thrust):
            _require_finite(message, roll, pitch, yaw_rate, thrust)
            if thrust < 0.0:
                raise LocalProtocolError(f"thrust must be >= 0 N: {message!r}")
            return MsgId.ATTITUDE, _ATTITUDE.pack(roll, pitch, yaw_rate, thrust)
        case Hello(version):
            return MsgId.HELLO, _HELLO.pack(version)
        case ArmRequest(action):
            return MsgId.ARM, _ARM.pack(int(ArmAction(action)))
        case ParamGet(param):
            return MsgId.PARAM_GET, _PARAM_GET.pack(param)
        case ParamSet(param, value):
            _require_finite(message, value)
            return MsgId.PARAM_SET, _PARAM_SET.pack(param, value)
    raise LocalProtocolError(f"not a companion -> FC message: {message!r}")


def _to_lsb(value: float, per_lsb: float) -> int:
    return max(-32768, min(32767, round(value / per_lsb)))


class FcEncoder:
    """The flight controller's side of the encoder (used by the emulator and by tests)."""

    def __init__(self) -> None:
        self._framer = FrameEncoder()

    def imu(self, t_fc_us: int, accel_q_mps2: tuple[float, float, float],
            gyro_q_radps: tuple[float, float, float]) -> bytes:
        """An IMU frame; values saturate at the int16 range like the real sensor."""
        a, g = ACCEL_MPS2_PER_LSB, GYRO_RADPS_PER_LSB
        payload = _IMU.pack(t_fc_us & 0xFFFFFFFF, *(_to_lsb(v, a) for v in accel_q_mps2),
                            *(_to_lsb(v, g) for v in gyro_q_radps))
        return self._framer.frame(MsgId.IMU, payload)[1]

    def hello_ack(self, firmware_major: int, firmware_minor: int, imu_rate_hz: int,
                  protocol_version: int = PROTOCOL_VERSION) -> bytes:
        payload = _HELLO_ACK.pack(protocol_version, firmware_major, firmware_minor, imu_rate_hz)
        return self._framer.frame(MsgId.HELLO_ACK, payload)[1]

    def status(self, t_fc_us: int, battery_v: float, armed: bool, failsafe_flags: FailsafeFlag, fc_rx_crc_errors: int,
               fc_rx_frames: int, fc_command_timeouts: int, last_command_age_ms: int) -> bytes:
        payload = _STATUS.pack(
            t_fc_us & 0xFFFFFFFF, max(0, min(65535, round(battery_v * 1000.0))), int(armed), int(failsafe_flags),
            fc_rx_crc_errors & 0xFFFF, fc_rx_frames & 0xFFFFFFFF, fc_command_timeouts & 0xFFFF,
            max(0, min(65535, last_command_age_ms)),
        )
        return self._framer.frame(MsgId.STATUS, payload)[1]

    def ack(self, request_seq: int, request_msg_id: int, result: AckResult) -> bytes:
        return self._framer.frame(MsgId.ACK, _ACK.pack(request_seq, request_msg_id, int(result)))[1]

    def param_value(self, request_seq: int, param: int, result: AckResult, value: float) -> bytes:
        return self._framer.frame(MsgId.PARAM_VALUE, _PARAM_VALUE.pack(request_seq, param, int(result), value))[1]


class ConnectionState(enum.Enum):
    """Companion-side handshake state."""

    HANDSHAKING = "handshaking"
    CONNECTED = "connected"
    INCOMPATIBLE = "incompatible"


# The companion's whole state machine: what it may send in each state ...
_SENDABLE: dict[ConnectionState, frozenset[type]] = {
    ConnectionState.HANDSHAKING: frozenset({Hello}),
    ConnectionState.CONNECTED: frozenset({Hello, AttitudeCommand, ArmRequest, ParamGet, ParamSet}),
    ConnectionState.INCOMPATIBLE: frozenset({Hello}),
}
# ... and where a HelloAck takes it, by state and by whether the versions agree. Once connected, a
# HelloAck is a late duplicate answer to a resent Hello, or garbage: it changes nothing (counted as
# `stray_hello_acks` when its version differs). A rebooted FC does not send HelloAck unasked.
_ON_HELLO_ACK: dict[tuple[ConnectionState, bool], ConnectionState] = {
    (ConnectionState.HANDSHAKING, True): ConnectionState.CONNECTED,
    (ConnectionState.HANDSHAKING, False): ConnectionState.INCOMPATIBLE,
    (ConnectionState.CONNECTED, True): ConnectionState.CONNECTED,
    (ConnectionState.CONNECTED, False): ConnectionState.CONNECTED,
    (ConnectionState.INCOMPATIBLE, True): ConnectionState.CONNECTED,
    (ConnectionState.INCOMPATIBLE, False): ConnectionState.INCOMPATIBLE,
}


@dataclass
class CompanionProtocol:
    """The companion's end of the link: FC events out of bytes, bytes out of companion messages.

    IMU and status frames are accepted in every state (the FC streams regardless of the handshake);
    commands other than Hello can be sent only once the versions agree.
    """

    max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES
    state: ConnectionState = ConnectionState.HANDSHAKING
    peer: HelloAck | None = None
    stray_hello_acks: int = 0
    """HelloAcks with another protocol version received while connected: ignored."""
    _decoder: FrameDecoder = field(init=False)
    _encoder: FrameEncoder = field(init=False, default_factory=FrameEncoder)

    def __post_init__(self) -> None:
        self._decoder = FrameDecoder(FC_TO_COMPANION, self.max_buffered_bytes)

    @property
    def stats(self) -> DecoderStats:
        return self._decoder.stats

    def receive_data(self, data: bytes, t_rx_s: float) -> None:
        self._decoder.receive_data(data, t_rx_s)

    def next_event(self) -> FcEvent | _NeedData:
        event = self._decoder.next_event()
        if isinstance(event, HelloAck):
            agrees = event.protocol_version == PROTOCOL_VERSION
            if self.state is ConnectionState.CONNECTED:
                if not agrees:
                    self.stray_hello_acks += 1
            else:
                self.peer = event
            self.state = _ON_HELLO_ACK[self.state, agrees]
        return event  # type: ignore[return-value]

    def events(self) -> list[FcEvent]:
        """Every complete event now buffered."""
        out: list[FcEvent] = []
        while not isinstance(event := self.next_event(), _NeedData):  # NEED_DATA is the only _NeedData
            out.append(event)
        return out

    def send(self, message: CompanionMessage) -> tuple[int, bytes]:
        """(sequence number, bytes to write) for `message`; LocalProtocolError if not allowed now."""
        if type(message) not in _SENDABLE[self.state]:
            raise LocalProtocolError(f"cannot send {type(message).__name__} while {self.state.value}")
        msg_id, payload = encode_companion_payload(message)
        return self._encoder.frame(msg_id, payload)
