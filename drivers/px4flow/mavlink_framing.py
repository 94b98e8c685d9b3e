"""Sans-IO MAVLink v1 / v2 framer that resyncs byte by byte, so a false start byte costs nothing.

Bytes go in with `receive_data`, checked frames come out of `next_frame` (or NEED_DATA). Nothing
here touches a port or a clock, and nothing decodes payloads: `codec.py` does that for the few
messages the PX4Flow sends.

Why not pymavlink's `parse_buffer`: on a bad CRC it throws away the whole length the header
announced, so a stray 0xFE in line noise swallows the real frames behind it. Here a frame is
accepted only once its CRC checks; anything else drops ONE byte and the hunt for the next start
byte goes on, so every intact frame is found unless a fake one passes the CRC first (about 2**-16
per fake header whose message id and length are plausible). Intact frames recovered, 5000-frame
seeded streams of tests/test_px4flow_framing.py (pymavlink on the same bytes, then this framer):
(a) 10 % of frames corrupted, 20 % garbage: 77.2 % / 100 %; (b) garbage before every frame:
69.4 % / 100 %; (c) garbage of fake start bytes and long fake headers: 5.0 % / 100 %. (An
independent fuzzer measured pymavlink at 87 %, 66.8 % and 2.4 % in similar conditions.)

Frames (https://mavlink.io/en/guide/serialization.html):
    v1: FE | len | seq | sysid | compid | msgid                        | payload | crc16
    v2: FD | len | incompat | compat | seq | sysid | compid | msgid u24 | payload | crc16 [| signature 13]
The CRC is CRC-16/MCRF4XX over everything after the magic byte up to the payload's end, then the
message's CRC_EXTRA byte (a hash of its definition, taken from pymavlink's common dialect).

Rules, each with its counter in FramerStats:
- A message id without a known CRC_EXTRA cannot be checked. Its length is not trusted: the framer
  drops one byte and hunts on through it (`unknown_ids`, which therefore also counts start bytes
  in noise). The alternative, skipping the announced length when the byte after it is a start
  byte, loses the real frames a fake header covers whenever that byte happens to be one: measured
  on the same streams it recovers 99.80 %, 99.46 % and 79.9 % instead of 100 %. An unknown frame is
  of no use to the PX4Flow decoder, so hunting through it costs only a few byte comparisons.
- A length beyond the message's full length (extensions included) or of zero is impossible for this
  dialect: refused at the header, before waiting for bytes that would only fail the CRC
  (`bad_lengths`). MAVLink v2 payloads may be shorter (trailing zeros are truncated): accepted.
- v2 incompat_flags: only 0x01 (signed) is defined. A signed frame carries a 13-byte signature
  after the CRC; signatures are NOT verified (the PX4Flow does not sign, and without a shared key
  there is nothing to verify against), so the frame comes out as soon as its CRC checks
  (`signed_frames`) and the 13 bytes after it are expected signature: consumed without counting
  as discarded, but still searched, so a frame that starts inside a signature cut short is found
  (`signatures_cut`) instead of losing its first bytes to a blind 13-byte skip. Any other incompat
  bit means a layout we do not know: refused (`incompat_refused`).
- Preemption: a plausible header is given up (`preempted`) when a complete, CRC-valid frame starts
  inside the length it announces and ends within it. Without this a fake header announcing 255
  bytes would hold back the real frames behind it until its whole length had arrived (half a second
  of a 10 Hz PX4Flow stream) and, at the end of a stream, forever; with it every frame comes out as
  soon as its own last byte is in. The rule is applied before the candidate's own CRC and whether
  or not it is complete, so the verdict does not depend on how the bytes were chunked. Its cost: a
  real frame whose payload carries a whole valid MAVLink frame (MAVLink tunnelled in MAVLink) would
  lose to the inner frame; the PX4Flow sends nothing of the kind, and by chance it happens about
  once in 10**6 frames or less (a start byte in the payload, a plausible header and a 2**-16 CRC match).
- Unread bytes are capped (`max_buffered_bytes`); beyond the cap the oldest are dropped and
  counted (`buffer_overflows`). A caller that drains after each `receive_data` never reaches it.
"""

