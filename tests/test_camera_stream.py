"""The emulated camera end to end: its wire format, the newest-wins slot, the socket client and the emulator.

- stream_codec: decode(encode(x)) == x exactly (depth uint16, colour uint8), fed whole, one byte at a
  time and many frames joined; garbage and corrupt headers are skipped, counted exactly, and the
  decoder finds the next frame; it never buffers more than one VGA colour frame, whatever it is fed.
- LatestSlot: the newest item wins, replaced ones are counted, a thread hands over the object itself.
- EmulatedCamera over a real unix socket, the peer written by the test (frames, garbage, silence,
  EOF) and the time line a FakeClock: what reaches the daemon, what is refused and counted, when the
  camera counts as lost.
- CameraEmulator: the pose integrated from the shared motion source, and the frames it renders;
  `serve_camera` to `EmulatedCamera` over the same socket as the daemon uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
import threading
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from companiond.clock import FakeClock, SystemClock
from drivers.fc.messages import STANDARD_GRAVITY_MPS2
from drivers.xtion.emulated_camera import EmulatedCamera, EmulatedCameraSettings
from drivers.xtion.latest import LatestSlot
from drivers.xtion.source import CameraError, CameraLost
from drivers.xtion.stream_codec import (
    HEADER,
    KIND_COLOUR,
    KIND_DEPTH,
    MAGIC,
    MAX_HEIGHT,
    MAX_WIDTH,
    FrameDecoder,
    StreamFrame,
    encode_frame,
)
from filters.frames import euler_rate_matrix
from occupancy.geometry import DepthCamera
from sim.camera_emulator import CameraEmulator, CameraPose, CameraServeStats, default_room, serve_camera
from sim.depth_camera import Box, World, wall_ahead
from sim.depth_camera import warm_up as warm_up_renderer
from sim.motion import AtRest, Kinematics

VGA_COLOUR_FRAME = HEADER.size + MAX_WIDTH * MAX_HEIGHT * 3
"""The most the decoder may ever hold: one VGA colour frame with its header."""
W, H = 320, 240
"""The daemon's default camera mode (Config().camera)."""
GUARD_S = 5.0
"""Real-time guard on waits that a bug would otherwise turn into a hang (never reached when passing)."""


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    warm_up_renderer()


def _depth(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 65536, size=(h, w), dtype=np.uint16)


