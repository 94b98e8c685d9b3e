"""What a flight log file holds, shared by the writer and the reader: names, schemas, the JSON convention.

Kept apart from the writer and the reader because both must agree on it byte for byte, and because the
replay (another engineer's) decodes the same files years later: everything that fixes the format is
here and nowhere else.

- File names: `<prefix>-<UTC yyyymmddTHHMMSSZ>-<nnn>.mcap`, one run = one prefix and one stamp, nnn the
  rotation index (3 digits, more past 999). `parse_file_name` is the only parser of that pattern, so
  the writer's clean-up (max_total_bytes) and the run listing can never disagree about which files
  are ours.
- JSON channels: message encoding "json", schema encoding "jsonschema". The payload is a JSON object
  encoded with `encode_json` and decoded with `decode_json`, which round-trip every Python float
  exactly, the non-finite ones included (see `encode_json`).
- Protobuf batches (columns.py): a message of packed numeric columns, its FileDescriptorSet as the
  schema data; the reader decodes it from that descriptor alone.
- Images: the well-known `foxglove.RawImage` schema, protobuf-encoded (message encoding "protobuf",
  schema encoding "protobuf", schema data a FileDescriptorSet), which Foxglove draws without
  plug-ins. Depth is "16UC1" (little-endian uint16), colour "rgb8". The protobuf wire format is
  written and read by hand here (a few fixed fields), so neither side needs the protobuf package.
  Files of format 1 held images as JSON with `data` in base64; `decode_raw_image_json` still reads them.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
import struct
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

MESSAGE_ENCODING_JSON = "json"
"""MCAP message encoding of the JSON channels."""
SCHEMA_ENCODING_JSON = "jsonschema"
"""MCAP schema encoding of the JSON channels' schemas."""
MESSAGE_ENCODING_PROTOBUF = "protobuf"
"""MCAP message encoding of the image channels."""
SCHEMA_ENCODING_PROTOBUF = "protobuf"
"""MCAP schema encoding of the image channels' schema (a serialized google.protobuf.FileDescriptorSet)."""

RAW_IMAGE_SCHEMA_NAME = "foxglove.RawImage"
"""Schema name Foxglove recognises for raw images (its Image panel needs no plug-in for it)."""

# Made once, with the real protobuf library, by this script (protobuf 7.37.1, foxglove-schemas-protobuf
# 0.4.0, in a throw-away venv: python3 -m venv /tmp/pbvenv && /tmp/pbvenv/bin/pip install protobuf
# foxglove-schemas-protobuf):
#     from foxglove_schemas_protobuf import RawImage_pb2
#     from google.protobuf import descriptor_pb2, timestamp_pb2
#     fds = descriptor_pb2.FileDescriptorSet()
#     for fd in (timestamp_pb2.DESCRIPTOR, RawImage_pb2.DESCRIPTOR):  # the dependency first
#         proto = descriptor_pb2.FileDescriptorProto()
#         fd.CopyToProto(proto)
#         fds.file.append(proto)
#     print(base64.b64encode(fds.SerializeToString(deterministic=True)).decode())
# 492 bytes, sha256 caf8b5596ce106bbc8dc6561e334b9dbf7da1789e590c6c4eb5f7839487b641d. The test
# test_raw_image_matches_the_protobuf_library checks it against the library when that is installed.
RAW_IMAGE_DESCRIPTOR = base64.b64decode(
    "Cv8BCh9nb29nbGUvcHJvdG9idWYvdGltZXN0YW1wLnByb3RvEg9nb29nbGUucHJvdG9idWYiOwoJVGltZXN0YW1wEhgKB3NlY29u"
    "ZHMYASABKANSB3NlY29uZHMSFAoFbmFub3MYAiABKAVSBW5hbm9zQoUBChNjb20uZ29vZ2xlLnByb3RvYnVmQg5UaW1lc3RhbXBQ"
    "cm90b1ABWjJnb29nbGUuZ29sYW5nLm9yZy9wcm90b2J1Zi90eXBlcy9rbm93bi90aW1lc3RhbXBwYvgBAaICA0dQQqoCHkdvb2ds"
    "ZS5Qcm90b2J1Zi5XZWxsS25vd25UeXBlc2IGcHJvdG8zCucBChdmb3hnbG92ZS9SYXdJbWFnZS5wcm90bxIIZm94Z2xvdmUaH2dv"
    "b2dsZS9wcm90b2J1Zi90aW1lc3RhbXAucHJvdG8imAEKCFJhd0ltYWdlEi0KCXRpbWVzdGFtcBgBIAEoCzIaLmdvb2dsZS5wcm90"
    "b2J1Zi5UaW1lc3RhbXASEAoIZnJhbWVfaWQYByABKAkSDQoFd2lkdGgYAiABKAcSDgoGaGVpZ2h0GAMgASgHEhAKCGVuY29kaW5n"
    "GAQgASgJEgwKBHN0ZXAYBSABKAcSDAoEZGF0YRgGIAEoDGIGcHJvdG8z")
