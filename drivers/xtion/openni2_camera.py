"""The Asus Xtion through OpenNI2 (PyPI `openni` over Debian's libopenni2-0): the real DepthSource.

Threads, and why. OpenNI2 tells of a new frame only by blocking in C: `wait_for_any_stream`, or a
callback on the driver's own thread (`read_frame` without a wait blocks forever). A callback would
run Python on a thread we do not own, where an exception is printed and lost and a callback left
registered at stream destruction crashes the process; so a grabber thread of ours waits instead.
The ctypes call releases the GIL, so the wait costs the event loop nothing; its timeout is short
only so that the thread notices a stop request (nothing else can wake an OpenNI2 wait). The
grabber copies each frame once out of the driver's buffer (the driver reuses it after release),
releases the frame at once (the driver's pool is small), and hands the copy to the loop through
the newest-wins slots; whatever ends the grabber is kept and raised by `run()` as CameraLost.
Opening and closing block for up to seconds (USB scan, firmware commands), so they run off the
loop too, and the 500 Hz path keeps its latency.

Those threads never exit. OpenNI2 (Debian's build, patched to spare thread-local storage) keeps
an error buffer for every thread that ever called it, and a thread calling it for the first time
probes all of those with pthread_kill(thread, 0): a probe of a thread that has exited can read
freed memory. Seen here as a segfault inside `initialize` on a fresh `asyncio.to_thread` worker,
once an earlier event loop's workers had ended. So OpenNI2 is called only from threads that live
as long as the process: one control thread for every open and close (also for what is still open
at interpreter exit), and grabber threads reused from session to session.

OpenNI2 is process-global: `initialize`/`unload` bracket every handle of every device, so they
are counted under one lock (two cameras, or a reopen after a failed open, share one runtime).

The close order is built around crashes seen with Debian's libopenni2-0 (2.2.0.33) and the binding:
- `unload` (also the binding's atexit hook) unmaps the driver libraries; a driver thread still
  running then executes unmapped code. Every open is therefore undone in `finally`, and cameras
  still open at interpreter exit are closed before the binding's hook runs.
- The Dummy driver's stream `stop()` only clears a flag its thread rereads every 33 ms, and the
  thread sets that flag itself once it starts: stopped before its first frame, it runs forever;
  destroyed within a frame of the stop, it reads freed memory. So a started stream is stopped only
  after a frame has proved its thread running, and destroyed a grace period after the stop.
- The library looks for its drivers next to the path it was loaded from, again at every
  `initialize`. Debian ships only `libOpenNI2.so.0` (the binding wants `libOpenNI2.so`), so a
  private directory of symlinks is handed to `initialize`; the library is first loaded by its real
  path, so the dynamic loader reuses that mapping (same file) and the drivers are found in the
  system directory, and the private directory can go as soon as `initialize` returns.
"""

from __future__ import annotations

import asyncio
import atexit
import concurrent.futures
import ctypes
import glob
import logging
import math
import os
import queue
import sysconfig
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np

from drivers.timing import Clock
from drivers.xtion.frames import ColourFrame, DepthFrame, read_only
from drivers.xtion.latest import LatestSlot
from drivers.xtion.source import CameraError, CameraLost, CameraStats

log = logging.getLogger(__name__)

T = TypeVar("T")

MODES: dict[tuple[int, int], tuple[int, ...]] = {(320, 240): (30, 60), (640, 480): (30,)}
"""The Xtion's depth modes: (width, height) -> frame rates."""

_WAIT_S = 0.1
"""The grabber's wait: how soon it notices a stop request."""
_WATCH_PERIOD_S = 0.1
_GRABBER_STOP_TIMEOUT_S = 2.0
_EXIT_CLOSE_TIMEOUT_S = 5.0
_FIRST_FRAME_WAIT_S = 1.0
_STOP_GRACE_S = 0.1
"""Between a stream's stop and its destruction: a Dummy frame period (33 ms) and its work, with margin."""