def _colour(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def _buffered(decoder: FrameDecoder) -> int:
    return len(decoder._buffer)  # noqa: SLF001 - the bound on buffering is the behaviour under test


def decode(stream: bytes, chunks: Sequence[int] | None = None,
           decoder: FrameDecoder | None = None) -> tuple[list[StreamFrame], FrameDecoder]:
    """Every frame of `stream`, fed whole or in `chunks` (cycled), draining after each piece."""
    decoder = decoder or FrameDecoder()
    out: list[StreamFrame] = []
    offset, i = 0, 0
    while offset < len(stream):
        size = chunks[i % len(chunks)] if chunks else len(stream)
        decoder.receive_data(stream[offset: offset + size])
        while (frame := decoder.next_frame()) is not None:
            out.append(frame)
        assert _buffered(decoder) <= VGA_COLOUR_FRAME
        offset += size
        i += 1
    return out, decoder


def assert_same(frame: StreamFrame, kind: int, index: int, t_us: int, pixels: np.ndarray) -> None:
    assert (frame.kind, frame.index, frame.t_device_us) == (kind, index, t_us)
    assert frame.pixels.dtype == pixels.dtype and frame.pixels.shape == pixels.shape
    assert np.array_equal(frame.pixels, pixels)
    assert not frame.pixels.flags.writeable


def no_magic(data: bytes) -> bytes:
    """Garbage that cannot hold a frame start: every 'C' (the magic's first byte) turned into 'c'."""
    return data.replace(b"C", b"c")


# ---------------------------------------------------------------- the codec: round trips and chunking


def test_depth_and_colour_decode_to_exactly_what_was_encoded() -> None:
    depth, colour = _depth(), _colour()
    depth[0, :4] = (0, 1, 0xFFFF, 0x0100)  # the edges of uint16 and both byte orders
    stream = encode_frame(KIND_DEPTH, 7, 123_456_789_012, depth) + encode_frame(KIND_COLOUR, 7, 5, colour)
    assert len(stream) == 2 * HEADER.size + W * H * 2 + W * H * 3
    frames, decoder = decode(stream)
    assert len(frames) == 2
    assert_same(frames[0], KIND_DEPTH, 7, 123_456_789_012, depth)
    assert_same(frames[1], KIND_COLOUR, 7, 5, colour)
    assert decoder.stats.frames == 2 and decoder.stats.bytes_skipped == 0 and decoder.stats.corrupt_headers == 0


def test_the_header_is_the_documented_little_endian_layout() -> None:
    data = encode_frame(KIND_DEPTH, 0x01020304, 0x0A0B0C0D0E0F1011, np.array([[0x1234, 0xABCD]], dtype=np.uint16))
    assert HEADER.size == 26
    assert data[:4] == b"CDF1" and data[4] == KIND_DEPTH and data[5] == 0
    assert data[6:8] == (2).to_bytes(2, "little") and data[8:10] == (1).to_bytes(2, "little")
    assert data[10:14] == bytes((4, 3, 2, 1)) and data[14:22] == (0x0A0B0C0D0E0F1011).to_bytes(8, "little")
    assert data[22:26] == (4).to_bytes(4, "little") and data[26:] == bytes((0x34, 0x12, 0xCD, 0xAB))


@pytest.mark.parametrize("chunks", [[1], [3, 1, 7], [4096], [25, 26, 27], None], ids=str)
def test_many_frames_joined_survive_any_chunking(chunks: list[int] | None) -> None:
    sent = [(KIND_DEPTH if i % 3 else KIND_COLOUR, i, i * 33_333,
             _depth(5, 7, i) if i % 3 else _colour(4, 6, i)) for i in range(12)]
    stream = b"".join(encode_frame(*frame) for frame in sent)
    frames, decoder = decode(stream, chunks)
    assert len(frames) == len(sent)
    for frame, expected in zip(frames, sent, strict=True):
        assert_same(frame, *expected)
    assert decoder.stats.bytes_skipped == 0 and _buffered(decoder) == 0


def test_a_full_vga_frame_one_byte_at_a_time_waits_then_decodes() -> None:
    colour = _colour(MAX_HEIGHT, MAX_WIDTH, 3)
    data = encode_frame(KIND_COLOUR, 1, 2, colour)
    decoder = FrameDecoder()
    for i in range(0, len(data) - 1, 4099):  # everything but the last byte: nothing comes out yet
        decoder.receive_data(data[i: min(i + 4099, len(data) - 1)])
        assert decoder.next_frame() is None
    assert _buffered(decoder) == len(data) - 1 == VGA_COLOUR_FRAME - 1
    decoder.receive_data(data[-1:])
    frame = decoder.next_frame()
    assert frame is not None
    assert_same(frame, KIND_COLOUR, 1, 2, colour)
    assert decoder.next_frame() is None and _buffered(decoder) == 0


def test_a_non_contiguous_array_is_sent_as_its_values() -> None:
    base = _depth(10, 12)
    view = base[::2, 1::3]
    assert not view.flags.c_contiguous
    frames, _ = decode(encode_frame(KIND_DEPTH, 0, 0, view))
    assert_same(frames[0], KIND_DEPTH, 0, 0, np.ascontiguousarray(view))


def test_the_frame_index_wraps_at_32_bits() -> None:
    frames, _ = decode(encode_frame(KIND_DEPTH, 2**32 + 5, 0, _depth(1, 1)))
    assert frames[0].index == 5


@pytest.mark.parametrize(("kind", "pixels"), [
    (KIND_DEPTH, np.zeros((4, 4), np.float32)),  # depth must be uint16 millimetres
    (KIND_DEPTH, np.zeros((4, 4), np.int16)),
    (KIND_DEPTH, np.zeros((4, 4), np.uint8)),
    (KIND_DEPTH, np.zeros((4, 4, 1), np.uint16)),  # a 3-D depth image
    (KIND_DEPTH, np.zeros(16, np.uint16)),
    (KIND_DEPTH, np.zeros((0, 4), np.uint16)),  # empty
    (KIND_DEPTH, np.zeros((4, 0), np.uint16)),
    (KIND_DEPTH, np.zeros((1, MAX_WIDTH + 1), np.uint16)),  # beyond VGA
    (KIND_DEPTH, np.zeros((MAX_HEIGHT + 1, 1), np.uint16)),
    (KIND_COLOUR, np.zeros((4, 4), np.uint8)),  # colour needs three channels
    (KIND_COLOUR, np.zeros((4, 4, 4), np.uint8)),
    (KIND_COLOUR, np.zeros((4, 4, 3), np.uint16)),
    (KIND_COLOUR, np.zeros((MAX_HEIGHT, MAX_WIDTH + 1, 3), np.uint8)),
    (3, np.zeros((4, 4), np.uint16)),  # no such kind
    (0, np.zeros((4, 4), np.uint16)),
], ids=lambda value: str(getattr(value, "shape", value)))
def test_encode_refuses_what_the_format_cannot_carry(kind: int, pixels: np.ndarray) -> None:
    with pytest.raises(ValueError):
        encode_frame(kind, 0, 0, pixels)


def test_the_largest_frames_are_accepted() -> None:
    frames, _ = decode(encode_frame(KIND_DEPTH, 0, 0, _depth(MAX_HEIGHT, MAX_WIDTH))
                       + encode_frame(KIND_COLOUR, 1, 0, _colour(MAX_HEIGHT, MAX_WIDTH)))
    assert [f.pixels.shape for f in frames] == [(MAX_HEIGHT, MAX_WIDTH), (MAX_HEIGHT, MAX_WIDTH, 3)]


# ---------------------------------------------------------------- the codec: garbage, corruption, resync


@pytest.mark.parametrize("chunks", [[1], [5, 64], None], ids=str)
def test_garbage_between_frames_is_skipped_and_counted_exactly(chunks: list[int] | None) -> None:
    rng = random.Random("camera-garbage")
    stream, garbage, sent = b"", 0, []
    for i in range(20):
        noise = no_magic(rng.randbytes(rng.randint(0, 60)))
        if i % 4 == 0:
            noise += b"CDF"[: rng.randint(1, 3)]  # a false start: the magic's first bytes, then a real frame
        depth = _depth(3, 4, i)
        stream += noise + encode_frame(KIND_DEPTH, i, i, depth)
        garbage += len(noise)
        sent.append(depth)
    trailing = no_magic(rng.randbytes(50))
    frames, decoder = decode(stream + trailing, chunks)
    assert [f.index for f in frames] == list(range(20))
    assert all(np.array_equal(f.pixels, d) for f, d in zip(frames, sent, strict=True))
    assert decoder.stats.corrupt_headers == 0
    # the trailing garbage is dropped but for a tail that could still begin a magic
    assert decoder.stats.bytes_skipped == garbage + len(trailing) - _buffered(decoder)
    assert _buffered(decoder) <= len(MAGIC) - 1


def _header(kind: int = KIND_DEPTH, flags: int = 0, width: int = 4, height: int = 3, length: int | None = None,
            magic: bytes = MAGIC) -> bytes:
    per_pixel = 3 if kind == KIND_COLOUR else 2
    return HEADER.pack(magic, kind, flags, width, height, 99, 0, width * height * per_pixel if length is None
                       else length)


CORRUPT = {
    "unknown kind": _header(kind=3),
    "kind zero": _header(kind=0),
    "non-zero flags": _header(flags=1),
    "flags 0x80": _header(flags=0x80),
    "length one short": _header(length=4 * 3 * 2 - 1),
    "length one long": _header(length=4 * 3 * 2 + 1),
    "colour length on depth": _header(length=4 * 3 * 3),
    "depth length on colour": _header(kind=KIND_COLOUR, length=4 * 3 * 2),
    "zero width": _header(width=0, length=0),
    "zero height": _header(height=0, length=0),
    "width over 640": _header(width=MAX_WIDTH + 1, height=1),
    "height over 480": _header(width=1, height=MAX_HEIGHT + 1),
    "over VGA both": _header(width=1000, height=1000),
}


@pytest.mark.parametrize("header", CORRUPT.values(), ids=CORRUPT.keys())
@pytest.mark.parametrize("chunks", [[1], None], ids=["bytewise", "whole"])
def test_a_corrupt_header_is_skipped_counted_and_the_next_frame_found(header: bytes, chunks: list[int] | None) -> None:
    corrupt = header + bytes(24)  # a payload of zeros after it: skipped like any garbage
    good = _depth(3, 4, 1)
    stream = encode_frame(KIND_DEPTH, 1, 10, good) + corrupt + encode_frame(KIND_DEPTH, 2, 20, good)
    frames, decoder = decode(stream, chunks)
    assert [(f.index, f.t_device_us) for f in frames] == [(1, 10), (2, 20)]
    assert decoder.stats.corrupt_headers == 1
    assert decoder.stats.bytes_skipped == len(corrupt)
    assert decoder.stats.frames == 2


def test_a_bad_magic_is_just_garbage() -> None:
    stream = _header(magic=b"CDF2") + bytes(24) + encode_frame(KIND_DEPTH, 2, 0, _depth(3, 4))
    frames, decoder = decode(stream)
    assert [f.index for f in frames] == [2]
    assert decoder.stats.corrupt_headers == 0 and decoder.stats.bytes_skipped == HEADER.size + 24


def test_a_corrupt_length_never_makes_the_decoder_wait_for_it() -> None:
    # 1000 x 1000 colour would be 3 MB: refused on the header alone, nothing kept waiting for it
    decoder = FrameDecoder()
    decoder.receive_data(_header(kind=KIND_COLOUR, width=1000, height=1000))
    assert decoder.next_frame() is None
    assert decoder.stats.corrupt_headers == 1 and _buffered(decoder) <= len(MAGIC) - 1


def test_a_stream_of_garbage_is_never_buffered() -> None:
    rng = np.random.default_rng(5)
    decoder = FrameDecoder()
    total = 0
    for _ in range(32):  # 2 MiB of noise
        chunk = no_magic(rng.integers(0, 256, 1 << 16, dtype=np.uint8).tobytes())
        decoder.receive_data(chunk)
        total += len(chunk)
        assert decoder.next_frame() is None
        assert _buffered(decoder) <= len(MAGIC) - 1
    assert decoder.stats.bytes_skipped == total - _buffered(decoder)


def test_garbage_made_of_plausible_headers_stays_within_one_vga_frame() -> None:
    # The worst case: headers that pass every check and announce the largest frame. The decoder must
    # wait for such a frame (it cannot tell), but never holds more than that one frame.
    fake = _header(kind=KIND_COLOUR, width=MAX_WIDTH, height=MAX_HEIGHT)
    decoder = FrameDecoder()
    stream = (fake + bytes(1000)) * 1200  # 1.2 MB: more than one announced frame's length
    frames, decoder = decode(stream, [4096], decoder)
    assert len(frames) == 1 and frames[0].pixels.shape == (MAX_HEIGHT, MAX_WIDTH, 3)  # a phantom, bounded
    assert _buffered(decoder) <= VGA_COLOUR_FRAME


# ---------------------------------------------------------------- the codec: hypothesis

_SIZES = st.tuples(st.integers(1, 9), st.integers(1, 9))


@st.composite
def _frames(draw: st.DrawFn) -> tuple[int, int, int, np.ndarray]:
    kind = draw(st.sampled_from((KIND_DEPTH, KIND_COLOUR)))
    h, w = draw(_SIZES)
    shape = (h, w) if kind == KIND_DEPTH else (h, w, 3)
    pixels = draw(hnp.arrays(np.uint16 if kind == KIND_DEPTH else np.uint8, shape))
    return kind, draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**64 - 1)), pixels


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(_frames(), st.binary(max_size=40)), min_size=1, max_size=8),
       st.lists(st.integers(1, 200), min_size=1, max_size=5))
