"""A pseudo-terminal standing in for a serial port, and the loop that serves an emulated device on it.

The emulator keeps both ends open, so the daemon can open, close and reopen the slave side (the
path it is given) like a real /dev/ttyUSB0. Writes never block: when the daemon does not read and
the pty's buffer is full, bytes are dropped and counted, as a UART overruns.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import time
import tty
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Protocol


class PtyPort:
    """Both ends of a raw pty, and optionally a symlink to the slave's path."""

    def __init__(self, link_path: str | os.PathLike[str] | None = None):
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self.master_fd)
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self._slave_fd)
        self.link_path = Path(link_path) if link_path is not None else None
        self.bytes_dropped = 0
        if self.link_path is not None:
            self.link_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.link_path.with_name(self.link_path.name + f".{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link_path)

    def write(self, data: bytes) -> None:
        if not data:
            return
        try:
            written = os.write(self.master_fd, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                raise
            written = 0
        self.bytes_dropped += len(data) - written

    def read(self) -> bytes:
        try:
            return os.read(self.master_fd, 4096)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return b""
            raise

    def close(self) -> None:
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                if self.link_path.is_symlink() and os.readlink(self.link_path) == self.path:
                    self.link_path.unlink()
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyPort:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Device(Protocol):
    """What `serve` drives: bytes in -> reply bytes, and frames due by a time."""

    def receive_data(self, data: bytes, t_s: float) -> bytes: ...

    def tick(self, t_s: float) -> bytes: ...


async def serve(device: Device, port: PtyPort, stop: asyncio.Event, period_s: float,
                now_s: Callable[[], float] = time.monotonic, t0: float | None = None) -> None:
    """Run `device` on `port` until `stop` is set; `tick` every `period_s` of emulator time.

    Devices served with the same `t0` share one emulator time line (one motion source).
    """
    loop = asyncio.get_running_loop()
    t0 = now_s() if t0 is None else t0

    def on_readable() -> None:
        data = port.read()
        if data:
            port.write(device.receive_data(data, now_s() - t0))

    loop.add_reader(port.master_fd, on_readable)
    try:
        async for t in ticks(stop, period_s, now_s, t0):
            port.write(device.tick(t))
    finally:
        loop.remove_reader(port.master_fd)


async def ticks(stop: asyncio.Event, period_s: float, now_s: Callable[[], float], t0: float) -> AsyncIterator[float]:
    """The emulator's time (now_s() - t0) every period_s until `stop`; a late tick is not caught up on
    (the next one is a period after it), as a device's own schedule slips rather than bursts."""
    next_tick = 0.0
    while not stop.is_set():
        t = now_s() - t0
        yield t
        next_tick = max(next_tick + period_s, t)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), max(0.0, next_tick - (now_s() - t0)))
