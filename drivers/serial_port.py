"""The one place that opens a serial port: pyserial-asyncio, callbacks into the caller."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import serial
import serial_asyncio


class SerialPortError(Exception):
    """The port could not be opened (local: wrong path, permissions, device unplugged)."""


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
    """Open `port`; `on_data` gets every read, `on_lost` the end. SerialPortError names `what` and the port."""
    loop = asyncio.get_running_loop()
    try:
        transport, _ = await serial_asyncio.create_serial_connection(
            loop, lambda: _Protocol(on_data, on_lost), port, baudrate=baud)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise SerialPortError(f"cannot open {what} port {port!r}: {exc}") from exc
    return transport