from __future__ import annotations

from binascii import crc_hqx
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, TypeVar

from pymavlink.dialects.v20 import common as _dialect

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1_BYTES = 6
"""magic, len, seq, sysid, compid, msgid."""
HEADER_V2_BYTES = 10
"""magic, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes, little-endian)."""
CRC_BYTES = 2
SIGNATURE_BYTES = 13
IFLAG_SIGNED = 0x01
MAX_PAYLOAD_BYTES = 255
MAX_FRAME_BYTES = HEADER_V2_BYTES + MAX_PAYLOAD_BYTES + CRC_BYTES + SIGNATURE_BYTES
DEFAULT_MAX_BUFFERED_BYTES = 4096

_BIT_REVERSED = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
"""Each byte with its bits reversed: turns the reflected MCRF4XX into binascii's CCITT CRC."""
# Verdicts on a start byte's header (MavlinkFramer._header_at), and the counter of each refusal.
_WAIT, _UNKNOWN_ID, _BAD_LENGTH, _INCOMPAT, _PLAUSIBLE = range(5)
_VERDICT_COUNTERS = {_UNKNOWN_ID: "unknown_ids", _BAD_LENGTH: "bad_lengths", _INCOMPAT: "incompat_refused"}


_T = TypeVar("_T")


def slotted_constructor(cls: type[_T]) -> Callable[..., _T]:
    """A constructor for a frozen, slotted dataclass that writes its slots directly.

    The generated __init__ of a frozen dataclass goes through object.__setattr__ once per field,
    which makes building a 9-field sample cost about 1.6 us on the target machine; the slot
    descriptors do the same work in about a third of that. Like dataclasses itself, the function is
    generated (one line per field, same parameter names and order, no defaults). The object is the
    same frozen instance: equality, hashing and immutability are unchanged.
    """
    names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
    namespace: dict[str, Any] = {"_new": object.__new__, "_cls": cls}
    lines = [f"def construct({', '.join(names)}):", "    obj = _new(_cls)"]
    for i, name in enumerate(names):
        namespace[f"_set{i}"] = getattr(cls, name).__set__
        lines.append(f"    _set{i}(obj, {name})")
    lines.append("    return obj")
    exec("\n".join(lines), namespace)  # noqa: S102 - source built from the dataclass's own field names
    construct: Callable[..., _T] = namespace["construct"]
    construct.__qualname__ = f"{cls.__name__}.fast_new"
    return construct


def _find_start(buf: bytearray, start: int, stop: int) -> int:
    """Offset of the first 0xFE or 0xFD in buf[start:stop], or -1 (two C finds beat one regex here)."""
    v1 = buf.find(MAGIC_V1, start, stop)
    v2 = buf.find(MAGIC_V2, start, v1 if v1 >= 0 else stop)
    return v2 if v2 >= 0 else v1


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA = _NeedData()
"""Returned by next_frame when the buffer holds no complete, checked frame."""


def x25_crc(data: bytes | bytearray, crc_extra: int | None = None) -> int:
    """CRC-16/MCRF4XX (MAVLink's "X.25") of `data`, then of the CRC_EXTRA byte if given.

    binascii's crc_hqx is the same polynomial unreflected and runs in C: feeding it bit-reversed
    bytes and bit-reversing its result gives the reflected CRC without a Python loop per byte.
    """
    crc = crc_hqx(bytes(data).translate(_BIT_REVERSED), 0xFFFF)
    if crc_extra is not None:
        crc = crc_hqx(_BIT_REVERSED[crc_extra: crc_extra + 1], crc)
    return (_BIT_REVERSED[crc & 0xFF] << 8) | _BIT_REVERSED[crc >> 8]


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """What the framer needs to know of one message id to check its frames."""

    crc_extra: int
    """The definition's hash byte appended to the CRC."""
    max_payload_bytes: int
    """Full payload length, extension fields included: no valid frame of this id is longer."""