# OniCTypes.h: the ABI's values, so that the frame checks need no binding loaded.
_ONI_NOT_IMPLEMENTED = 2
_ONI_NOT_SUPPORTED = 3
_ONI_NO_DEVICE = 6
_PIXEL_DEPTH_1_MM = 100
_PIXEL_RGB888 = 200
_PIXEL_NAMES = {_PIXEL_DEPTH_1_MM: "DEPTH_1_MM", _PIXEL_RGB888: "RGB888"}

_INSTALL_HINT = ("install Debian's libopenni2-0 (apt-get install libopenni2-0), or set openni2_dir to a "
                 "directory holding libOpenNI2.so and OpenNI2/Drivers/")


@dataclass(frozen=True, slots=True)
class OpenNI2Settings:
    uri: str = ""
    """The OpenNI2 device URI; empty: the first device found. "Dummy" is OpenNI2's hardware-free test device."""
    width: int = 320
    """Depth (and colour) width: 320 (QVGA) or 640 (VGA). A frame of another size is rejected."""
    height: int = 240
    """Depth (and colour) height: 240 or 480."""
    fps: int = 30
    """Frames per second: 30, or 60 at 320x240."""
    colour: bool = True
    """Stream RGB888 colour at the same mode, for the operator's video."""
    registration: bool = False
    """Depth registered onto the colour camera's view by the device: 30 fps only, where the device supports it."""
    stale_timeout_s: float = 1.0
    """No depth frame for this long: `run()` raises CameraLost."""
    openni2_dir: str = ""
    """A directory holding libOpenNI2.so and OpenNI2/Drivers/; empty: Debian's libopenni2-0 under /usr/lib."""

    def __post_init__(self) -> None:
        rates = MODES.get((self.width, self.height))
        if rates is None:
            raise ValueError(f"{self.width}x{self.height} is not an Xtion depth mode (320x240 or 640x480)")
        if self.fps not in rates:
            raise ValueError(f"{self.fps} fps is not offered at {self.width}x{self.height} "
                             f"(offered: {', '.join(map(str, rates))})")
        if self.registration and self.fps != 30:
            raise ValueError("depth-to-colour registration works at 30 fps only")
        if not (math.isfinite(self.stale_timeout_s) and self.stale_timeout_s > 0):
            raise ValueError(f"stale_timeout_s must be positive, not {self.stale_timeout_s}")


# ---------------------------------------------------------------- the threads that call OpenNI2


class _Lane:
    """A daemon thread that lives as long as the process and runs the calls it is given, in order."""

    def __init__(self, name: str):
        self._jobs: queue.SimpleQueue[tuple[concurrent.futures.Future[Any], Callable[[], Any]]] = \
            queue.SimpleQueue()
        self.thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self.thread.start()

    def submit(self, function: Callable[[], T]) -> concurrent.futures.Future[T]:
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._jobs.put((future, function))
        return future

    def _serve(self) -> None:
        while True:
            future, function = self._jobs.get()
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = function()
            except BaseException as exc:  # the caller receives it through the future
                future.set_exception(exc)
            else:
                future.set_result(result)


_lanes_lock = threading.Lock()
_control_lane: _Lane | None = None
_idle_grabbers: list[_Lane] = []


def _control() -> _Lane:
    """The thread every open and close runs on."""
    global _control_lane
    with _lanes_lock:
        if _control_lane is None:
            _control_lane = _Lane("openni2-control")
        return _control_lane


def _take_grabber() -> _Lane:
    with _lanes_lock:
        return _idle_grabbers.pop() if _idle_grabbers else _Lane("xtion-grabber")


def _give_back_grabber(lane: _Lane) -> None:
    with _lanes_lock:
        _idle_grabbers.append(lane)


# ---------------------------------------------------------------- the runtime (process-global)


@dataclass(frozen=True, slots=True)
class OpenNI2Runtime:
    """Where OpenNI2's library and drivers are on this machine."""

    library: Path
    """libOpenNI2.so, or Debian's libOpenNI2.so.0."""
    drivers: Path
    """The driver directory next to it (OpenNI2/Drivers), where the library looks for its drivers."""


