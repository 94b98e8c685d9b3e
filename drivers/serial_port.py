"""The one place that opens a serial port: pyserial-asyncio, callbacks into the caller.

Ports are opened exclusively (flock, LOCK_EX | LOCK_NB, taken before the port's settings are
touched): a second process that opens the same device fails at once with SerialPortBusy instead of
reading half of the first one's bytes and writing between its frames.
"""

from __future__ import annotations

import asyncio
import errno
from collections.abc import Callable

import serial
import serial_asyncio


class SerialPortError(Exception):
    """The port could not be opened (local: wrong path, permissions, device unplugged)."""


class SerialPortBusy(SerialPortError):
    """Another process holds the port open (its exclusive lock)."""


class _Protocol(asyncio.Protocol):
    def __init__(self, on_data: Callable[[bytes], None], on_lost: Callable[[Exception | None], None]):
        self._on_data = on_data
        self._on_lost = on_lost

    def data_received(self, data: bytes) -> None:
        self._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost(exc)


async def open_serial(port: str, baud: int, on_data: Callable[[bytes], None],
                      on_lost: Callable[[Exception | None], None], what: str) -> asyncio.Transport:
    """Open `port` exclusively; `on_data` gets every read, `on_lost` the end.

    SerialPortBusy when another process holds it, SerialPortError otherwise; both name `what` and the port.
    """
    loop = asyncio.get_running_loop()
    try:
        transport, _ = await serial_asyncio.create_serial_connection(
            loop, lambda: _Protocol(on_data, on_lost), port, baudrate=baud, exclusive=True)
    except serial.SerialException as exc:
        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
            raise SerialPortBusy(f"{what} port {port!r} is in use by another process (it holds the port's "
                                 "exclusive lock)") from exc
        raise SerialPortError(f"cannot open {what} port {port!r}: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise SerialPortError(f"cannot open {what} port {port!r}: {exc}") from exc
    return transport