def test_property_frames_survive_garbage_and_chunking(items: list[tuple[tuple[int, int, int, np.ndarray], bytes]],
                                                      chunks: list[int]) -> None:
    for _, garbage in items:
        assume(MAGIC not in garbage)
    stream = b"".join(garbage + encode_frame(*frame) for frame, garbage in items)
    frames, decoder = decode(stream, chunks)
    assert len(frames) == len(items)
    for decoded, (frame, _) in zip(frames, items, strict=True):
        assert_same(decoded, *frame)
    assert decoder.stats.bytes_skipped == sum(len(garbage) for _, garbage in items)
    assert decoder.stats.corrupt_headers == 0 and _buffered(decoder) == 0


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=64), st.just(MAGIC), st.just(_header()),
                          st.just(_header(kind=9)), st.just(_header(length=5))), max_size=40),
       st.lists(st.integers(1, 100), min_size=1, max_size=4))
def test_property_arbitrary_bytes_never_raise_and_stay_bounded(pieces: list[bytes], chunks: list[int]) -> None:
    stream = b"".join(pieces)
    frames, decoder = decode(stream, chunks)  # asserts the bound after every piece
    for frame in frames:
        assert frame.kind in (KIND_DEPTH, KIND_COLOUR) and frame.pixels.shape[0] <= MAX_HEIGHT
    assert decoder.stats.frames == len(frames)
    assert decoder.stats.bytes_skipped + _buffered(decoder) + sum(HEADER.size + f.pixels.nbytes for f in frames) \
        == len(stream)


