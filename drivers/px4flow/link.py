"""asyncio transport of the PX4Flow: serial bytes -> Px4FlowDecoder -> listeners and `latest`.

A restartable device: `run()` raises Px4FlowLost when the port closes or the stream falls silent,
and the daemon's supervisor reopens it with backoff. USB CDC-ACM (/dev/ttyACM*) or a UART at
115200 baud; the baud rate is ignored on USB.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

from drivers.px4flow.codec import FlowSample, Px4FlowDecoder
from drivers.serial_port import SerialPortError, open_serial
from drivers.timing import Clock, within


class Px4FlowError(Exception):
    """Base of the PX4Flow link's errors."""


class Px4FlowPortError(Px4FlowError):
    """The port could not be opened (local)."""


class Px4FlowLost(Px4FlowError):
    """The port closed or no flow message arrived for the stale timeout (remote: unplugged, reset)."""


@dataclass(frozen=True, slots=True)
class Px4FlowLinkSettings:
    port: str
    baud: int = 115200
    expected_rate_hz: float = 50.0
    stale_timeout_s: float = 1.0
    mount_yaw_deg: int = 0
    sensor_compensates: bool = False
    rad_timeout_s: float = 0.5


class Px4FlowLink:
    """`async with Px4FlowLink(...) as link`; listeners get every FlowSample in the event loop."""

    def __init__(self, settings: Px4FlowLinkSettings, clock: Clock):
        self.settings = settings
        self._clock = clock
        self._now_s = clock.monotonic_s
        self._decoder = Px4FlowDecoder(settings.mount_yaw_deg, settings.sensor_compensates, settings.rad_timeout_s)
        self._listeners: list[Callable[[FlowSample], None]] = []
        self._transport: asyncio.Transport | None = None
        self._lost: asyncio.Future[None] | None = None
        self._opened_at_s = 0.0
        self.latest: FlowSample | None = None
        self.samples = 0
        self.gaps = 0
        self._last_t_sensor_us: int | None = None

    async def __aenter__(self) -> Px4FlowLink:
        self._lost = asyncio.get_running_loop().create_future()
        self._opened_at_s = self._now_s()
        try:
            self._transport = await open_serial(self.settings.port, self.settings.baud, self._on_data,
                                                self._on_lost, "PX4Flow")
        except SerialPortError as exc:
            raise Px4FlowPortError(str(exc)) from exc
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        if self._transport is not None and not self._transport.is_closing():
            self._transport.close()

    def add_listener(self, listener: Callable[[FlowSample], None]) -> None:
        self._listeners.append(listener)

    def _on_lost(self, exc: Exception | None) -> None:
        self._fail(Px4FlowLost(f"PX4Flow port closed: {exc or 'end of stream'}"))

    def _fail(self, error: Px4FlowError) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_exception(error)
            self._lost.exception()

    def _on_data(self, data: bytes) -> None:
        try:
            self._dispatch(data)
        except Exception as exc:  # noqa: BLE001 - a listener's bug must surface, not vanish in the loop
            self._fail(Px4FlowError(f"flow listener failed: {type(exc).__name__}: {exc}"))
            if self._transport is not None:
                self._transport.close()

    def _dispatch(self, data: bytes) -> None:
        for sample in self._decoder.receive_data(data, self._now_s()):
            self.samples += 1
            last = self._last_t_sensor_us
            if last is not None and sample.t_sensor_us - last > 1.5e6 / self.settings.expected_rate_hz:
                self.gaps += 1
            self._last_t_sensor_us = sample.t_sensor_us
            self.latest = sample
            for listener in self._listeners:
                listener(sample)

    async def run(self) -> None:
        """Watch the stream; raises Px4FlowLost on close or silence. Never returns."""
        assert self._lost is not None
        timeout = self.settings.stale_timeout_s
        while True:
            try:
                await within(self._clock, self._lost, timeout / 2.0)
            except TimeoutError:
                pass
            last_rx = self.latest.t_rx_s if self.latest is not None else self._opened_at_s
            silence = self._now_s() - last_rx
            if silence > timeout:
                raise Px4FlowLost(f"no flow message for {silence:.2f} s on {self.settings.port!r}")

    def stats(self) -> dict[str, int]:
        return {**self._decoder.stats_dict(), "samples": self.samples, "gaps": self.gaps}
