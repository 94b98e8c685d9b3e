"""The simulator's camera, reached over a unix socket: the same DepthSource as the real Xtion.

The emulator (`companiond-sim devices --camera-link PATH`) renders the scene from the emulated
vehicle's motion and serves each frame in the format of stream_codec.py; this client connects,
decodes, checks each frame against the configured mode and hands it to the daemon through the
same newest-wins slots as the OpenNI2 grabber. Everything after the source is the same code.

Why a unix socket (docs/architecture.md, "The emulated camera"): a QVGA depth frame (150 KiB)
crosses it in about 0.1 ms here, with one copy in the kernel and one into the frame's bytes;
shared memory would save the copies but needs its own signalling and clean-up after a crash,
and zenoh on loopback adds a router and serialisation for nothing the daemon needs.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass
from types import TracebackType

from drivers.timing import Clock, within
from drivers.xtion.frames import ColourFrame, DepthFrame, read_only
from drivers.xtion.latest import LatestSlot
from drivers.xtion.source import CameraError, CameraLost, CameraStats
from drivers.xtion.stream_codec import KIND_COLOUR, KIND_DEPTH, FrameDecoder, StreamFrame

_READ_BYTES = 1 << 18


@dataclass(frozen=True, slots=True)
class EmulatedCameraSettings:
    path: str
    """The emulator's unix socket."""
    width: int = 320
    """Depth and colour width the daemon is configured for; other frames are rejected."""
    height: int = 240
    colour: bool = True
    """Take colour frames (for the video); without, they are read and discarded."""
    stale_timeout_s: float = 1.0
    """No depth frame for this long: CameraLost."""
    connect_timeout_s: float = 2.0


class EmulatedCamera:
    """`async with EmulatedCamera(settings, clock) as camera:`, then `await camera.run()`."""

    def __init__(self, settings: EmulatedCameraSettings, clock: Clock):
        self.settings = settings
        self._clock = clock
        self._decoder = FrameDecoder()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.depth: LatestSlot[DepthFrame] = LatestSlot()
        self.colour: LatestSlot[ColourFrame] | None = LatestSlot() if settings.colour else None
        self._last_index: int | None = None
        self._gaps = 0
        self._rejected = 0

    async def __aenter__(self) -> EmulatedCamera:
        try:
            self._reader, self._writer = await within(
                self._clock, asyncio.open_unix_connection(self.settings.path), self.settings.connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise CameraError(f"emulated camera: cannot connect to {self.settings.path}: "
                              f"{exc or 'timed out'}") from None
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        traceback: TracebackType | None) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await self._writer.wait_closed()

    def _accept(self, frame: StreamFrame) -> None:
        s = self.settings
        if frame.pixels.shape[:2] != (s.height, s.width):
            self._rejected += 1
            return
        now_s = self._clock.monotonic_s()
        if frame.kind == KIND_DEPTH:
            if self._last_index is not None and frame.index > self._last_index + 1:
                self._gaps += frame.index - self._last_index - 1
            self._last_index = frame.index
            self.depth.put(DepthFrame(read_only(frame.pixels), frame.t_device_us, now_s, frame.index))
        elif frame.kind == KIND_COLOUR and self.colour is not None:
            self.colour.put(ColourFrame(read_only(frame.pixels), frame.t_device_us, now_s, frame.index))

    async def run(self) -> None:
        assert self._reader is not None, "enter the camera first"
        timeout_s = self.settings.stale_timeout_s
        last_depth_s = self._clock.monotonic_s()
        while True:
            remaining = timeout_s - (self._clock.monotonic_s() - last_depth_s)
            try:
                data = await within(self._clock, self._reader.read(_READ_BYTES), max(remaining, 0.0))
            except TimeoutError:
                raise CameraLost(f"no depth frame for {timeout_s:g} s") from None
            except (OSError, ConnectionError) as exc:
                raise CameraLost(f"emulated camera stream broke: {exc}") from None
            if not data:
                raise CameraLost("the emulator closed the camera stream")
            self._decoder.receive_data(data)
            before = self.depth.received
            while (frame := self._decoder.next_frame()) is not None:
                self._accept(frame)
            if self.depth.received > before:
                last_depth_s = self._clock.monotonic_s()

    def stats(self) -> CameraStats:
        decoder = self._decoder.stats
        return CameraStats(self.depth.received, self.depth.dropped, self._gaps,
                           0 if self.colour is None else self.colour.received,
                           self._rejected + decoder.corrupt_headers)