# ---------------------------------------------------------------- LatestSlot


def test_the_newest_item_wins_and_replaced_ones_are_counted() -> None:
    async def main() -> None:
        slot: LatestSlot[str] = LatestSlot()
        assert slot.take_nowait() is None
        for item in ("a", "b", "c"):
            slot.put(item)
        assert await slot.get() == "c"
        assert (slot.received, slot.dropped) == (3, 2)
        assert slot.take_nowait() is None
        slot.put("d")
        assert slot.take_nowait() == "d" and slot.dropped == 2  # taken in time: not a drop

    asyncio.run(main())


def test_get_waits_for_the_next_put() -> None:
    async def main() -> None:
        slot: LatestSlot[int] = LatestSlot()
        waiter = asyncio.create_task(slot.get())
        for _ in range(3):
            await asyncio.sleep(0)
        assert not waiter.done()
        slot.put(1)
        assert await asyncio.wait_for(waiter, GUARD_S) == 1

    asyncio.run(main())


def test_a_thread_hands_over_the_object_itself() -> None:
    async def main() -> None:
        slot: LatestSlot[np.ndarray] = LatestSlot()
        items = [np.full(3, i) for i in range(50)]
        thread = threading.Thread(target=lambda: [slot.put_threadsafe(item) for item in items])
        thread.start()
        first = await asyncio.wait_for(slot.get(), GUARD_S)
        thread.join()
        while slot.received < len(items):
            await asyncio.sleep(0)
        last = slot.take_nowait()
        assert any(first is item for item in items)  # no copy
        assert last is items[-1] or (last is None and first is items[-1])
        # every item was either taken or counted as replaced
        assert slot.received == 50 and slot.dropped == 50 - 1 - (last is not None)

    asyncio.run(main())


def test_put_threadsafe_after_the_loop_closed_is_a_no_op() -> None:
    loop = asyncio.new_event_loop()
    slot: LatestSlot[int] = LatestSlot(loop)
    loop.close()
    slot.put_threadsafe(1)  # the grabber thread outliving the loop must not raise
    assert slot.received == 0


# ---------------------------------------------------------------- EmulatedCamera against a test peer