def find_runtime(openni2_dir: str = "") -> OpenNI2Runtime:
    """The configured directory, else the first system directory with OpenNI2; CameraError if none."""
    if openni2_dir:
        base = Path(openni2_dir)
        runtime = OpenNI2Runtime(base / "libOpenNI2.so", base / "OpenNI2" / "Drivers")
        if not runtime.library.is_file() or not runtime.drivers.is_dir():
            raise CameraError(f"openni2_dir {openni2_dir} has no libOpenNI2.so and OpenNI2/Drivers/ "
                              "(local: a wrong path in the configuration)")
        return runtime
    multiarch = sysconfig.get_config_var("MULTIARCH")
    places = [f"/usr/lib/{multiarch}"] if multiarch else []
    places += sorted(glob.glob("/usr/lib/*-linux-gnu*")) + ["/usr/lib", "/usr/local/lib"]
    for place in dict.fromkeys(places):
        drivers = Path(place) / "OpenNI2" / "Drivers"
        for name in ("libOpenNI2.so", "libOpenNI2.so.0"):
            if (Path(place) / name).is_file() and drivers.is_dir():
                return OpenNI2Runtime(Path(place) / name, drivers)
    raise CameraError(f"OpenNI2's runtime is not installed (local): {_INSTALL_HINT}")


_runtime_lock = threading.Lock()
_runtime_users = 0
_open_uris: set[bytes] = set()
_preloaded: list[ctypes.CDLL] = []
_open_cameras: set[OpenNI2Camera] = set()
_exit_hook_lock = threading.Lock()
_exit_hook_registered = False
_logged_once: set[str] = set()


def _bindings() -> Any:
    """The binding's openni2 module; CameraError if the package is missing."""
    global _exit_hook_registered
    try:
        from openni import openni2
    except ImportError as exc:
        raise CameraError("the OpenNI2 Python bindings are not installed (local): pip install 'openni>=2.3,<3'") \
            from exc
    with _exit_hook_lock:
        if not _exit_hook_registered:
            # After the import, so that it runs before the binding's own atexit unload (last in, first out).
            atexit.register(_close_all_at_exit)
            _exit_hook_registered = True
    return openni2


def _acquire_runtime(openni2_dir: str) -> None:
    global _runtime_users
    with _runtime_lock:
        if _runtime_users == 0:
            _initialize(openni2_dir)
        _runtime_users += 1


def _release_runtime() -> None:
    global _runtime_users
    with _runtime_lock:
        _runtime_users -= 1
        if _runtime_users == 0:
            _bindings().unload()


def _initialize(openni2_dir: str) -> None:
    openni2 = _bindings()
    if openni2.loaded_dll_directory:
        # The library stays loaded for the life of the process; the binding initializes it again in place.
        if openni2_dir and os.path.abspath(openni2_dir) != openni2.loaded_dll_directory:
            log.info("OpenNI2 is already loaded in this process; openni2_dir %s is not used", openni2_dir)
        _initialize_in(openni2, "", openni2_dir)
        return
    runtime = find_runtime(openni2_dir)
    if runtime.library.name == "libOpenNI2.so":
        _initialize_in(openni2, str(runtime.library.parent), str(runtime.drivers))
        return
    try:
        _preloaded.append(ctypes.CDLL(str(runtime.library)))
    except OSError as exc:
        raise CameraError(f"OpenNI2's library {runtime.library} does not load (local: {exc})") from None
    with tempfile.TemporaryDirectory(prefix="companiond-openni2-") as private:
        os.symlink(runtime.library, os.path.join(private, "libOpenNI2.so"))
        os.symlink(runtime.drivers.parent, os.path.join(private, "OpenNI2"))
        _initialize_in(openni2, private, str(runtime.drivers))


def _initialize_in(openni2: Any, directory: str, drivers: str) -> None:
    try:
        if directory:
            openni2.initialize(directory)
        else:
            openni2.initialize()
    except openni2.InitializationError as exc:
        raise CameraError(f"OpenNI2's library does not load (local: {_INSTALL_HINT}): {exc}") from None
    except openni2.OpenNIError as exc:
        raise CameraError(f"OpenNI2 did not initialise (local: its drivers in {drivers or 'its directory'}?): "
                          f"{_describe(exc)}") from None


