"""The wire format of the emulated camera's stream (a unix socket from the simulator): sans-IO.

Each frame is a 26-byte little-endian header and its pixels:

    magic   4s   b"CDF1"
    kind    u8   1 = depth (uint16 mm), 2 = colour (RGB888)
    flags   u8   0 (reserved; a frame with other flags is rejected)
    width   u16  pixels
    height  u16  pixels
    index   u32  the device's frame counter
    t_us    u64  the device's timestamp, microseconds
    length  u32  payload bytes: width * height * 2 (depth) or * 3 (colour)

A header that does not start with the magic, names an unknown kind, or whose length does not match
its size is corrupt: the decoder drops one byte, searches for the next magic and counts the bytes
it skipped (as pymavlink and the FC codec resync). Sizes are capped at VGA, so a corrupt length
can never make it buffer more than one VGA colour frame.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"CDF1"
KIND_DEPTH = 1
KIND_COLOUR = 2
HEADER = struct.Struct("<4sBBHHIQI")
MAX_WIDTH, MAX_HEIGHT = 640, 480
_BYTES_PER_PIXEL = {KIND_DEPTH: 2, KIND_COLOUR: 3}


@dataclass(frozen=True, slots=True)
class StreamFrame:
    """One decoded frame; `pixels` is a read-only view of the received bytes (no copy)."""

    kind: int
    """KIND_DEPTH or KIND_COLOUR."""
    index: int
    t_device_us: int
    pixels: np.ndarray
    """(height, width) uint16 for depth, (height, width, 3) uint8 for colour."""


def encode_frame(kind: int, index: int, t_device_us: int, pixels: np.ndarray) -> bytes:
    """Header + pixels; ValueError for a kind, dtype or size the format cannot carry."""
    expected = {KIND_DEPTH: (np.uint16, 2), KIND_COLOUR: (np.uint8, 3)}.get(kind)
    if expected is None:
        raise ValueError(f"unknown frame kind {kind}")
    dtype, ndim = expected
    if pixels.dtype != dtype or pixels.ndim != ndim or (kind == KIND_COLOUR and pixels.shape[2] != 3):
        raise ValueError(f"kind {kind} needs a {ndim}-D {np.dtype(dtype)} array, got {pixels.dtype} {pixels.shape}")
    if not 0 <= t_device_us < 1 << 64:
        raise ValueError(f"the device timestamp must fit an unsigned 64-bit field, got {t_device_us}")
    height, width = pixels.shape[:2]
    if not (0 < width <= MAX_WIDTH and 0 < height <= MAX_HEIGHT):
        raise ValueError(f"frame size {width}x{height} is beyond {MAX_WIDTH}x{MAX_HEIGHT}")
    payload = np.ascontiguousarray(pixels).astype(pixels.dtype.newbyteorder("<"), copy=False).tobytes()
    return HEADER.pack(MAGIC, kind, 0, width, height, index & 0xFFFFFFFF, t_device_us, len(payload)) + payload


@dataclass
class DecoderStats:
    frames: int = 0
    bytes_skipped: int = 0
    """Bytes dropped while searching for the next frame (corrupt headers, garbage)."""
    corrupt_headers: int = 0


class FrameDecoder:
    """`receive_data(bytes)`, then `next_frame()` until it returns None (needs more data).

    The buffer stays within one VGA colour frame plus what one receive_data added, as long as the
    caller drains it (next_frame until None) after each receive_data, as EmulatedCamera does."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.stats = DecoderStats()

    def receive_data(self, data: bytes) -> None:
        self._buffer += data

    def _header_ok(self, kind: int, flags: int, width: int, height: int, length: int) -> bool:
        per_pixel = _BYTES_PER_PIXEL.get(kind)
        return (per_pixel is not None and flags == 0 and 0 < width <= MAX_WIDTH and 0 < height <= MAX_HEIGHT
                and length == width * height * per_pixel)

    def _skip(self, count: int) -> None:
        del self._buffer[:count]
        self.stats.bytes_skipped += count

    def next_frame(self) -> StreamFrame | None:
        buffer = self._buffer
        while True:
            start = buffer.find(MAGIC)
            if start < 0:  # keep a tail that may be the start of a magic
                self._skip(max(0, len(buffer) - (len(MAGIC) - 1)))
                return None
            if start:
                self._skip(start)
            if len(buffer) < HEADER.size:
                return None
            _, kind, flags, width, height, index, t_us, length = HEADER.unpack_from(buffer)
            if not self._header_ok(kind, flags, width, height, length):
                self.stats.corrupt_headers += 1
                self._skip(1)
                continue
            end = HEADER.size + length
            if len(buffer) < end:
                return None
            payload = bytes(buffer[HEADER.size:end])
            del buffer[:end]
            self.stats.frames += 1
            pixels: np.ndarray
            if kind == KIND_DEPTH:
                pixels = np.frombuffer(payload, dtype="<u2").reshape(height, width)
            else:
                pixels = np.frombuffer(payload, dtype=np.uint8).reshape(height, width, 3)
            return StreamFrame(kind, index, t_us, pixels)