class Peer:
    """The emulator's end of the socket, played by the test: it writes what the test gives it."""

    def __init__(self) -> None:
        self.writer: asyncio.StreamWriter | None = None
        self.connected = asyncio.Event()

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.connected.set()

    async def send(self, *data: bytes) -> None:
        await asyncio.wait_for(self.connected.wait(), GUARD_S)
        assert self.writer is not None
        for piece in data:
            self.writer.write(piece)
        await self.writer.drain()

    def close(self) -> None:
        assert self.writer is not None
        self.writer.close()


@contextlib.asynccontextmanager
async def peer_at(path: Path) -> AsyncIterator[Peer]:
    peer = Peer()
    server = await asyncio.start_unix_server(peer._on_client, path=str(path))  # noqa: SLF001
    try:
        yield peer
    finally:
        if peer.writer is not None:
            peer.writer.close()
        server.close()
        await server.wait_closed()


def depth_bytes(index: int, t_us: int | None = None, h: int = H, w: int = W) -> bytes:
    return encode_frame(KIND_DEPTH, index, index * 33_333 if t_us is None else t_us, _depth(h, w, index))


def colour_bytes(index: int, h: int = H, w: int = W) -> bytes:
    return encode_frame(KIND_COLOUR, index, index * 33_333, _colour(h, w, index))


async def until(condition, what: str) -> None:
    """Let the loop run until `condition()` (the socket and the camera's task make progress)."""
    deadline = time.monotonic() + GUARD_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.001)


def test_frames_arrive_read_only_with_their_stamps_and_the_clocks_receive_time(tmp_path: Path) -> None:
    path = tmp_path / "cam"
    clock = FakeClock(start_s=42.0)

    async def main() -> None:
        async with peer_at(path) as peer, EmulatedCamera(EmulatedCameraSettings(str(path)), clock) as camera:
            task = asyncio.create_task(camera.run())
            await peer.send(depth_bytes(3, 111), colour_bytes(3))
            depth = await asyncio.wait_for(camera.depth.get(), GUARD_S)
            assert camera.colour is not None
            colour = await asyncio.wait_for(camera.colour.get(), GUARD_S)
            assert (depth.index, depth.t_device_us, depth.t_rx_s) == (3, 111, 42.0)
            assert depth.depth_mm.shape == (H, W) and depth.depth_mm.dtype == np.uint16
            assert np.array_equal(depth.depth_mm, _depth(H, W, 3)) and not depth.depth_mm.flags.writeable
            assert colour.rgb.shape == (H, W, 3) and colour.rgb.dtype == np.uint8
            assert np.array_equal(colour.rgb, _colour(H, W, 3)) and not colour.rgb.flags.writeable
            assert (colour.index, colour.t_rx_s) == (3, 42.0)
            await clock.advance(0.25)
            await peer.send(depth_bytes(4))
            assert (await asyncio.wait_for(camera.depth.get(), GUARD_S)).t_rx_s == 42.25
            stats = camera.stats()
            assert (stats.depth_frames, stats.depth_dropped, stats.depth_gaps, stats.colour_frames,
                    stats.rejected) == (2, 0, 0, 1, 0)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())


def test_a_frame_split_across_many_writes_arrives_whole(tmp_path: Path) -> None:
    path = tmp_path / "cam"
    data = depth_bytes(0) + depth_bytes(1)

    async def main() -> None:
        async with peer_at(path) as peer, EmulatedCamera(EmulatedCameraSettings(str(path)), FakeClock()) as camera:
            task = asyncio.create_task(camera.run())
            for i in range(0, len(data), 7777):
                await peer.send(data[i: i + 7777])
                await asyncio.sleep(0)
            await until(lambda: camera.depth.received == 2, "two depth frames")
            frame = camera.depth.take_nowait()
            assert frame is not None and frame.index == 1 and np.array_equal(frame.depth_mm, _depth(H, W, 1))
            assert camera.stats().rejected == 0
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())


def test_index_gaps_are_counted_and_replaced_frames_are_drops(tmp_path: Path) -> None:
    path = tmp_path / "cam"

    async def main() -> None:
        async with peer_at(path) as peer, EmulatedCamera(EmulatedCameraSettings(str(path)), FakeClock()) as camera:
            task = asyncio.create_task(camera.run())
            await peer.send(*(depth_bytes(i) for i in (0, 1, 4, 5, 9)))  # 2 + 3 lost on the way
            await until(lambda: camera.depth.received == 5, "five depth frames")
            stats = camera.stats()
            assert stats.depth_gaps == 5 and stats.depth_frames == 5
            assert stats.depth_dropped == 4  # nobody took any: all but the newest were replaced
            assert camera.depth.take_nowait().index == 9  # type: ignore[union-attr]
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())