def _close_all_at_exit() -> None:
    for camera in list(_open_cameras):
        try:
            _control().submit(camera._shutdown_blocking).result(_EXIT_CLOSE_TIMEOUT_S)
        except Exception as exc:  # exiting anyway: say so, and close the others
            log.error("OpenNI2 device %r did not close at exit: %s", camera.uri, _describe(exc))


def _log_once(key: str, message: str, *args: object) -> None:
    if key not in _logged_once:
        _logged_once.add(key)
        log.info(message, *args)


def _status(exc: BaseException) -> int | None:
    code = getattr(exc, "code", None)
    return None if code is None else int(code)


def _describe(exc: BaseException) -> str:
    """An OpenNIError as OpenNI2's own words and status; anything else as itself."""
    args: tuple[Any, ...] = exc.args
    if len(args) >= 2 and isinstance(args[1], bytes):
        return f"{args[1].decode(errors='replace')} ({args[0]!r})"
    return repr(exc)


# ---------------------------------------------------------------- frames at the edge


def _mode_text(width: int, height: int, fps: int, pixel_format: int) -> str:
    return f"{width}x{height}@{fps} {_PIXEL_NAMES.get(pixel_format, pixel_format)}"


def _is_mode(frame: Any, width: int, height: int, pixel_format: int, bytes_per_pixel: int) -> bool:
    # int() at once: a structure field of an enum type is a view into the frame, which the driver reuses.
    return bool(frame.data) and frame.width == width and frame.height == height \
        and frame.dataSize == width * height * bytes_per_pixel and frame.stride == width * bytes_per_pixel \
        and int(frame.videoMode.pixelFormat) == pixel_format


def depth_frame_from_oni(frame: Any, width: int, height: int, t_rx_s: float) -> DepthFrame | None:
    """An OpenNI2 frame as a DepthFrame, copied once out of the driver's buffer; None if not width x height
    DEPTH_1_MM, tightly packed."""
    if not _is_mode(frame, width, height, _PIXEL_DEPTH_1_MM, 2):
        return None
    pixels = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16).reshape(height, width).copy()
    return DepthFrame(read_only(pixels), int(frame.timestamp), t_rx_s, int(frame.frameIndex))


def colour_frame_from_oni(frame: Any, width: int, height: int, t_rx_s: float) -> ColourFrame | None:
    """An OpenNI2 frame as a ColourFrame, copied once; None if not width x height RGB888, tightly packed."""
    if not _is_mode(frame, width, height, _PIXEL_RGB888, 3):
        return None
    pixels = np.frombuffer(frame.get_buffer_as_uint8(), dtype=np.uint8).reshape(height, width, 3).copy()
    return ColourFrame(read_only(pixels), int(frame.timestamp), t_rx_s, int(frame.frameIndex))


# ---------------------------------------------------------------- the camera


class _Stream:
    """One OpenNI2 stream and what the close order needs to know of it."""

    __slots__ = ("name", "handle", "started", "frames")

    def __init__(self, name: str, handle: Any):
        self.name = name
        self.handle = handle
        self.started = False
        self.frames = 0
        """Frames read since the start, rejected ones too: one proves the driver's thread is running."""