"""Schema data of the image channels: a FileDescriptorSet of google/protobuf/timestamp.proto and
foxglove/RawImage.proto (proto3). What it says, and what `encode_raw_image` writes:
RawImage { Timestamp timestamp = 1; fixed32 width = 2; fixed32 height = 3; string encoding = 4;
fixed32 step = 5; bytes data = 6; string frame_id = 7; } and Timestamp { int64 seconds = 1;
int32 nanos = 2; }. RawImage has no is_bigendian field (ROS's Image has): 16UC1 is little-endian."""

ENCODING_DEPTH = "16UC1"
"""RawImage encoding of a depth image: one little-endian uint16 per pixel."""
ENCODING_RGB = "rgb8"
"""RawImage encoding of a colour image: three uint8 per pixel, R G B."""

IMAGE_DTYPES: dict[str, tuple[np.dtype[Any], int]] = {
    ENCODING_DEPTH: (np.dtype("<u2"), 1),
    ENCODING_RGB: (np.dtype("u1"), 3),
}
"""Per encoding: the pixel component dtype and the number of components per pixel."""

CONFIG_ATTACHMENT_NAME = "config.toml"
"""Name of the attachment holding the daemon's configuration (the last one in a file wins)."""
CONFIG_MEDIA_TYPE = "application/toml"
"""Media type of the configuration attachment."""
FILE_METADATA_NAME = "companiond.flight_log"
"""Name of the metadata record at the start of each file (prefix, run stamp, file index, format)."""
FORMAT_VERSION = "3"
"""Bumped when anything in the format changes meaning; stored in each file's metadata.
1: images as JSON RawImage with base64 data. 2: images as protobuf RawImage. 3: protobuf messages of
packed columns (columns.py) besides JSON and images; the daemon's IMU batches are such messages."""

SEQUENCE_MODULUS = 1 << 32
"""MCAP's message sequence is a uint32: the writer's run-wide counter is stored modulo this."""

_STAMP_FORMAT = "%Y%m%dT%H%M%SZ"
_PREFIX_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_FILE_NAME_RE = re.compile(r"(?P<prefix>[A-Za-z0-9][A-Za-z0-9_.-]*)-(?P<stamp>\d{8}T\d{6}Z)-(?P<index>\d{3,})\.mcap")


# ---------------------------------------------------------------------------------------------- file names


@dataclass(frozen=True, slots=True)
class LogFileName:
    """The parts of a flight log file's name."""

    prefix: str
    """The writer's name prefix (`companiond` by default)."""
    stamp: str
    """The run's UTC start, yyyymmddTHHMMSSZ: all files of a run share it."""
    index: int
    """Rotation index within the run, from 0."""

    @property
    def run_key(self) -> tuple[str, str]:
        """(prefix, stamp): what the files of one run have in common."""
        return self.prefix, self.stamp

    @property
    def sort_key(self) -> tuple[str, int]:
        """Oldest first: by stamp, then index (the prefix does not order runs)."""
        return self.stamp, self.index


def valid_prefix(prefix: str) -> bool:
    """Whether `prefix` can start a file name that `parse_file_name` reads back (letters, digits, _ . -)."""
    return _PREFIX_RE.fullmatch(prefix) is not None


