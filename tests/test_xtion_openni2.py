"""The OpenNI2 backend on real OpenNI2: Debian's libopenni2-0 and its hardware-free Dummy device.

The Dummy streams 320x240 DEPTH_1_MM and RGB888 at 30 fps, cannot change mode, has no registration
and no mirroring setting; it draws row 0 of depth at 2000 mm and colour pixel (0, 0) pure blue, and
stamps frame n with n * 33 ms. The whole file skips, saying what to install, where OpenNI2 is missing.
"""

from __future__ import annotations

import asyncio
import ctypes
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("openni", reason="the OpenNI2 tests need the Python bindings: pip install 'openni>=2.3,<3'")

from companiond.clock import SystemClock  # noqa: E402
from drivers.timing import within  # noqa: E402
from drivers.xtion.openni2_camera import (  # noqa: E402
    OpenNI2Camera,
    OpenNI2Settings,
    colour_frame_from_oni,
    depth_frame_from_oni,
    find_runtime,
)
from drivers.xtion.source import CameraError, CameraLost  # noqa: E402

try:
    RUNTIME = find_runtime()
except CameraError as exc:
    pytest.skip(f"the OpenNI2 tests skip: {exc}", allow_module_level=True)
if not any(RUNTIME.drivers.glob("libDummyDevice.so*")):
    pytest.skip(f"the OpenNI2 tests skip: no Dummy driver in {RUNTIME.drivers} (Debian's libopenni2-0 ships it)",
                allow_module_level=True)

DUMMY_FRAME_US = 33_000


def dummy(**overrides) -> OpenNI2Settings:
    return OpenNI2Settings(uri="Dummy", **overrides)


class OffsetClock(SystemClock):
    """The system's time moved by 1000 s: a stamp taken from any other clock would show."""

    def monotonic_s(self) -> float:
        return super().monotonic_s() + 1000.0


class BreaksInTheGrabber(SystemClock):
    """Raises in the grabber thread after `after` readings there: an error the driver did not foresee."""

    def __init__(self, after: int):
        self.after = after
        self.readings = 0

    def monotonic_s(self) -> float:
        if threading.current_thread().name == "xtion-grabber":
            self.readings += 1
            if self.readings > self.after:
                raise RuntimeError("the grabber's clock broke")
        return super().monotonic_s()


class FreezesInTheGrabber(SystemClock):
    """Holds the grabber thread at its reading number `after + 1` until thawed: frames stop reaching the daemon.

    Not by stopping the stream underneath the grabber: a stop between its wait and its read leaves
    `read_frame` blocked for ever (OpenNI2 said a frame was ready, then dropped it)."""

    def __init__(self, after: int):
        self.after = after
        self.readings = 0
        self.frozen = threading.Event()
        self.thaw = threading.Event()

    def monotonic_s(self) -> float:
        if threading.current_thread().name == "xtion-grabber":
            self.readings += 1
            if self.readings > self.after:
                self.frozen.set()
                self.thaw.wait(10.0)
        return super().monotonic_s()


async def take_all(slot, into: list) -> None:
    while True:
        into.append(await slot.get())


# ---------------------------------------------------------------- settings and the edge checks


@pytest.mark.parametrize("overrides, message", [
    ({"width": 640, "height": 240}, "not an Xtion depth mode"),
    ({"width": 320, "height": 200}, "not an Xtion depth mode"),
    ({"fps": 25}, "25 fps is not offered"),
    ({"width": 640, "height": 480, "fps": 60}, "60 fps is not offered at 640x480"),
    ({"fps": 60, "registration": True}, "registration works at 30 fps only"),
    ({"stale_timeout_s": 0.0}, "stale_timeout_s must be positive"),
    ({"stale_timeout_s": -1.0}, "stale_timeout_s must be positive"),
    ({"stale_timeout_s": math.nan}, "stale_timeout_s must be positive"),
])
def test_settings_refuse_what_the_xtion_cannot_do(overrides, message):
    with pytest.raises(ValueError, match=message):
        OpenNI2Settings(**overrides)


def test_settings_accept_every_xtion_mode():
    for width, height, fps in ((320, 240, 30), (320, 240, 60), (640, 480, 30)):
        assert OpenNI2Settings(width=width, height=height, fps=fps).fps == fps
    assert OpenNI2Settings(registration=True).registration