class OpenNI2Camera:
    """`async with OpenNI2Camera(settings, clock) as camera:`, then `await camera.run()`; frames arrive in
    `depth` (and `colour`). Construct it in the event loop; it can be entered again after it closed."""

    def __init__(self, settings: OpenNI2Settings, clock: Clock):
        self.settings = settings
        self._clock = clock
        self.depth: LatestSlot[DepthFrame] = LatestSlot()
        self.colour: LatestSlot[ColourFrame] | None = LatestSlot() if settings.colour else None
        self._uri = settings.uri.encode()
        self._runtime_held = False
        self._claimed: bytes | None = None
        self._device: Any = None
        self._streams: list[_Stream] = []
        self._grabber: _Lane | None = None
        self._grabbing: concurrent.futures.Future[None] | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._last_index: int | None = None
        self._last_depth_rx_s = 0.0
        self._gaps = 0
        self._rejected = 0

    @property
    def uri(self) -> str:
        """The device's URI once open (the first device's, if none was configured)."""
        return self._uri.decode(errors="replace")

    async def __aenter__(self) -> OpenNI2Camera:
        if self._device is not None or self._grabbing is not None:
            raise RuntimeError("this OpenNI2Camera is already open")
        self._uri = self.settings.uri.encode()  # resolved again: a replugged Xtion has a new bus address
        self._stop.clear()
        self._error = None
        self._last_index = None
        opening = asyncio.wrap_future(_control().submit(self._open_blocking))
        try:
            await asyncio.shield(opening)
        except asyncio.CancelledError:
            # The open goes on in its thread whatever we do: wait it out and undo it, or its streams outlive us.
            await asyncio.shield(asyncio.ensure_future(self._undo_open(opening)))
            raise
        return self

    async def _undo_open(self, opening: asyncio.Future[None]) -> None:
        await asyncio.wait([opening])
        if opening.exception() is None:
            await asyncio.wrap_future(_control().submit(self._shutdown_blocking))

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        traceback: TracebackType | None) -> None:
        closing = asyncio.wrap_future(_control().submit(self._shutdown_blocking))
        try:
            await asyncio.shield(closing)
        except asyncio.CancelledError:
            await asyncio.wait([closing])
            raise

    async def run(self) -> None:
        """Watch the grabber; raises CameraLost when it dies or depth frames stop (never returns otherwise)."""
        grabbing = self._grabbing
        if grabbing is None:
            raise RuntimeError("enter the camera first")
        timeout_s = self.settings.stale_timeout_s
        while True:
            await self._clock.sleep(_WATCH_PERIOD_S)
            if self._error is not None:
                raise CameraLost(f"OpenNI2 device {self.uri!r} failed while streaming "
                                 f"(remote: unplugged or reset?): {_describe(self._error)}") from self._error
            if grabbing.done():
                raise CameraLost(f"the OpenNI2 grabber of {self.uri!r} ended")
            age_s = self._clock.monotonic_s() - self._last_depth_rx_s
            if age_s >= timeout_s:
                raise CameraLost(f"no depth frame for {age_s:.2f} s from OpenNI2 device {self.uri!r} "
                                 f"(stale after {timeout_s:g} s)")

    def stats(self) -> CameraStats:
        return CameraStats(self.depth.received, self.depth.dropped, self._gaps,
                           0 if self.colour is None else self.colour.received, self._rejected)

    # ------------------------------------------------ opening, on the control thread

    def _open_blocking(self) -> None:
        openni2 = _bindings()
        _acquire_runtime(self.settings.openni2_dir)
        self._runtime_held = True
        try:
            self._open_device(openni2)
            self._configure(openni2)
            for stream in self._streams:
                self._call(f"start the {stream.name} stream", stream.handle.start)
                stream.started = True
            self._last_depth_rx_s = self._clock.monotonic_s()
            self._grabber = _take_grabber()
            self._grabbing = self._grabber.submit(self._grab)
            _open_cameras.add(self)
            log.info("OpenNI2 device %r streaming depth %s%s", self.uri, self._wanted_text(_PIXEL_DEPTH_1_MM),
                     " and colour" if self.colour is not None else "")
        except BaseException:
            self._shutdown_blocking()
            raise

    def _open_device(self, openni2: Any) -> None:
        if not self._uri:
            uris = self._call("list the devices", openni2.Device.enumerate_uris)
            if not uris:
                raise CameraError("no OpenNI2 device found (remote: is the Xtion plugged in and powered, and may "
                                  "this user open it?)")
            self._uri = bytes(uris[0])
        with _runtime_lock:
            if self._uri in _open_uris:
                raise CameraError(f"OpenNI2 device {self.uri!r} is already open in this process (local: two cameras "
                                  "configured on one device)")
            _open_uris.add(self._uri)
            self._claimed = self._uri
        try:
            self._device = openni2.Device(self._uri)
        except openni2.OpenNIError as exc:
            if _status(exc) == _ONI_NO_DEVICE:
                raise CameraError(f"no OpenNI2 device at uri {self.uri!r} (remote: not connected, or a wrong uri): "
                                  f"{_describe(exc)}") from None
            raise CameraError(f"OpenNI2 device {self.uri!r} did not open (remote, or this user may not open it): "
                              f"{_describe(exc)}") from None

    def _configure(self, openni2: Any) -> None:
        s = self.settings
        device = self._device
        to_colour = openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
        registrable = self._call("ask about registration", device.is_image_registration_mode_supported, to_colour)
        if s.registration and not registrable:
            raise CameraError(f"OpenNI2 device {self.uri!r} does not support depth-to-colour registration "
                              "(local: set registration = false for this device)")
        sensors = [("depth", openni2.SENSOR_DEPTH, openni2.PIXEL_FORMAT_DEPTH_1_MM)]
        if self.colour is not None:
            sensors.append(("colour", openni2.SENSOR_COLOR, openni2.PIXEL_FORMAT_RGB888))
        for name, sensor, pixel_format in sensors:
            if not self._call(f"look for a {name} sensor", device.has_sensor, sensor):
                raise CameraError(f"OpenNI2 device {self.uri!r} has no {name} sensor"
                                  + (" (local: set colour = false for this device)" if name == "colour" else ""))
            stream = _Stream(name, self._call(f"create the {name} stream", device.create_stream, sensor))
            self._streams.append(stream)
            self._set_mode(openni2, stream, sensor, pixel_format)
            self._mirroring_off(openni2, stream)
        if registrable:
            mode = to_colour if s.registration else openni2.IMAGE_REGISTRATION_OFF
            self._call("set registration", device.set_image_registration_mode, mode)

    def _wanted_text(self, pixel_format: int) -> str:
        return _mode_text(self.settings.width, self.settings.height, self.settings.fps, pixel_format)

    def _set_mode(self, openni2: Any, stream: _Stream, sensor: Any, pixel_format: Any) -> None:
        s = self.settings
        wanted = (s.width, s.height, s.fps, int(pixel_format))
        info = self._call(f"read the {stream.name} modes", self._device.get_sensor_info, sensor)
        offered = ", ".join(sorted({_mode_text(*_mode_tuple(m)) for m in info.videoModes})) if info else "none listed"
        try:
            stream.handle.set_video_mode(openni2.VideoMode(resolutionX=s.width, resolutionY=s.height, fps=s.fps,
                                                           pixelFormat=pixel_format))
        except openni2.OpenNIError as exc:
            if _status(exc) not in (_ONI_NOT_IMPLEMENTED, _ONI_NOT_SUPPORTED):
                raise CameraError(f"OpenNI2 device {self.uri!r} refused {stream.name} mode {_mode_text(*wanted)} "
                                  f"(local: a mode it does not offer; it offers {offered}): {_describe(exc)}") from None
            # The driver cannot change its mode (OpenNI2's Dummy): the one it has will do if it is the one configured.
        actual = _mode_tuple(self._call(f"read the {stream.name} mode", stream.handle.get_video_mode))
        if actual != wanted:
            raise CameraError(f"OpenNI2 device {self.uri!r} streams {stream.name} at {_mode_text(*actual)}, not the "
                              f"configured {_mode_text(*wanted)} (local: a mode it does not offer; it offers "
                              f"{offered})")

    def _mirroring_off(self, openni2: Any, stream: _Stream) -> None:
        try:
            stream.handle.set_mirroring_enabled(False)
        except openni2.OpenNIError as exc:
            if _status(exc) not in (_ONI_NOT_IMPLEMENTED, _ONI_NOT_SUPPORTED):
                raise CameraError(f"OpenNI2 device {self.uri!r}: mirroring off failed on the {stream.name} stream: "
                                  f"{_describe(exc)}") from None
            _log_once(f"mirroring {self.uri}", "OpenNI2 device %r has no mirroring setting (%s); its images are taken "
                      "as they come", self.uri, _describe(exc))

    def _call(self, what: str, function: Callable[..., Any], *args: Any) -> Any:
        openni2 = _bindings()
        try:
            return function(*args)
        except openni2.OpenNIError as exc:
            raise CameraError(f"OpenNI2 device {self.uri!r}: could not {what}: {_describe(exc)}") from None

    # ------------------------------------------------ the grabber thread

    def _grab(self) -> None:
        openni2 = _bindings()
        handles = [stream.handle for stream in self._streams]
        try:
            while not self._stop.is_set():
                ready = openni2.wait_for_any_stream(handles, _WAIT_S)
                if ready is None:
                    continue
                t_rx_s = self._clock.monotonic_s()
                stream = self._streams[handles.index(ready)]
                frame = ready.read_frame()
                try:
                    stream.frames += 1
                    self._take(stream, frame, t_rx_s)
                finally:
                    frame.close()
        except Exception as exc:  # kept for run(), which raises it in the loop
            self._error = exc

    def _take(self, stream: _Stream, frame: Any, t_rx_s: float) -> None:
        s = self.settings
        if stream.name == "depth":
            depth = depth_frame_from_oni(frame, s.width, s.height, t_rx_s)
            if depth is None:
                self._rejected += 1
                return
            if self._last_index is not None and depth.index > self._last_index + 1:
                self._gaps += depth.index - self._last_index - 1
            self._last_index = depth.index
            self._last_depth_rx_s = t_rx_s
            self.depth.put_threadsafe(depth)
        elif self.colour is not None:
            colour = colour_frame_from_oni(frame, s.width, s.height, t_rx_s)
            if colour is None:
                self._rejected += 1
                return
            self.colour.put_threadsafe(colour)

    # ------------------------------------------------ closing, on the control thread

    def _shutdown_blocking(self) -> None:
        """Undo whatever the open did, in the order the drivers need; every step is attempted."""
        self._stop.set()
        try:
            if self._grabbing is not None and self._grabber is not None:
                done, _ = concurrent.futures.wait([self._grabbing], _GRABBER_STOP_TIMEOUT_S)
                if done:
                    _give_back_grabber(self._grabber)
                else:  # left to itself, never reused
                    log.error("the OpenNI2 grabber of %r did not stop within %g s; closing the device under it",
                              self.uri, _GRABBER_STOP_TIMEOUT_S)
        finally:
            try:
                self._close_streams()
            finally:
                self._grabber = None
                self._grabbing = None
                _open_cameras.discard(self)
                with _runtime_lock:
                    if self._claimed is not None:
                        _open_uris.discard(self._claimed)
                        self._claimed = None
                if self._runtime_held:
                    self._runtime_held = False
                    _release_runtime()

    def _close_streams(self) -> None:
        started = [stream for stream in self._streams if stream.started]
        for stream in started:
            if stream.frames == 0:
                _attempt(f"wait for a first {stream.name} frame", self._first_frame, stream)
        for stream in started:
            _attempt(f"stop the {stream.name} stream", stream.handle.stop)
        if started:
            # Real time, not the daemon's clock: the drivers' threads run on it, and a fake clock would not wait.
            time.sleep(_STOP_GRACE_S)
        for stream in reversed(self._streams):
            _attempt(f"destroy the {stream.name} stream", stream.handle.close)
        self._streams = []
        if self._device is not None:
            _attempt("close the device", self._device.close)
            self._device = None

    def _first_frame(self, stream: _Stream) -> None:
        openni2 = _bindings()
        for _ in range(round(_FIRST_FRAME_WAIT_S / _WAIT_S)):
            if openni2.wait_for_any_stream([stream.handle], _WAIT_S) is not None:
                stream.handle.read_frame().close()
                stream.frames += 1
                return
        log.warning("OpenNI2 %s stream of %r sent no frame within %g s of its start; stopping it anyway",
                    stream.name, self.uri, _FIRST_FRAME_WAIT_S)


def _mode_tuple(mode: Any) -> tuple[int, int, int, int]:
    return int(mode.resolutionX), int(mode.resolutionY), int(mode.fps), int(mode.pixelFormat)


def _attempt(what: str, function: Callable[..., Any], *args: Any) -> None:
    try:
        function(*args)
    except Exception as exc:  # closing goes on: the next steps matter more than this one's error
        log.warning("OpenNI2: could not %s while closing: %s", what, _describe(exc))
