"""asyncio transport of the flight-controller protocol over pyserial-asyncio.

Thin by design: bytes from the port go into `CompanionProtocol`, events come out and are dispatched.
IMU samples are offered three ways: `latest_imu`, synchronous listeners (called in the event loop as
the frame completes: the estimator's lowest-latency path) and bounded subscriptions (oldest dropped,
drops counted). Attitude commands are latest-value: when the port cannot keep up they are dropped and
counted, never queued. Requests (arm, parameters) wait for their answer with timeout and retry.
"""

from __future__ import annotations

import asyncio
import collections
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass

from drivers.fc.messages import (
    Ack,
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    CompanionMessage,
    Hello,
    HelloAck,
    ImuSample,
    ParamGet,
    ParamSet,
    ParamValue,
    Status,
)
from drivers.fc.protocol import NEED_DATA, CompanionProtocol, ConnectionState, LocalProtocolError
from drivers.serial_port import SerialPortBusy, SerialPortError, open_serial
from drivers.timing import Clock, within

log = logging.getLogger(__name__)


class FcLinkError(Exception):
    """Base of the link's errors; each subclass says whose fault it is."""


class FcPortError(FcLinkError):
    """The port could not be opened (local: wrong path, permissions, device unplugged)."""


class FcPortBusy(FcPortError):
    """Another process holds the port (local: a second instance, a terminal program)."""


class FcLinkLost(FcLinkError):
    """The port closed or the IMU stream stopped (remote: FC reset, cable, power)."""


class FcHandshakeError(FcLinkError):
    """No HelloAck, or the FC speaks another protocol version (remote)."""


class FcRequestTimeout(FcLinkError):
    """A request got no answer after every retry (remote or link)."""


class FcListenerError(FcLinkError):
    """A listener (the estimator) raised on a sample: a local bug, fatal for the link."""


class FcRequestRejected(FcLinkError):
    """The FC answered a request with an error result (remote refused)."""

    def __init__(self, what: str, result: AckResult):
        super().__init__(f"{what}: flight controller answered {result.name}")
        self.result = result


@dataclass(frozen=True, slots=True)
class FcLinkSettings:
    """What the link needs to know; built from the daemon's config."""

    port: str
    baud: int = 921600
    imu_rate_hz: float = 500.0
    handshake_timeout_s: float = 2.0
    request_timeout_s: float = 0.1
    request_retries: int = 3
    imu_timeout_s: float = 0.1
    max_write_buffer_bytes: int = 2048
    max_buffered_rx_bytes: int = 4096


@dataclass
class TxStats:
    """Counters of what the companion sent."""

    frames_sent: int = 0
    attitude_sent: int = 0
    attitude_dropped: int = 0
    """Attitude commands not written because the port's write buffer was over its cap."""
    requests: int = 0
    request_retries: int = 0
    request_timeouts: int = 0


@dataclass
class ImuStreamStats:
    """Timing of the IMU stream, from the FC's own clock."""

    samples: int = 0
    gaps: int = 0
    """Inter-sample FC-time intervals longer than 1.5 nominal periods."""
    max_gap_ms: float = 0.0
    rate_hz: float = 0.0
    """Samples per second of local time over the last completed window."""
    subscriber_drops: int = 0


class ImuSubscription:
    """A bounded queue of IMU samples; when full, the oldest sample is dropped and counted."""

    def __init__(self, maxlen: int, stats: ImuStreamStats, unsubscribe: Callable[[ImuSubscription], None]):
        self._queue: collections.deque[ImuSample] = collections.deque(maxlen=maxlen)
        self._stats = stats
        self._ready = asyncio.Event()
        self._unsubscribe: Callable[[ImuSubscription], None] | None = unsubscribe
        self._closed_error: BaseException | None = None
        self.dropped = 0

    def _push(self, sample: ImuSample) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
            self._stats.subscriber_drops += 1
        self._queue.append(sample)
        self._ready.set()

    def _close(self, error: BaseException) -> None:
        self._closed_error = error
        self._ready.set()

    def close(self) -> None:
        """Stop receiving samples (idempotent)."""
        if self._unsubscribe is not None:
            self._unsubscribe(self)
            self._unsubscribe = None

    def __aiter__(self) -> ImuSubscription:
        return self

    async def __anext__(self) -> ImuSample:
        while not self._queue:
            if self._closed_error is not None:
                raise StopAsyncIteration
            self._ready.clear()
            await self._ready.wait()
        return self._queue.popleft()