def test_wrong_size_and_corrupt_frames_are_counted_and_never_delivered(tmp_path: Path) -> None:
    path = tmp_path / "cam"
    # a corrupt header (flags set) on a correct-size frame: counted as rejected, then skipped
    corrupt = bytearray(depth_bytes(2))
    corrupt[5] = 1

    async def main() -> None:
        async with peer_at(path) as peer, EmulatedCamera(EmulatedCameraSettings(str(path)), FakeClock()) as camera:
            task = asyncio.create_task(camera.run())
            await peer.send(depth_bytes(0, h=120, w=160), colour_bytes(0, h=480, w=640), depth_bytes(1, h=H, w=W + 4),
                            bytes(corrupt), depth_bytes(3), colour_bytes(3))
            await until(lambda: camera.depth.received == 1 and camera.colour.received == 1,  # type: ignore[union-attr]
                        "the correct frames")
            frame = camera.depth.take_nowait()
            assert frame is not None and frame.index == 3
            stats = camera.stats()
            assert stats.rejected == 4 and stats.depth_frames == 1 and stats.colour_frames == 1
            assert stats.depth_gaps == 0  # the refused frames never reached the gap count
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())


def test_without_colour_the_colour_frames_are_read_and_discarded(tmp_path: Path) -> None:
    path = tmp_path / "cam"

    async def main() -> None:
        settings_ = EmulatedCameraSettings(str(path), colour=False)
        async with peer_at(path) as peer, EmulatedCamera(settings_, FakeClock()) as camera:
            assert camera.colour is None
            task = asyncio.create_task(camera.run())
            await peer.send(colour_bytes(0), depth_bytes(0), colour_bytes(1), depth_bytes(1))
            await until(lambda: camera.depth.received == 2, "two depth frames")
            stats = camera.stats()
            assert stats.colour_frames == 0 and stats.rejected == 0 and stats.depth_gaps == 0
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())


def test_the_emulator_closing_the_stream_is_camera_lost(tmp_path: Path) -> None:
    path = tmp_path / "cam"

    async def main() -> None:
        async with peer_at(path) as peer, EmulatedCamera(EmulatedCameraSettings(str(path)), FakeClock()) as camera:
            task = asyncio.create_task(camera.run())
            await peer.send(depth_bytes(0), depth_bytes(1)[:1000])  # and half a frame
            await until(lambda: camera.depth.received == 1, "the first frame")
            peer.close()
            with pytest.raises(CameraLost, match="closed"):
                await asyncio.wait_for(task, GUARD_S)

    asyncio.run(main())


def test_no_depth_frame_for_the_stale_timeout_is_camera_lost(tmp_path: Path) -> None:
    path = tmp_path / "cam"
    clock = FakeClock(start_s=100.0)

    async def main() -> None:
        settings_ = EmulatedCameraSettings(str(path), stale_timeout_s=1.0)
        async with peer_at(path) as peer, EmulatedCamera(settings_, clock) as camera:
            task = asyncio.create_task(camera.run())
            await peer.send(depth_bytes(0))
            await until(lambda: camera.depth.received == 1 and clock.sleepers == 1, "a frame, then the next read")
            await clock.advance(0.8)
            # a new depth frame 0.8 s later restarts the timeout; colour and wrong-size frames do not
            await peer.send(depth_bytes(1))
            await until(lambda: camera.depth.received == 2 and clock.sleepers == 1, "the second frame")
            await clock.advance(0.5)
            await peer.send(colour_bytes(2), depth_bytes(2, h=120, w=160))
            await until(lambda: camera.colour.received == 1 and camera.stats().rejected == 1  # type: ignore[union-attr]
                        and clock.sleepers == 1, "the colour frame and the refused one")
            await clock.advance(0.45)  # 0.95 s since the last good depth frame
            assert not task.done()
            await clock.advance(0.1)
            with pytest.raises(CameraLost, match="no depth frame for 1 s"):
                await asyncio.wait_for(task, GUARD_S)
            assert camera.stats().rejected == 1

    asyncio.run(main())


def test_connecting_where_nothing_listens_is_a_camera_error(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-socket"
    stale = tmp_path / "stale"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(stale))  # a socket file left behind by a dead emulator: bound, not listening
    listener.close()

    async def main(path: Path) -> None:
        async with EmulatedCamera(EmulatedCameraSettings(str(path), connect_timeout_s=0.5), SystemClock()):
            pass

    for path in (missing, stale):
        with pytest.raises(CameraError, match=path.name) as raised:
            asyncio.run(main(path))
        assert not isinstance(raised.value, CameraLost)  # opening failed: not a loss of a running stream


# ---------------------------------------------------------------- CameraEmulator: pose and frames


@dataclass
class Steady:
    """A motion source with constant kinematics (only `kinematics` is read by the camera emulator)."""

    velocity_h_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rates_q_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    height_m: float = 1.0

    def kinematics(self, t_s: float) -> Kinematics:
        return Kinematics(self.velocity_h_mps, self.roll_rad, self.pitch_rad, self.rates_q_radps,
                          (0.0, 0.0, -STANDARD_GRAVITY_MPS2), self.height_m)


