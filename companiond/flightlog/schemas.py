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
- Images: the well-known `foxglove.RawImage` schema, JSON-encoded with `data` in base64, which
  Foxglove draws without plug-ins. Depth is "16UC1" (little-endian uint16), colour "rgb8".
"""

from __future__ import annotations

import binascii
import json
import math
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

MESSAGE_ENCODING_JSON = "json"
"""MCAP message encoding of every channel we write."""
SCHEMA_ENCODING_JSON = "jsonschema"
"""MCAP schema encoding of every schema we write."""

RAW_IMAGE_SCHEMA_NAME = "foxglove.RawImage"
"""Schema name Foxglove recognises for raw images (its Image panel needs no plug-in for it)."""

RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": RAW_IMAGE_SCHEMA_NAME,
    "description": "A raw image (companiond flight log: depth 16UC1 little-endian, colour rgb8)",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "The camera's timestamp of the image",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
        },
        "frame_id": {"type": "string", "description": "Frame of reference of the image"},
        "width": {"type": "integer", "minimum": 0, "description": "Image width, pixels"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height, pixels"},
        "encoding": {"type": "string", "description": "Pixel encoding: 16UC1 (depth, mm) or rgb8"},
        "step": {"type": "integer", "minimum": 0, "description": "Bytes per row"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Pixels, row-major"},
    },
    "required": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
}
"""JSON schema of the image channels: the fields of foxglove.RawImage, with `data` base64."""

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
FORMAT_VERSION = "1"
"""Bumped when anything in this module changes meaning; stored in each file's metadata."""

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

    Cost: one C-speed json encode; the walk that rewrites non-finite floats and look-alike strings
    runs only when the fast encode refuses a non-finite float or the text contains 'NaN"'/'Infinity"'.
    Raises TypeError (or ValueError for a circular structure) for what cannot be stored.
    """
    if not isinstance(payload, dict):
        raise TypeError(f"a flight log payload is a dict, got {type(payload).__name__}")
    try:
        text = _ENCODER.encode(payload)
    except ValueError as error:
        if "ircular" in str(error):
            raise
        text = _ENCODER.encode(_to_stored(payload))  # a non-finite float somewhere
    else:
        if _SENTINEL_TAILS[0] in text or _SENTINEL_TAILS[1] in text:
            text = _ENCODER.encode(_to_stored(payload))  # a genuine string that looks like a sentinel
    return text.encode()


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

_B64_PIECE_BYTES = 3 * 16384
"""Pixels are base64-encoded in pieces of this many bytes (a multiple of 3, so the pieces join into
one valid base64 text): each piece is one short C call (~50 us for 48 KiB), so the writer thread
never holds the GIL for a whole VGA frame (~1 ms) in one call."""


def image_encoding(image: np.ndarray) -> str | None:
    """The RawImage encoding of `image` ((h, w) uint16 -> 16UC1, (h, w, 3) uint8 -> rgb8), or None."""
    if image.ndim == 2 and image.dtype.kind == "u" and image.dtype.itemsize == 2:
        return ENCODING_DEPTH
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return ENCODING_RGB
    return None


def encode_raw_image(image: np.ndarray, frame_id: str, timestamp_ns: int) -> bytes:
    """A foxglove.RawImage JSON message of `image`, lossless: header fields, then `data` in base64.

    The header goes through json (frame_id escaped); the base64 text needs no escaping, so it is
    joined in as bytes rather than passed through the JSON encoder (which would copy and scan it).
    """
    encoding = image_encoding(image)
    if encoding is None:
        raise ValueError(f"an image is (h, w) uint16 or (h, w, 3) uint8, got {image.shape} {image.dtype}")
    component, components = IMAGE_DTYPES[encoding]
    pixels = np.ascontiguousarray(image, dtype=component)  # no copy for a contiguous native array
    height, width = image.shape[:2]
    header = {"timestamp": {"sec": timestamp_ns // 1_000_000_000, "nsec": timestamp_ns % 1_000_000_000},
              "frame_id": frame_id, "width": width, "height": height, "encoding": encoding,
              "step": width * components * component.itemsize}
    flat = pixels.reshape(-1).view(np.uint8).data  # a memoryview: slicing it copies nothing
    parts = [json.dumps(header, separators=(",", ":"))[:-1].encode(), b',"data":"']
    parts.extend(binascii.b2a_base64(flat[start:start + _B64_PIECE_BYTES], newline=False)
                 for start in range(0, len(flat), _B64_PIECE_BYTES))
    parts.append(b'"}')
    return b"".join(parts)


def decode_raw_image(payload: dict[str, Any]) -> np.ndarray:
    """The pixels of a decoded RawImage payload as a read-only array ((h, w) uint16 or (h, w, 3) uint8).

    Honours `step` (rows padded beyond width), so images from other writers decode too.
    Raises ValueError for an unknown encoding or data shorter than height * step.
    """
    encoding = payload.get("encoding")
    if encoding not in IMAGE_DTYPES:
        raise ValueError(f"unsupported RawImage encoding {encoding!r} (this reader knows {sorted(IMAGE_DTYPES)})")
    component, components = IMAGE_DTYPES[encoding]
    width, height, step = int(payload["width"]), int(payload["height"]), int(payload["step"])
    raw = binascii.a2b_base64(payload["data"])
    row_bytes = width * components * component.itemsize
    if step < row_bytes or len(raw) < step * height:
        raise ValueError(f"RawImage {width}x{height} {encoding}: step {step}, {len(raw)} data bytes")
    shape = (height, width) if components == 1 else (height, width, components)
    if step == row_bytes:
        return np.frombuffer(raw, dtype=component, count=height * width * components).reshape(shape)
    rows = np.frombuffer(raw, dtype=np.uint8, count=height * step).reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(component).reshape(shape)
    pixels.flags.writeable = False
    return pixels


def encode_schema(schema: dict[str, Any]) -> bytes:
    """The bytes of a JSON schema as stored in the file (stable: sorted keys)."""
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


__all__ = [
    "CONFIG_ATTACHMENT_NAME", "CONFIG_MEDIA_TYPE", "ENCODING_DEPTH", "ENCODING_RGB", "ESCAPE_CHAR",
    "FILE_METADATA_NAME", "FORMAT_VERSION", "IMAGE_DTYPES", "LogFileName", "MESSAGE_ENCODING_JSON", "NAN_TEXT",
    "NEG_INF_TEXT", "POS_INF_TEXT", "RAW_IMAGE_SCHEMA", "RAW_IMAGE_SCHEMA_NAME", "SCHEMA_ENCODING_JSON",
    "SEQUENCE_MODULUS", "decode_json", "decode_raw_image", "encode_json", "encode_raw_image", "encode_schema",
    "format_file_name", "format_stamp", "image_encoding", "parse_file_name", "stamp_plus_seconds", "valid_prefix",
]