class FcLink:
    """The companion's link to the flight controller. Use as `async with FcLink(...) as link`."""

    def __init__(self, settings: FcLinkSettings, clock: Clock):
        self.settings = settings
        self._clock = clock
        self._now_s = clock.monotonic_s
        self._protocol = CompanionProtocol(max_buffered_bytes=settings.max_buffered_rx_bytes)
        self._transport: asyncio.Transport | None = None
        self._lost: asyncio.Future[None] | None = None
        self._pending: dict[int, asyncio.Future[Ack | ParamValue]] = {}
        self._hello_waiter: asyncio.Future[HelloAck] | None = None
        self._listeners: list[Callable[[ImuSample], None]] = []
        self._status_listeners: list[Callable[[Status], None]] = []
        self._status_waiters: list[tuple[Callable[[Status], bool], asyncio.Future[Status]]] = []
        self._subscriptions: list[ImuSubscription] = []
        self.latest_imu: ImuSample | None = None
        self.latest_status: Status | None = None
        self.tx = TxStats()
        self.imu = ImuStreamStats()
        self._last_imu_t_fc_us: int | None = None
        self._gap_threshold_us = 1.5e6 / settings.imu_rate_hz
        self._rate_window_start: tuple[float, int] | None = None
        self._opened_at_s = 0.0

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> FcLink:
        loop = asyncio.get_running_loop()
        self._lost = loop.create_future()
        self._opened_at_s = self._now_s()
        try:
            self._transport = await open_serial(self.settings.port, self.settings.baud, self._on_data,
                                                self._on_connection_lost, "flight-controller")
        except SerialPortBusy as exc:
            raise FcPortBusy(str(exc)) from exc
        except SerialPortError as exc:
            raise FcPortError(str(exc)) from exc
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        if self._transport is not None and not self._transport.is_closing():
            self._transport.close()

    @property
    def is_open(self) -> bool:
        return self._transport is not None and not self._transport.is_closing()

    @property
    def connected(self) -> bool:
        return self._protocol.state is ConnectionState.CONNECTED

    @property
    def peer(self) -> HelloAck | None:
        return self._protocol.peer

    # ------------------------------------------------------------------ transport callbacks

    def _on_connection_lost(self, exc: Exception | None) -> None:
        self._fail(FcLinkLost(f"flight-controller port closed: {exc or 'end of stream'}"))

    def _fail(self, error: FcLinkError) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_exception(error)
            self._lost.exception()  # mark retrieved: run() may not be awaiting yet
        for future in self._pending.values():
            if not future.done():
                future.set_exception(error)
        for _, waiter in self._status_waiters:
            if not waiter.done():
                waiter.set_exception(error)
        for subscription in self._subscriptions:
            subscription._close(error)  # noqa: SLF001

    def _on_data(self, data: bytes) -> None:
        try:
            self._dispatch(data)
        except Exception as exc:  # noqa: BLE001 - a listener's bug must fail the link, not vanish in the loop
            self._fail(FcListenerError(f"IMU/status listener failed: {type(exc).__name__}: {exc}"))
            self.close()

    def _dispatch(self, data: bytes) -> None:
        protocol = self._protocol
        protocol.receive_data(data, self._now_s())
        while (event := protocol.next_event()) is not NEED_DATA:
            if type(event) is ImuSample:
                self._on_imu(event)
            elif type(event) is Status:
                self.latest_status = event
                for listener in self._status_listeners:
                    listener(event)
                if self._status_waiters:
                    self._wake_status_waiters(event)
            elif type(event) is Ack or type(event) is ParamValue:
                future = self._pending.get(event.request_seq)
                if future is not None and not future.done():
                    future.set_result(event)
            elif type(event) is HelloAck:
                if self._hello_waiter is not None and not self._hello_waiter.done():
                    self._hello_waiter.set_result(event)

    def _on_imu(self, sample: ImuSample) -> None:
        stats = self.imu
        stats.samples += 1
        last = self._last_imu_t_fc_us
        if last is not None:
            step_us = sample.t_fc_us - last
            if step_us > self._gap_threshold_us:
                stats.gaps += 1
                stats.max_gap_ms = max(stats.max_gap_ms, step_us / 1000.0)
        self._last_imu_t_fc_us = sample.t_fc_us
        self.latest_imu = sample
        for listener in self._listeners:
            listener(sample)
        for subscription in self._subscriptions:
            subscription._push(sample)  # noqa: SLF001

    # ------------------------------------------------------------------ IMU consumers

    def add_imu_listener(self, listener: Callable[[ImuSample], None]) -> None:
        """Call `listener(sample)` in the event loop for every IMU sample, as it is decoded."""
        self._listeners.append(listener)

    def add_status_listener(self, listener: Callable[[Status], None]) -> None:
        """Call `listener(status)` for every status frame (about 10 Hz)."""
        self._status_listeners.append(listener)

    def _wake_status_waiters(self, status: Status) -> None:
        for predicate, waiter in list(self._status_waiters):
            if not waiter.done() and predicate(status):
                waiter.set_result(status)

    async def wait_for_status(self, predicate: Callable[[Status], bool], timeout_s: float) -> Status:
        """The first status frame from now on for which `predicate` holds; TimeoutError after `timeout_s`."""
        waiter: asyncio.Future[Status] = asyncio.get_running_loop().create_future()
        entry = (predicate, waiter)
        self._status_waiters.append(entry)
        try:
            return await within(self._clock, waiter, timeout_s)
        finally:
            self._status_waiters.remove(entry)

    def subscribe_imu(self, maxlen: int = 64) -> ImuSubscription:
        subscription = ImuSubscription(maxlen, self.imu, self._subscriptions.remove)
        self._subscriptions.append(subscription)
        return subscription

    # ------------------------------------------------------------------ sending

    def _write(self, message: CompanionMessage) -> int:
        if not self.is_open:
            raise FcLinkLost("flight-controller port is not open")
        assert self._transport is not None  # is_open said so
        seq, frame = self._protocol.send(message)
        self._transport.write(frame)
        self.tx.frames_sent += 1
        return seq

    def send_attitude(self, command: AttitudeCommand) -> bool:
        """Write one attitude command now; False (and counted) if the port is backed up."""
        assert self._transport is not None
        if self._transport.get_write_buffer_size() > self.settings.max_write_buffer_bytes:
            self.tx.attitude_dropped += 1
            return False
        self._write(command)
        self.tx.attitude_sent += 1
        return True

    async def handshake(self) -> HelloAck:
        """Exchange Hello/HelloAck; FcHandshakeError when unanswered or incompatible.

        Hello is re-sent every max(request_timeout_s, 50 ms) until a HelloAck arrives; the whole
        handshake has `handshake_timeout_s` (a total, not per attempt).
        """
        loop = asyncio.get_running_loop()
        clock = self._clock
        deadline = clock.monotonic_s() + self.settings.handshake_timeout_s
        attempt_timeout = max(self.settings.request_timeout_s, 0.05)
        self._hello_waiter = loop.create_future()
        while True:
            self._write(Hello())
            try:
                ack = await within(clock, self._hello_waiter,
                                   min(attempt_timeout, max(deadline - clock.monotonic_s(), 0.001)))
                break
            except TimeoutError:
                if clock.monotonic_s() >= deadline:
                    raise FcHandshakeError(
                        f"no HelloAck from the flight controller on {self.settings.port!r} "
                        f"within {self.settings.handshake_timeout_s:g} s"
                    ) from None
        if self._protocol.state is not ConnectionState.CONNECTED:
            raise FcHandshakeError(f"flight controller speaks protocol version {ack.protocol_version}, we speak 1")
        log.info("flight controller v%d.%d connected, IMU %d Hz", ack.firmware_major, ack.firmware_minor,
                 ack.imu_rate_hz)
        return ack

    async def _request(self, message: CompanionMessage, what: str) -> Ack | ParamValue:
        self.tx.requests += 1
        future: asyncio.Future[Ack | ParamValue] = asyncio.get_running_loop().create_future()
        seqs: list[int] = []
        try:
            for attempt in range(self.settings.request_retries + 1):
                if attempt:
                    self.tx.request_retries += 1
                try:
                    seq = self._write(message)
                except LocalProtocolError as exc:
                    raise FcLinkError(f"{what}: {exc}") from exc
                seqs.append(seq)
                self._pending[seq] = future
                try:
                    return await within(self._clock, future, self.settings.request_timeout_s)
                except TimeoutError:
                    continue
            self.tx.request_timeouts += 1
            raise FcRequestTimeout(
                f"{what}: no answer after {self.settings.request_retries + 1} attempts "
                f"of {self.settings.request_timeout_s:g} s"
            )
        finally:
            for seq in seqs:
                self._pending.pop(seq, None)

    async def arm(self, action: ArmAction) -> None:
        """Arm, disarm or land; raises FcRequestRejected / FcRequestTimeout."""
        answer = await self._request(ArmRequest(action), f"{action.name.lower()} request")
        if answer.result is not AckResult.OK:
            raise FcRequestRejected(f"{action.name.lower()} request", answer.result)

    async def get_param(self, param: int) -> float:
        answer = await self._request(ParamGet(param), f"read of parameter {param}")
        assert isinstance(answer, ParamValue)
        if answer.result is not AckResult.OK:
            raise FcRequestRejected(f"read of parameter {param}", answer.result)
        return answer.value

    async def set_param(self, param: int, value: float) -> float:
        """Write a parameter and return the value the FC reports in force."""
        answer = await self._request(ParamSet(param, value), f"write of parameter {param} = {value:g}")
        assert isinstance(answer, ParamValue)
        if answer.result is not AckResult.OK:
            raise FcRequestRejected(f"write of parameter {param} = {value:g}", answer.result)
        return answer.value

    # ------------------------------------------------------------------ supervision

    async def run(self) -> None:
        """Watch the link until it fails: raises FcLinkLost on close or IMU silence. Never returns."""
        assert self._lost is not None
        period = self.settings.imu_timeout_s / 2.0
        while True:
            try:
                await within(self._clock, self._lost, period)
            except TimeoutError:
                pass
            now = self._now_s()
            self._update_rate(now)
            latest = self.latest_imu
            if latest is None:
                if now - self._opened_at_s > self.settings.handshake_timeout_s:
                    raise FcLinkLost(f"no IMU sample within {self.settings.handshake_timeout_s:g} s "
                                     "of opening the port")
            elif now - latest.t_rx_s > self.settings.imu_timeout_s:
                raise FcLinkLost(
                    f"no IMU sample for {now - latest.t_rx_s:.3f} s (limit {self.settings.imu_timeout_s:g} s)"
                )

    def _update_rate(self, now: float) -> None:
        window = self._rate_window_start
        if window is None:
            self._rate_window_start = (now, self.imu.samples)
        elif now - window[0] >= 1.0:
            self.imu.rate_hz = (self.imu.samples - window[1]) / (now - window[0])
            self._rate_window_start = (now, self.imu.samples)

    def stats(self) -> dict[str, dict[str, float | int]]:
        """A snapshot of every counter, grouped."""
        return {
            "rx": {**self._protocol.stats.as_dict(), "stray_hello_acks": self._protocol.stray_hello_acks},
            "imu": asdict(self.imu),
            "tx": asdict(self.tx),
        }