def test_the_first_advance_only_places_the_vehicle_at_its_height() -> None:
    pose = CameraPose(np.array([1.0, 2.0, 0.0]), 0.3)
    tilt = pose.advance(Steady((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), roll_rad=0.05, pitch_rad=-0.1, height_m=1.5), 10.0)
    assert tilt == (0.05, -0.1)
    assert np.array_equal(pose.position_ned_m, [1.0, 2.0, -1.5]) and pose.yaw_rad == 0.3 and pose.t_s == 10.0


def test_one_step_moves_along_the_heading_and_turns_by_the_yaw_rate() -> None:
    motion = Steady((0.5, -0.2, 0.3), (0.0, 0.0, 0.4), height_m=1.2)
    pose = CameraPose(np.zeros(3), math.pi / 2)
    pose.advance(motion, 0.0)
    pose.advance(motion, 0.5)
    # heading east: forward in H is east in NED, right in H is south; height from the motion, not integrated
    assert pose.position_ned_m == pytest.approx([0.2 * 0.5, 0.5 * 0.5, -1.2], abs=1e-12)
    assert pose.yaw_rad == pytest.approx(math.pi / 2 + 0.4 * 0.5, abs=1e-12)


def test_constant_velocity_and_yaw_rate_integrate_to_the_arc() -> None:
    v, r, duration, dt = (0.6, 0.25, 0.0), 0.5, 2.0, 1e-3
    motion = Steady(v, (0.0, 0.0, r))
    pose = CameraPose()
    for i in range(round(duration / dt) + 1):
        pose.advance(motion, i * dt)
    theta = r * duration
    expected = (v[0] * math.sin(theta) - v[1] * (1.0 - math.cos(theta))) / r, \
               (v[0] * (1.0 - math.cos(theta)) + v[1] * math.sin(theta)) / r
    assert pose.yaw_rad == pytest.approx(theta, abs=1e-9)
    assert pose.position_ned_m[:2] == pytest.approx(expected, abs=2e-3)  # forward Euler, O(dt)
    assert pose.position_ned_m[2] == -1.0


def test_the_yaw_rate_is_the_euler_rate_of_the_body_rates_when_tilted() -> None:
    roll, pitch, rates = 0.3, -0.2, (0.1, 0.2, 0.4)
    motion = Steady((0.0, 0.0, 0.0), rates, roll_rad=roll, pitch_rad=pitch)
    pose = CameraPose()
    pose.advance(motion, 0.0)
    pose.advance(motion, 0.1)
    yaw_rate = (euler_rate_matrix(roll, pitch) @ np.asarray(rates))[2]
    assert pose.yaw_rad == pytest.approx(yaw_rate * 0.1, rel=1e-12)