class FakeOniFrame:
    """What the grabber reads of an OpenNI2 frame, over a buffer of our own."""

    def __init__(self, pixels: np.ndarray, pixel_format: int, stride: int | None = None):
        self._buffer = (ctypes.c_uint8 * pixels.nbytes).from_buffer_copy(pixels.tobytes())
        self.data = ctypes.addressof(self._buffer)
        self.dataSize = pixels.nbytes
        self.height, self.width = pixels.shape[:2]
        self.stride = stride if stride is not None else pixels.nbytes // self.height
        self.videoMode = SimpleNamespace(pixelFormat=pixel_format)
        self.timestamp = 2 * DUMMY_FRAME_US
        self.frameIndex = 2

    def get_buffer_as_uint16(self):
        return (ctypes.c_uint16 * (self.dataSize // 2)).from_address(self.data)

    def get_buffer_as_uint8(self):
        return (ctypes.c_uint8 * self.dataSize).from_address(self.data)


def test_a_frame_is_copied_once_out_of_the_driver_buffer_and_read_only():
    pixels = np.arange(240 * 320, dtype=np.uint16).reshape(240, 320)
    raw = FakeOniFrame(pixels, 100)
    frame = depth_frame_from_oni(raw, 320, 240, 5.0)
    assert frame is not None and frame.t_device_us == 2 * DUMMY_FRAME_US and frame.index == 2 and frame.t_rx_s == 5.0
    ctypes.memset(raw.data, 0, raw.dataSize)  # the driver reuses its buffer once the frame is released
    assert np.array_equal(frame.depth_mm, pixels) and frame.depth_mm.flags.owndata
    with pytest.raises(ValueError):
        frame.depth_mm[0, 0] = 1
    rgb = np.random.default_rng(3).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    colour = colour_frame_from_oni(FakeOniFrame(rgb, 200), 320, 240, 5.0)
    assert colour is not None and np.array_equal(colour.rgb, rgb) and not colour.rgb.flags.writeable


def test_frames_of_another_mode_are_refused_at_the_edge():
    depth = np.zeros((240, 320), np.uint16)
    assert depth_frame_from_oni(FakeOniFrame(np.zeros((480, 640), np.uint16), 100), 320, 240, 0.0) is None
    assert depth_frame_from_oni(FakeOniFrame(depth, 101), 320, 240, 0.0) is None  # 100 um units, not mm
    assert depth_frame_from_oni(FakeOniFrame(depth, 100, stride=704), 320, 240, 0.0) is None  # padded rows
    truncated = FakeOniFrame(depth, 100)
    truncated.dataSize -= 2
    assert depth_frame_from_oni(truncated, 320, 240, 0.0) is None
    assert colour_frame_from_oni(FakeOniFrame(depth, 100), 320, 240, 0.0) is None
    assert colour_frame_from_oni(FakeOniFrame(np.zeros((240, 320, 3), np.uint8), 201), 320, 240, 0.0) is None


# ---------------------------------------------------------------- the Dummy device


@pytest.mark.slow
def test_dummy_streams_depth_and_colour_at_30_hz_for_3_s():
    async def main():
        clock = OffsetClock()
        camera = OpenNI2Camera(dummy(), clock)
        opened_s = clock.monotonic_s()
        async with camera:
            watch = asyncio.create_task(camera.run(), name="xtion-run")
            colours: list = []
            colour_task = asyncio.create_task(take_all(camera.colour, colours), name="take-colour")
            depths = []
            end = clock.monotonic_s() + 3.0
            while clock.monotonic_s() < end:
                depths.append(await within(clock, camera.depth.get(), 1.0))
            colour_task.cancel()
            assert not watch.done()
            watch.cancel()
            stats = camera.stats()
        return opened_s, clock.monotonic_s(), depths, colours, stats

    opened_s, closed_s, depths, colours, stats = asyncio.run(main())
    rate_hz = (len(depths) - 1) / (depths[-1].t_rx_s - depths[0].t_rx_s)
    assert 20.0 <= rate_hz <= 40.0, rate_hz
    assert len(colours) >= 0.6 * len(depths)
    for frame in depths:
        assert frame.depth_mm.shape == (240, 320) and frame.depth_mm.dtype == np.uint16
        assert not frame.depth_mm.flags.writeable and frame.depth_mm.flags.owndata
        assert (frame.depth_mm[0] == 2000).all()
        assert frame.t_device_us == frame.index * DUMMY_FRAME_US
        assert opened_s <= frame.t_rx_s <= closed_s
    for frame in colours:
        assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8 and not frame.rgb.flags.writeable
        assert tuple(frame.rgb[0, 0]) == (0, 0, 255)
    for frames in (depths, colours):
        assert all(b.index > a.index and b.t_device_us > a.t_device_us and b.t_rx_s >= a.t_rx_s
                   for a, b in zip(frames, frames[1:], strict=False))
    assert stats.depth_frames >= len(depths) and stats.depth_gaps == 0 and stats.rejected == 0
    assert stats.colour_frames >= len(colours)


def test_close_then_reopen_and_two_devices_at_once():
    async def first_frame(camera, clock):
        return await within(clock, camera.depth.get(), 2.0)

    async def main():
        clock = SystemClock()
        camera = OpenNI2Camera(dummy(colour=False), clock)
        async with camera:
            await first_frame(camera, clock)
        async with camera:  # the same camera again, after it closed
            assert (await first_frame(camera, clock)).depth_mm.shape == (240, 320)
        # The Dummy driver also answers to "Oz": two devices share one runtime, and one closing keeps it.
        async with OpenNI2Camera(dummy(), clock) as dummy_camera:
            with pytest.raises(CameraError, match="already open in this process"):
                async with OpenNI2Camera(dummy(), clock):
                    pass
            async with OpenNI2Camera(OpenNI2Settings(uri="Oz"), clock) as oz:
                await first_frame(oz, clock)
                await first_frame(dummy_camera, clock)
            dummy_camera.depth.take_nowait()
            assert (await first_frame(dummy_camera, clock)).index > 0

    asyncio.run(main())


def test_failed_opens_say_why_and_the_next_open_works():
    async def main():
        clock = SystemClock()
        with pytest.raises(CameraError, match=r"streams depth at 320x240@30 DEPTH_1_MM, not the configured "
                                              r"640x480@30 DEPTH_1_MM"):
            async with OpenNI2Camera(dummy(width=640, height=480), clock):
                pass
        with pytest.raises(CameraError, match="no OpenNI2 device at uri 'NoSuchCamera'"):
            async with OpenNI2Camera(OpenNI2Settings(uri="NoSuchCamera"), clock):
                pass
        with pytest.raises(CameraError, match="does not support depth-to-colour registration"):
            async with OpenNI2Camera(dummy(registration=True), clock):
                pass
        async with OpenNI2Camera(dummy(), clock) as camera:
            frame = await within(clock, camera.depth.get(), 2.0)
        return frame

    assert asyncio.run(main()).depth_mm.shape == (240, 320)
    with pytest.raises(CameraError, match="has no libOpenNI2.so"):
        find_runtime("/nonexistent/openni2")


def test_run_raises_camera_lost_when_depth_frames_stop():
    async def main():
        clock = FreezesInTheGrabber(after=10)
        async with OpenNI2Camera(dummy(colour=False, stale_timeout_s=0.3), clock) as camera:
            try:
                watch = asyncio.create_task(camera.run(), name="xtion-run")
                while not clock.frozen.is_set():
                    await clock.sleep(0.02)
                frozen_s = clock.monotonic_s()
                assert not watch.done()
                with pytest.raises(CameraLost, match="no depth frame for"):
                    await within(clock, watch, 3.0)
                return clock.monotonic_s() - frozen_s, camera.stats()
            finally:
                clock.thaw.set()

    waited_s, stats = asyncio.run(main())
    assert 0.2 <= waited_s <= 2.0, waited_s
    assert stats.depth_frames == 10


def test_an_error_in_the_grabber_thread_is_raised_by_run():
    async def main():
        clock = BreaksInTheGrabber(after=5)
        async with OpenNI2Camera(dummy(colour=False), clock) as camera:
            with pytest.raises(CameraLost, match="the grabber's clock broke") as lost:
                await within(clock, camera.run(), 3.0)
            assert isinstance(lost.value.__cause__, RuntimeError)
            return camera.stats()

    assert asyncio.run(main()).depth_frames == 5