def dialect_specs(mavlink_map: Mapping[int, Any] | None = None) -> dict[int, MessageSpec]:
    """MessageSpec per message id from a pymavlink dialect's `mavlink_map` (common by default).

    pymavlink's message classes carry CRC_EXTRA and a struct of the full payload (extensions
    included), which is all the framer needs to check a frame without decoding it.
    """
    source: Mapping[int, Any] = _dialect.mavlink_map if mavlink_map is None else mavlink_map
    return {msg_id: MessageSpec(cls.crc_extra, cls.unpacker.size) for msg_id, cls in source.items()}


@dataclass(frozen=True, slots=True)
class MavlinkFrame:
    """One frame whose CRC checked."""

    version: int
    """1 (0xFE) or 2 (0xFD)."""
    seq: int
    """Sender's sequence number, 0..255."""
    sysid: int
    compid: int
    msg_id: int
    payload: bytes
    """As on the wire: a v2 payload may be truncated of trailing zeros (pad before unpacking)."""
    signed: bool
    """v2 frame with a signature (skipped, not verified)."""


_new_frame = slotted_constructor(MavlinkFrame)
FrameFields = tuple[int, int, int, int, int, bytes, bool]
"""MavlinkFrame's fields as a plain tuple: (version, seq, sysid, compid, msg_id, payload, signed)."""


@dataclass
class FramerStats:
    """Counters of one framer; exact, never reset."""

    bytes_received: int = 0
    frames: int = 0
    """Frames whose CRC checked, v1 and v2."""
    frames_v2: int = 0
    signed_frames: int = 0
    """v2 frames carrying a signature, which was skipped without verification."""
    signatures_cut: int = 0
    """Frames found inside the 13 bytes expected as the previous frame's signature (it was cut short)."""
    crc_errors: int = 0
    """Plausible headers whose CRC failed: one byte dropped each."""
    unknown_ids: int = 0
    """Start bytes followed by a message id we have no CRC_EXTRA for: one byte dropped each."""
    bad_lengths: int = 0
    """Headers announcing an empty payload or more than the message's full length."""
    incompat_refused: int = 0
    """v2 headers with an incompat flag other than SIGNED: one byte dropped each."""
    preempted: int = 0
    """Plausible headers given up because a complete CRC-valid frame lies inside the length they announce."""
    resyncs: int = 0
    """Times the framer lost alignment after a good frame (or at start) and had to hunt."""
    bytes_discarded: int = 0
    buffer_overflows: int = 0
    """Times unread bytes exceeded the cap and the oldest were dropped."""

    @property
    def errors(self) -> int:
        """Every event that cost bytes, summed for a health line: refusals, failed CRCs, resyncs, overflows."""
        return (self.crc_errors + self.unknown_ids + self.bad_lengths + self.incompat_refused + self.preempted
                + self.resyncs + self.buffer_overflows)