def format_stamp(wall_ns: int) -> str:
    """The UTC second of `wall_ns` (nanoseconds since the Unix epoch) as yyyymmddTHHMMSSZ."""
    return datetime.fromtimestamp(wall_ns // 1_000_000_000, tz=UTC).strftime(_STAMP_FORMAT)


def stamp_plus_seconds(stamp: str, seconds: int) -> str:
    """`stamp` moved by whole seconds (the writer's way out of a name taken by an earlier run)."""
    moment = datetime.strptime(stamp, _STAMP_FORMAT).replace(tzinfo=UTC)
    return datetime.fromtimestamp(moment.timestamp() + seconds, tz=UTC).strftime(_STAMP_FORMAT)


def format_file_name(prefix: str, stamp: str, index: int) -> str:
    """`<prefix>-<stamp>-<nnn>.mcap`."""
    return f"{prefix}-{stamp}-{index:03d}.mcap"


def parse_file_name(name: str) -> LogFileName | None:
    """The parts of a base name written by `format_file_name`, or None if it is not one of ours."""
    match = _FILE_NAME_RE.fullmatch(name)
    if match is None:
        return None
    return LogFileName(match["prefix"], match["stamp"], int(match["index"]))


# ---------------------------------------------------------------------------------------------- JSON payloads

NAN_TEXT = "NaN"
"""How a NaN float is stored: the JSON string "NaN" (JavaScript's spelling; valid JSON for Foxglove)."""
POS_INF_TEXT = "Infinity"
"""How +inf is stored: the JSON string "Infinity"."""
NEG_INF_TEXT = "-Infinity"
"""How -inf is stored: the JSON string "-Infinity"."""
ESCAPE_CHAR = "~"
"""A genuine string that looks like "~"*k + one of the three texts above (k >= 0) is stored with one
more "~" in front, so that decoding is exact for every string as well as every float."""

_SENTINELS = {NAN_TEXT: math.nan, POS_INF_TEXT: math.inf, NEG_INF_TEXT: -math.inf}
_SENTINEL_TAILS = ('NaN"', 'Infinity"')
"""Every stored sentinel or escaped string ends in one of these: if a message's text contains
neither, it needs no walk (the fast path of both encode and decode)."""


def _default(value: Any) -> Any:
    """json's hook for what it cannot encode itself: numpy scalars and arrays (tuples it handles)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"flight log payloads hold dict, list, str, int, float, bool and None; "
                    f"got {type(value).__name__}")


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default)


def _is_sentinel_like(text: str) -> bool:
    return text.lstrip(ESCAPE_CHAR) in _SENTINELS


def _to_stored(value: Any) -> Any:
    """The payload with non-finite floats as their texts and sentinel-like strings escaped (slow path)."""
    if isinstance(value, dict):
        return {key: _to_stored(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_to_stored(item) for item in value]
    if isinstance(value, np.ndarray):
        return [_to_stored(item) for item in value.tolist()]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, float | np.floating):
        number = float(value)
        if math.isnan(number):
            return NAN_TEXT
        if math.isinf(number):
            return POS_INF_TEXT if number > 0 else NEG_INF_TEXT
        return number
    if isinstance(value, str) and _is_sentinel_like(value):
        return ESCAPE_CHAR + value
    if isinstance(value, np.generic):
        return value.item()
    return value


def _from_stored(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _from_stored(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_from_stored(item) for item in value]
    if isinstance(value, str) and _is_sentinel_like(value):
        return _SENTINELS[value] if value in _SENTINELS else value[1:]
    return value


def encode_json(payload: dict[str, Any]) -> bytes:
    """The stored form of a payload: compact JSON, floats exact, non-finite floats as strings.

    Floats are written with repr (shortest round-trip text), so every finite float reads back
    bit-identical (-0.0 and subnormals included); ints of any size are exact. NaN, +inf and -inf
    become the strings "NaN", "Infinity", "-Infinity": valid JSON that Foxglove parses (it shows
    them as text), where JSON's non-standard NaN tokens would make Foxglove reject the whole message.
    A genuine string equal to "~"*k + one of those texts gets one more "~", so decoding is exact.
    Tuples become lists; numpy scalars and arrays become Python numbers and lists. Keys must be str.

    Cost: one C-speed json encode, and one regular-expression pass over the text only when it holds
    "NaN" or "Infinity" somewhere (every step output does: its opening_m is NaN without an opening).
    Raises TypeError (or ValueError for a circular structure) for what cannot be stored.
    """
    if not isinstance(payload, dict):
        raise TypeError(f"a flight log payload is a dict, got {type(payload).__name__}")
    text = _ENCODER_WITH_NAN.encode(payload)  # raises ValueError for a circular structure
    if "NaN" in text or "Infinity" in text:
        if not any("NaN" in string or "Infinity" in string for string in _STRING.findall(text)):
            # no string holds them (the usual case: a NaN float): every one is json's own token, outside
            # strings; quoted by a template, with no Python call per match
            text = _TOKEN.sub(r'"\g<0>"', text)
        else:
            # the tokens become the stored strings, and string values that look like those are escaped,
            # in one pass over the text (the payload is not walked again)
            text = _TOKEN_OR_STRING.sub(_stored_token, text)
    return text.encode()


_ENCODER_WITH_NAN = json.JSONEncoder(allow_nan=True, separators=(",", ":"), default=_default)
_TOKEN_OR_STRING = re.compile(r'"((?:[^"\\]|\\.)*)"(:?)|-?Infinity|NaN')
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
"""A JSON string (keys too), quotes included."""
_TOKEN = re.compile(r"-?Infinity|NaN")
"""A JSON string (and whether a ':' follows: an object key) or one of json's non-finite tokens, which
appear only outside strings."""


def _stored_token(match: re.Match[str]) -> str:
    text = match.group(0)
    if text[0] != '"':
        return '"' + text + '"'  # NaN, Infinity, -Infinity: as the stored strings
    if match.group(2) or not _is_sentinel_like(match.group(1)):
        return text  # a key (never escaped, as before), or an ordinary string
    return '"' + ESCAPE_CHAR + match.group(1) + '"'  # a genuine string that looks like a sentinel


def decode_json(data: bytes | memoryview) -> dict[str, Any]:
    """The payload `encode_json` stored, exactly (non-finite floats and escaped strings restored)."""
    raw = bytes(data)
    value = json.loads(raw)
    if b'NaN"' in raw or b'Infinity"' in raw:
        value = _from_stored(value)
    if not isinstance(value, dict):
        raise ValueError(f"a flight log JSON message is an object, got {type(value).__name__}")
    return value


# ---------------------------------------------------------------------------------------------- images

# protobuf keys (field number << 3 | wire type) of RawImage and Timestamp: wire type 0 varint, 2 length-
# delimited, 5 fixed32
_WIRE_VARINT, _WIRE_FIXED64, _WIRE_LEN, _WIRE_FIXED32 = 0, 1, 2, 5
_KEY_TIMESTAMP, _KEY_WIDTH, _KEY_HEIGHT, _KEY_ENCODING = b"\x0a", b"\x15", b"\x1d", b"\x22"
_KEY_STEP, _KEY_DATA, _KEY_FRAME_ID = b"\x2d", b"\x32", b"\x3a"
_KEY_SECONDS, _KEY_NANOS = b"\x08", b"\x10"
_FIXED32 = struct.Struct("<I")
_ENCODING_BYTES = {name: name.encode() for name in ("16UC1", "rgb8")}
_ONE_BYTE_VARINTS = tuple(bytes((value,)) for value in range(0x80))


def _varint(value: int) -> bytes:
    """A non-negative int as a protobuf varint (7 bits a byte, low first, high bit = more)."""
    if value < 0x80:
        return _ONE_BYTE_VARINTS[value]
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def image_encoding(image: np.ndarray) -> str | None:
    """The RawImage encoding of `image` ((h, w) uint16 -> 16UC1, (h, w, 3) uint8 -> rgb8), or None."""
    if image.ndim == 2 and image.dtype.kind == "u" and image.dtype.itemsize == 2:
        return ENCODING_DEPTH
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return ENCODING_RGB
    return None


def raw_image_parts(image: np.ndarray, frame_id: str, timestamp_ns: int) -> tuple[bytes, memoryview, bytes]:
    """A protobuf foxglove.RawImage of `image` in three pieces that join into the message: the header
    fields, the pixels (a view of the array's own memory when it is contiguous little-endian: no copy),
    and frame_id.

    The fields are in field-number order and zero/empty ones are left out (the sizes of a non-empty
    image are never 0), as the protobuf library serializes them, so the joined bytes equal its
    SerializeToString() of the same message (timestamp set). The writer thread hands the pieces to
    the chunk as they are: the pixels are read once, by the compressor (or copied once, uncompressed).
    Raises ValueError for an image that is not (h, w) uint16 or (h, w, 3) uint8, UnicodeEncodeError
    for a frame_id that is not encodable as UTF-8 (a lone surrogate).
    """
    encoding = image_encoding(image)
    if encoding is None:
        raise ValueError(f"an image is (h, w) uint16 or (h, w, 3) uint8, got {image.shape} {image.dtype}")
    component, components = IMAGE_DTYPES[encoding]
    pixels = np.ascontiguousarray(image, dtype=component)  # no copy for a contiguous little-endian array
    height, width = image.shape[:2]
    step = width * components * component.itemsize
    flat = pixels.reshape(-1).view(np.uint8).data
    seconds, nanos = divmod(timestamp_ns, 1_000_000_000)
    stamp = (_KEY_SECONDS + _varint(seconds) if seconds else b"") + (_KEY_NANOS + _varint(nanos) if nanos else b"")
    name = _ENCODING_BYTES[encoding]
    head = b"".join((
        _KEY_TIMESTAMP, _varint(len(stamp)), stamp,
        _KEY_WIDTH, _FIXED32.pack(width), _KEY_HEIGHT, _FIXED32.pack(height),
        _KEY_ENCODING, _varint(len(name)), name,
        _KEY_STEP, _FIXED32.pack(step),
        _KEY_DATA, _varint(len(flat))))
    frame = frame_id.encode()
    tail = _KEY_FRAME_ID + _varint(len(frame)) + frame if frame else b""
    return head, flat, tail


def encode_raw_image(image: np.ndarray, frame_id: str, timestamp_ns: int) -> bytes:
    """A protobuf foxglove.RawImage message of `image`, lossless (`raw_image_parts` joined)."""
    return b"".join(raw_image_parts(image, frame_id, timestamp_ns))


def _read_varint(view: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(view):
            raise ValueError("protobuf: a varint runs past the end of the message")
        byte = view[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ValueError("protobuf: a varint longer than 10 bytes")


_Fields = dict[int, list[tuple[int, int, int]]]


def _fields(view: memoryview) -> _Fields:
    """field number -> [(wire type, value or start, end), ...] of a protobuf message, in order: for a
    scalar the last one counts, occurrences of a message field merge (protobuf's rules); unknown
    numbers are kept and ignored by the callers."""
    fields: _Fields = {}
    pos, size = 0, len(view)
    while pos < size:
        key, pos = _read_varint(view, pos)
        number, wire = key >> 3, key & 7
        if wire == _WIRE_VARINT:
            value, pos = _read_varint(view, pos)
            fields.setdefault(number, []).append((wire, value, pos))
        elif wire == _WIRE_LEN:
            length, pos = _read_varint(view, pos)
            if pos + length > size:
                raise ValueError(f"protobuf: field {number} of {length} bytes runs past the end of the message")
            fields.setdefault(number, []).append((wire, pos, pos + length))
            pos += length
        elif wire == _WIRE_FIXED32 or wire == _WIRE_FIXED64:
            width = 4 if wire == _WIRE_FIXED32 else 8
            if pos + width > size:
                raise ValueError(f"protobuf: field {number} runs past the end of the message")
            fields.setdefault(number, []).append((wire, int.from_bytes(view[pos:pos + width], "little"), pos + width))
            pos += width
        else:
            raise ValueError(f"protobuf: unsupported wire type {wire} (field {number})")
    return fields


def _all(fields: _Fields, number: int, wire: int) -> list[tuple[int, int]]:
    found = fields.get(number, [])
    for kind, _, _ in found:
        if kind != wire:
            raise ValueError(f"RawImage: field {number} has wire type {kind}, the schema says {wire}")
    return [(a, b) for _, a, b in found]


def _field(fields: _Fields, number: int, wire: int) -> tuple[int, int] | None:
    found = _all(fields, number, wire)
    return found[-1] if found else None


def _signed(value: int, bits: int) -> int:
    """A varint read as protobuf's int32/int64 (two's complement, negatives sign-extended to 64 bits)."""
    value &= (1 << 64) - 1
    value = value - (1 << 64) if value >= 1 << 63 else value
    return value if bits == 64 else ((value + (1 << 31)) % (1 << 32)) - (1 << 31)


def decode_raw_image(data: bytes | memoryview, *, pixels: bool = True) -> tuple[dict[str, Any], np.ndarray | None]:
    """(fields, pixels) of a protobuf foxglove.RawImage: the fields as the JSON form had them
    (timestamp {sec, nsec}, frame_id, width, height, encoding, step; absent ones are proto3's 0 or ""),
    and the pixels as a read-only array ((h, w) uint16 for 16UC1, (h, w, 3) uint8 for rgb8) that
    views `data` when the rows are not padded, or None with pixels=False.

    Honours `step` (rows padded beyond width), so images from other writers decode too; unknown
    fields are skipped. Raises ValueError for a malformed message, or (with pixels) an unknown
    encoding or data shorter than height * step.
    """
    view = memoryview(data).cast("B")
    fields = _fields(view)
    seconds = nanos = 0
    for start, end in _all(fields, 1, _WIRE_LEN):  # a message field given more than once merges
        inner = _fields(view[start:end])
        found = _field(inner, 1, _WIRE_VARINT)
        seconds = _signed(found[0], 64) if found else seconds
        found = _field(inner, 2, _WIRE_VARINT)
        nanos = _signed(found[0], 32) if found else nanos

    def text(number: int) -> str:
        span = _field(fields, number, _WIRE_LEN)
        if span is None:
            return ""
        try:
            return str(view[span[0]:span[1]], "utf-8")
        except UnicodeDecodeError as error:
            raise ValueError(f"RawImage: field {number} is not UTF-8") from error

    def fixed(number: int) -> int:
        found = _field(fields, number, _WIRE_FIXED32)
        return found[0] if found else 0

    width, height, step, encoding = fixed(2), fixed(3), fixed(5), text(4)
    header = {"timestamp": {"sec": seconds, "nsec": nanos}, "frame_id": text(7), "width": width, "height": height,
              "encoding": encoding, "step": step}
    if not pixels:
        return header, None
    span = _field(fields, 6, _WIRE_LEN)
    start, end = span if span is not None else (0, 0)
    return header, _pixels(encoding, width, height, step, view[start:end])


def _pixels(encoding: Any, width: int, height: int, step: int, raw: bytes | memoryview) -> np.ndarray:
    if encoding not in IMAGE_DTYPES:
        raise ValueError(f"unsupported RawImage encoding {encoding!r} (this reader knows {sorted(IMAGE_DTYPES)})")
    component, components = IMAGE_DTYPES[encoding]
    row_bytes = width * components * component.itemsize
    size = len(raw) if isinstance(raw, bytes) else raw.nbytes
    if step < row_bytes or size < step * height:
        raise ValueError(f"RawImage {width}x{height} {encoding}: step {step}, {size} data bytes")
    shape = (height, width) if components == 1 else (height, width, components)
    if step == row_bytes:
        pixels = np.frombuffer(raw, dtype=component, count=height * width * components).reshape(shape)
    else:
        rows = np.frombuffer(raw, dtype=np.uint8, count=height * step).reshape(height, step)[:, :row_bytes]
        pixels = np.ascontiguousarray(rows).view(component).reshape(shape)
    pixels.flags.writeable = False
    return pixels


def decode_raw_image_json(payload: dict[str, Any]) -> np.ndarray:
    """The pixels of a JSON RawImage payload with base64 `data` (flight logs of format 1, and other
    writers' JSON channels) as a read-only array, like `decode_raw_image`.

    Raises ValueError for an unknown encoding, bad base64, or data shorter than height * step.
    """
    try:
        raw = binascii.a2b_base64(payload["data"])
    except (binascii.Error, TypeError) as error:
        raise ValueError(f"RawImage data is not base64: {error}") from error
    return _pixels(payload.get("encoding"), int(payload["width"]), int(payload["height"]), int(payload["step"]), raw)


def encode_schema(schema: dict[str, Any]) -> bytes:
    """The bytes of a JSON schema as stored in the file (stable: sorted keys)."""
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


__all__ = [
    "CONFIG_ATTACHMENT_NAME", "CONFIG_MEDIA_TYPE", "ENCODING_DEPTH", "ENCODING_RGB", "ESCAPE_CHAR",
    "FILE_METADATA_NAME", "FORMAT_VERSION", "IMAGE_DTYPES", "LogFileName", "MESSAGE_ENCODING_JSON",
    "MESSAGE_ENCODING_PROTOBUF", "NAN_TEXT", "NEG_INF_TEXT", "POS_INF_TEXT", "RAW_IMAGE_DESCRIPTOR",
    "RAW_IMAGE_SCHEMA_NAME", "SCHEMA_ENCODING_JSON", "SCHEMA_ENCODING_PROTOBUF", "SEQUENCE_MODULUS", "decode_json",
    "decode_raw_image", "decode_raw_image_json", "encode_json", "encode_raw_image", "encode_schema",
    "format_file_name", "format_stamp", "image_encoding", "parse_file_name", "raw_image_parts",
    "stamp_plus_seconds", "valid_prefix",
]