def test_a_repeated_time_does_not_move_the_pose() -> None:
    motion = Steady((1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    pose = CameraPose()
    pose.advance(motion, 1.0)
    pose.advance(motion, 1.0)
    assert np.array_equal(pose.position_ned_m, [0.0, 0.0, -1.0]) and pose.yaw_rad == 0.0


def _decoded(frames: list[bytes]) -> list[StreamFrame]:
    out, decoder = decode(b"".join(frames))
    assert decoder.stats.bytes_skipped == 0
    return out


def _centre_mm(depth: np.ndarray) -> float:
    h, w = depth.shape
    return float(np.median(depth[h // 2 - 4: h // 2 + 5, w // 2 - 4: w // 2 + 5]))


CAMERA_OFFSET_M = DepthCamera.xtion(320).p_q_c_m[0]
"""The optical centre is this far ahead of the vehicle's centre (occupancy/geometry.py)."""


def test_a_wall_ahead_is_rendered_at_its_distance_less_the_cameras_offset() -> None:
    assert CAMERA_OFFSET_M == 0.12
    emulator = CameraEmulator(Steady(), DepthCamera.xtion(320), World((wall_ahead(2.0),), floor_z_m=0.0), seed=1)
    depth_frame, colour_frame = _decoded(emulator.frames(0.0))
    assert depth_frame.kind == KIND_DEPTH and colour_frame.kind == KIND_COLOUR
    assert depth_frame.pixels.shape == (240, 320) and colour_frame.pixels.shape == (240, 320, 3)
    assert _centre_mm(depth_frame.pixels) == pytest.approx((2.0 - CAMERA_OFFSET_M) * 1000.0, abs=3.0)
    # colour: a grey shading of the depth, black where there is none
    grey = colour_frame.pixels
    assert np.array_equal(grey[..., 0], grey[..., 1]) and np.array_equal(grey[..., 0], grey[..., 2])
    assert np.array_equal(grey[..., 0] == 0, depth_frame.pixels == 0)


def test_the_frames_follow_the_motion_and_the_start_pose() -> None:
    # Heading east from (1, -1), flying 0.5 m/s forward: a wall 3 m east of the start is 2 m away after 2 s.
    wall = Box((-5.0, 2.0, -3.0), (5.0, 2.2, 0.0))
    emulator = CameraEmulator(Steady((0.5, 0.0, 0.0)), DepthCamera.xtion(320), World((wall,), floor_z_m=0.0),
                              colour=False, start_ned_m=(1.0, -1.0, 0.0), start_yaw_rad=math.pi / 2)
    first = _decoded(emulator.frames(0.0))
    later = _decoded(emulator.frames(1.0))
    last = _decoded(emulator.frames(2.0))
    assert [len(first), len(later), len(last)] == [1, 1, 1]  # no colour asked for
    assert [f.index for f in first + later + last] == [0, 1, 2] and emulator.index == 3
    assert [f.t_device_us for f in first + later + last] == [0, 1_000_000, 2_000_000]
    for frame, distance_m in zip(first + later + last, (3.0, 2.5, 2.0), strict=True):
        assert _centre_mm(frame.pixels) == pytest.approx((distance_m - CAMERA_OFFSET_M) * 1000.0, abs=4.0)
    assert emulator.pose.position_ned_m == pytest.approx([1.0, 0.0, -1.0])


def test_the_default_room_surrounds_the_start() -> None:
    room = default_room(4.0, 2.6)
    assert len(room.boxes) == 5 and room.floor_z_m == 0.0
    for box in room.boxes[:4]:  # four walls, 4 m from the start, from the floor to the ceiling
        assert box.horizontal_distance_m(0.0, 0.0) == pytest.approx(4.0)
        assert box.min_ned_m[2] == -2.6 and box.max_ned_m[2] == 0.0
    # 2.5 m from the middle toward the north wall, at 1 m: the wall is 1.5 m less the offset ahead
    emulator = CameraEmulator(Steady(), DepthCamera.xtion(320), room, colour=False, start_ned_m=(2.5, 0.0, 0.0))
    (frame,) = _decoded(emulator.frames(0.0))
    assert _centre_mm(frame.pixels) == pytest.approx((1.5 - CAMERA_OFFSET_M) * 1000.0, abs=3.0)


# ---------------------------------------------------------------- serve_camera -> EmulatedCamera


def test_served_frames_reach_the_camera_client_and_stop_is_camera_lost(tmp_path: Path) -> None:
    path = tmp_path / "camera.sock"
    emulator = CameraEmulator(AtRest(), DepthCamera.xtion(320), World((wall_ahead(2.0),), floor_z_m=0.0), seed=2)
    stats = CameraServeStats()

    async def main() -> None:
        stop = asyncio.Event()
        server = asyncio.create_task(serve_camera(emulator, path, stop, 60.0, time.monotonic, time.monotonic(),
                                                  stats))
        await until(path.exists, "the camera socket")
        clock = SystemClock()
        async with EmulatedCamera(EmulatedCameraSettings(str(path)), clock) as camera:
            run = asyncio.create_task(camera.run())
            frames = []
            before = clock.monotonic_s()
            for _ in range(4):
                frames.append(await asyncio.wait_for(camera.depth.get(), GUARD_S))
            after = clock.monotonic_s()
            assert camera.colour is not None
            colour = await asyncio.wait_for(camera.colour.get(), GUARD_S)
            for frame in frames:
                assert frame.depth_mm.shape == (240, 320) and frame.depth_mm.dtype == np.uint16
                assert not frame.depth_mm.flags.writeable
                assert before <= frame.t_rx_s <= after
                # AtRest holds the camera 8 cm above the floor: the wall is 2 m ahead of the vehicle
                assert _centre_mm(frame.depth_mm) == pytest.approx((2.0 - CAMERA_OFFSET_M) * 1000.0, abs=4.0)
            assert colour.rgb.shape == (240, 320, 3) and colour.rgb.dtype == np.uint8
            indices = [f.index for f in frames]
            assert indices == sorted(indices) and len(set(indices)) == 4
            t_us = [f.t_device_us for f in frames]
            assert t_us == sorted(t_us)
            assert camera.stats().rejected == 0 and camera.stats().depth_gaps == 0
            stop.set()
            await asyncio.wait_for(server, GUARD_S)
            with pytest.raises(CameraLost):
                await asyncio.wait_for(run, GUARD_S)
        assert stats.clients == 1 and stats.sent >= 4
        assert not path.exists()  # the socket is removed when the emulator stops

    asyncio.run(main())


def test_serve_camera_replaces_a_stale_socket_file(tmp_path: Path) -> None:
    path = tmp_path / "camera.sock"
    path.write_bytes(b"left over")
    emulator = CameraEmulator(AtRest(), DepthCamera(width=32, height=24, cx=15.5, cy=11.5), colour=False)

    async def main() -> None:
        stop = asyncio.Event()
        server = asyncio.create_task(serve_camera(emulator, path, stop, 100.0, time.monotonic, time.monotonic()))
        await until(lambda: path.is_socket(), "the camera socket")
        reader, writer = await asyncio.open_unix_connection(str(path))
        decoder = FrameDecoder()
        while (frame := decoder.next_frame()) is None:
            decoder.receive_data(await asyncio.wait_for(reader.read(1 << 16), GUARD_S))
        assert frame.kind == KIND_DEPTH and frame.pixels.shape == (24, 32)
        writer.close()
        stop.set()
        await asyncio.wait_for(server, GUARD_S)

    asyncio.run(main())