class MavlinkFramer:
    """Bytes in, CRC-checked MavlinkFrames out; see the module docstring for the rules."""

    def __init__(self, specs: Mapping[int, MessageSpec] | None = None,
                 max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES) -> None:
        if max_buffered_bytes < MAX_FRAME_BYTES:
            raise ValueError(f"max_buffered_bytes must hold one whole frame ({MAX_FRAME_BYTES} B)")
        table = dialect_specs() if specs is None else dict(specs)
        # Per id: (longest payload, CRC_EXTRA already bit-reversed for crc_hqx). v1 carries 8-bit ids only.
        self._v2: dict[int, tuple[int, bytes]] = {
            msg_id: (spec.max_payload_bytes, _BIT_REVERSED[spec.crc_extra: spec.crc_extra + 1])
            for msg_id, spec in table.items()}
        self._v1 = {msg_id: entry for msg_id, entry in self._v2.items() if msg_id < 256}
        self._max_buffered = max_buffered_bytes
        self._buf = bytearray()
        self._rbuf = bytearray()
        """_buf with every byte bit-reversed, kept in step: the CRC then needs one slice, no per-frame translate."""
        self._pos = 0
        self._signature_end = 0
        """Offset in _buf up to which bytes are the expected signature of the last signed frame."""
        self._in_sync = True
        self.stats = FramerStats()

    @property
    def buffered_bytes(self) -> int:
        """Bytes received and not yet consumed (at most max_buffered_bytes)."""
        return len(self._buf) - self._pos

    def receive_data(self, data: bytes | bytearray | memoryview) -> None:
        """Buffer bytes; frames come out of next_frame."""
        self.stats.bytes_received += len(data)
        buf, rbuf = self._buf, self._rbuf
        if self._pos:
            del buf[: self._pos]
            del rbuf[: self._pos]
            self._signature_end = max(0, self._signature_end - self._pos)
            self._pos = 0
        buf += data
        rbuf += bytes(data).translate(_BIT_REVERSED)
        excess = len(buf) - self._max_buffered
        if excess > 0:
            self.stats.buffer_overflows += 1
            self._discard(excess)
            del buf[:excess]
            del rbuf[:excess]
            self._signature_end = max(0, self._signature_end - excess)

    def _discard(self, count: int) -> None:
        # Bytes of an expected signature are not discarded bytes: they are part of the last frame.
        count -= max(0, min(self._signature_end - self._pos, count))
        if count <= 0:
            return
        self.stats.bytes_discarded += count
        if self._in_sync:
            self._in_sync = False
            self.stats.resyncs += 1

    def _drop_one(self, pos: int, counter: str) -> None:
        # The one rule that makes the framer lose nothing: whatever was wrong, only the start byte is
        # given up, and the bytes the bad header claimed are searched again. A start byte inside an
        # expected signature is signature, not an error: nothing is counted.
        if pos >= self._signature_end:
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
            self._discard(1)
        self._pos = pos + 1

    def _header_at(self, q: int, n: int) -> tuple[int, int, int, bytes]:
        """(verdict, CRC offset, frame end, reversed CRC_EXTRA) of the start byte at `q`.

        The one place the header rules live: the main hunt and the nested-frame look-ahead both use it.
        """
        buf = self._buf
        if buf[q] == MAGIC_V1:
            if n - q < HEADER_V1_BYTES:
                return _WAIT, 0, 0, b""
            entry = self._v1.get(buf[q + 5])
            if entry is None:
                return _UNKNOWN_ID, 0, 0, b""
            length = buf[q + 1]
            if length == 0 or length > entry[0]:
                return _BAD_LENGTH, 0, 0, b""
            crc_at = q + HEADER_V1_BYTES + length
            return _PLAUSIBLE, crc_at, crc_at + CRC_BYTES, entry[1]
        if n - q < HEADER_V2_BYTES:
            return _WAIT, 0, 0, b""
        entry = self._v2.get(buf[q + 7] | (buf[q + 8] << 8) | (buf[q + 9] << 16))
        if entry is None:
            return _UNKNOWN_ID, 0, 0, b""
        length = buf[q + 1]
        if length == 0 or length > entry[0]:
            return _BAD_LENGTH, 0, 0, b""
        incompat = buf[q + 2]
        if incompat & ~IFLAG_SIGNED:
            return _INCOMPAT, 0, 0, b""
        crc_at = q + HEADER_V2_BYTES + length
        return _PLAUSIBLE, crc_at, crc_at + CRC_BYTES, entry[1]

    def _crc_ok(self, q: int, crc_at: int, extra_reversed: bytes) -> bool:
        rbuf = self._rbuf
        crc = crc_hqx(extra_reversed, crc_hqx(rbuf[q + 1: crc_at], 0xFFFF))
        # The wire CRC is little-endian and reflected: its bit-reversed bytes, swapped, compare
        # directly with crc_hqx's unreflected result.
        return crc == (rbuf[crc_at] << 8) | rbuf[crc_at + 1]

    def _nested_frame(self, pos: int, end: int, n: int) -> bool:
        """Whether a complete, plausible, CRC-valid frame starts after `pos` and ends by `end`."""
        buf = self._buf
        limit = min(end, n)
        q = pos + 1
        while (q := _find_start(buf, q, limit)) >= 0:
            verdict, crc_at, q_end, extra = self._header_at(q, n)
            if verdict == _PLAUSIBLE and q_end <= limit and self._crc_ok(q, crc_at, extra):
                return True
            q += 1
        return False

    def next_frame(self) -> MavlinkFrame | _NeedData:
        """The next CRC-checked frame, or NEED_DATA."""
        values = self.next_frame_fields()
        return NEED_DATA if values is None else _new_frame(*values)

    def next_frame_fields(self) -> FrameFields | None:
        """next_frame as a plain tuple in MavlinkFrame's field order, or None for NEED_DATA.

        For a hot loop that unpacks the frame at once (Px4FlowDecoder): building the frozen
        dataclass costs about as much as checking the CRC.
        """
        buf = self._buf
        n = len(buf)
        stats = self.stats
        while True:
            pos = self._pos
            if pos >= n:
                return None
            magic = buf[pos]
            if magic != MAGIC_V1 and magic != MAGIC_V2:
                j = _find_start(buf, pos + 1, n)
                if j < 0:
                    j = n
                self._discard(j - pos)
                self._pos = j
                continue
            verdict, crc_at, end, extra = self._header_at(pos, n)
            if verdict != _PLAUSIBLE:
                if verdict == _WAIT:
                    return None
                self._drop_one(pos, _VERDICT_COUNTERS[verdict])
                continue
            # Preemption, checked before the candidate's own CRC and whether or not it is complete,
            # so that the verdict is the same however the bytes were chunked (module docstring).
            limit = end if end < n else n
            if ((buf.find(MAGIC_V1, pos + 1, limit) >= 0 or buf.find(MAGIC_V2, pos + 1, limit) >= 0)
                    and self._nested_frame(pos, end, n)):
                self._drop_one(pos, "preempted")
                continue
            if end > n:
                return None
            rbuf = self._rbuf  # _crc_ok, inlined: this is the per-frame path
            if crc_hqx(extra, crc_hqx(rbuf[pos + 1: crc_at], 0xFFFF)) != (rbuf[crc_at] << 8) | rbuf[crc_at + 1]:
                self._drop_one(pos, "crc_errors")
                continue
            if pos < self._signature_end:
                stats.signatures_cut += 1
            self._pos = end
            self._in_sync = True
            stats.frames += 1
            if magic == MAGIC_V1:
                return (1, buf[pos + 2], buf[pos + 3], buf[pos + 4], buf[pos + 5],
                        bytes(buf[pos + HEADER_V1_BYTES: crc_at]), False)
            stats.frames_v2 += 1
            signed = buf[pos + 2] == IFLAG_SIGNED
            if signed:
                stats.signed_frames += 1
                self._signature_end = end + SIGNATURE_BYTES
            return (2, buf[pos + 4], buf[pos + 5], buf[pos + 6],
                    buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16),
                    bytes(buf[pos + HEADER_V2_BYTES: crc_at]), signed)

    def frames(self) -> list[MavlinkFrame]:
        """Every complete frame now buffered."""
        out: list[MavlinkFrame] = []
        while not isinstance(frame := self.next_frame(), _NeedData):
            out.append(frame)
        return out
