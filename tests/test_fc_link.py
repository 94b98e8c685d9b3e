"""The asyncio link over real ptys: against the emulator process, and against a scripted FC."""

from __future__ import annotations

import asyncio

import pytest

from companiond.clock import FakeClock, SystemClock
from drivers.fc.link import (
    FcHandshakeError,
    FcLink,
    FcLinkLost,
    FcLinkSettings,
    FcPortError,
    FcRequestRejected,
    FcRequestTimeout,
)
from drivers.fc.messages import AckResult, ArmAction, AttitudeCommand, Param
from drivers.fc.protocol import FcEncoder
from sim.pty_port import PtyPort


def settings(port: str, **overrides) -> FcLinkSettings:
    return FcLinkSettings(port=port, **overrides)


@pytest.mark.slow
def test_imu_stream_at_500_hz_for_5_s_arrives_complete_and_in_order(start_emulator):
    emulator = start_emulator("--seed", "5")

    async def main():
        async with FcLink(settings(emulator.port), SystemClock()) as link:
            await link.handshake()
            subscription = link.subscribe_imu(maxlen=100_000)
            samples = []
            loop = asyncio.get_running_loop()
            end = loop.time() + 5.0
            async for sample in subscription:
                samples.append(sample)
                if loop.time() >= end:
                    break
            return samples, link.stats()

    samples, stats = asyncio.run(main())
    expected = (samples[-1].t_fc_us - samples[0].t_fc_us) // 2000 + 1
    assert expected >= 2400  # about 5 s of the FC's clock
    assert len(samples) >= 0.999 * expected
    assert all((b.seq - a.seq) & 0xFFFF == 1 for a, b in zip(samples, samples[1:], strict=False))
    assert all(b.t_fc_us > a.t_fc_us for a, b in zip(samples, samples[1:], strict=False))
    assert all(b.t_rx_s >= a.t_rx_s for a, b in zip(samples, samples[1:], strict=False))
    assert stats["rx"]["crc_errors"] == 0 and stats["rx"]["bytes_discarded"] == 0
    assert stats["imu"]["subscriber_drops"] == 0


def test_params_are_set_and_read_back_and_bounds_enforced(start_emulator):
    emulator = start_emulator()

    async def main():
        async with FcLink(settings(emulator.port), SystemClock()) as link:
            await link.handshake()
            assert await link.set_param(Param.ROLL_KP, 7.5) == 7.5
            assert await link.get_param(Param.ROLL_KP) == 7.5
            assert await link.set_param(Param.PITCH_KD, 0.8) == pytest.approx(0.8, rel=1e-6)
            with pytest.raises(FcRequestRejected) as rejected:
                await link.set_param(Param.ROLL_KP, 1000.0)
            assert rejected.value.result is AckResult.OUT_OF_RANGE
            assert await link.get_param(Param.ROLL_KP) == 7.5
            with pytest.raises(FcRequestRejected) as unknown:
                await link.get_param(250)
            assert unknown.value.result is AckResult.UNKNOWN_PARAM
            await link.arm(ArmAction.ARM)
            for _ in range(20):
                assert link.send_attitude(AttitudeCommand(0.0, 0.0, 0.0, 5.0))
                await asyncio.sleep(0.01)
            await link.arm(ArmAction.DISARM)
            await asyncio.sleep(0.25)
            return link.latest_status

    status = asyncio.run(main())
    events = [e["event"] for e in emulator.stop()]
    assert status is not None and not status.armed and status.fc_rx_frames >= 25
    assert events.count("param_set") == 2 and "armed" in events and "disarmed" in events


class ScriptedFc:
    """The FC end of a pty, written by the test: exact bytes, exact counts."""

    def __init__(self):
        self.port = PtyPort()
        self.encoder = FcEncoder()
        self.received = bytearray()

    def read(self) -> bytes:
        data = self.port.read()
        self.received += data
        return data

    def close(self):
        self.port.close()


def test_statistics_are_exact_under_injected_garbage():
    fc = ScriptedFc()
    chunks, garbage_bytes = [], 0
    for i in range(300):
        chunks.append(fc.encoder.imu(i * 2000, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
        if i % 10 == 5:
            junk = bytes((i + k) % 0xA0 for k in range(7))  # no A5, no false sync
            garbage_bytes += len(junk)
            chunks.append(junk)
    dropped = {100, 101, 200}
    stream = b"".join(c for k, c in enumerate(chunks) if not (len(c) == 24 and _index(chunks, k) in dropped))

    async def main():
        async with FcLink(settings(fc.port.path, imu_rate_hz=500), SystemClock()) as link:
            for offset in range(0, len(stream), 500):
                fc.port.write(stream[offset: offset + 500])
                await asyncio.sleep(0.005)
            for _ in range(200):
                if link.imu.samples == 297:
                    break
                await asyncio.sleep(0.01)
            return link.stats()

    try:
        stats = asyncio.run(main())
    finally:
        fc.close()
    assert stats["imu"]["samples"] == 297
    assert stats["rx"]["bytes_discarded"] == garbage_bytes
    assert stats["rx"]["resyncs"] == 30
    assert stats["rx"]["crc_errors"] == 0
    assert stats["rx"]["seq_gaps"] == 2 and stats["rx"]["frames_lost"] == 3
    assert stats["imu"]["gaps"] == 2 and stats["imu"]["max_gap_ms"] == pytest.approx(6.0)


def _index(chunks: list[bytes], k: int) -> int:
    """IMU sample number of chunk k (garbage chunks are not samples)."""
    return sum(1 for c in chunks[:k] if len(c) == 24)


def test_unanswered_handshake_retries_hello_then_fails():
    fc = ScriptedFc()

    async def main():
        async with FcLink(settings(fc.port.path, request_timeout_s=0.05, handshake_timeout_s=0.3),
                          SystemClock()) as link:
            with pytest.raises(FcHandshakeError, match="no HelloAck"):
                await link.handshake()
            return link.tx.frames_sent

    try:
        frames_sent = asyncio.run(main())
    finally:
        fc.close()
    assert frames_sent >= 4  # one Hello per 50 ms attempt


def test_request_timeout_after_every_retry():
    fc = ScriptedFc()

    async def main():
        async with FcLink(settings(fc.port.path, request_timeout_s=0.05, request_retries=3), SystemClock()) as link:
            fc.port.write(fc.encoder.hello_ack(1, 0, 500))
            await link.handshake()
            with pytest.raises(FcRequestTimeout, match="4 attempts"):
                await link.get_param(Param.ROLL_KP)
            return link.tx

    try:
        tx = asyncio.run(main())
    finally:
        fc.close()
    assert tx.requests == 1 and tx.request_retries == 3 and tx.request_timeouts == 1


def test_incompatible_protocol_version_is_refused():
    fc = ScriptedFc()

    async def main():
        async with FcLink(settings(fc.port.path), SystemClock()) as link:
            fc.port.write(fc.encoder.hello_ack(1, 0, 500, protocol_version=9))
            await link.handshake()

    try:
        with pytest.raises(FcHandshakeError, match="version 9"):
            asyncio.run(main())
    finally:
        fc.close()


def test_missing_port_is_a_clear_local_error(tmp_path):
    async def main():
        async with FcLink(settings(str(tmp_path / "ttyUSB9")), SystemClock()):
            pass

    with pytest.raises(FcPortError, match="ttyUSB9"):
        asyncio.run(main())


def test_emulator_death_is_link_loss(start_emulator):
    emulator = start_emulator()

    async def main():
        async with FcLink(settings(emulator.port), SystemClock()) as link:
            await link.handshake()
            watcher = asyncio.create_task(link.run())
            await asyncio.sleep(0.3)
            assert not watcher.done()
            emulator.process.kill()
            with pytest.raises(FcLinkLost):
                await asyncio.wait_for(watcher, 2.0)

    asyncio.run(main())


def test_imu_silence_is_link_loss():
    fc = ScriptedFc()

    async def main():
        async with FcLink(settings(fc.port.path, imu_timeout_s=0.1), SystemClock()) as link:
            watcher = asyncio.create_task(link.run())
            for i in range(50):
                fc.port.write(fc.encoder.imu(i * 2000, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
                await asyncio.sleep(0.002)
            assert not watcher.done() and link.imu.samples == 50
            with pytest.raises(FcLinkLost, match="no IMU sample for"):
                await asyncio.wait_for(watcher, 1.0)

    try:
        asyncio.run(main())
    finally:
        fc.close()


def test_attitude_commands_are_dropped_not_queued_when_the_port_backs_up():
    fc = ScriptedFc()  # never reads: the pty fills up, then the transport's buffer

    async def main():
        async with FcLink(settings(fc.port.path, max_write_buffer_bytes=64), SystemClock()) as link:
            fc.port.write(fc.encoder.hello_ack(1, 0, 500))
            await link.handshake()
            for _ in range(20_000):
                link.send_attitude(AttitudeCommand(0.0, 0.0, 0.0, 1.0))
                if link.tx.attitude_dropped:
                    await asyncio.sleep(0)
            return link.tx, link._transport.get_write_buffer_size()  # noqa: SLF001

    try:
        tx, buffered = asyncio.run(main())
    finally:
        fc.close()
    assert tx.attitude_dropped > 0
    assert tx.attitude_sent + tx.attitude_dropped == 20_000
    assert buffered <= 64 + 24


def test_a_failing_listener_fails_the_link_instead_of_vanishing():
    from drivers.fc.link import FcListenerError

    fc = ScriptedFc()

    def broken(sample):
        raise RuntimeError("estimator bug")

    async def main():
        async with FcLink(settings(fc.port.path), SystemClock()) as link:
            link.add_imu_listener(broken)
            watcher = asyncio.create_task(link.run())
            fc.port.write(fc.encoder.imu(0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
            with pytest.raises(FcListenerError, match="estimator bug"):
                await asyncio.wait_for(watcher, 2.0)

    try:
        asyncio.run(main())
    finally:
        fc.close()


# ---------------------------------------------------------------- timeouts on the injected clock


async def _settle() -> None:
    """Let the serial transport move bytes (real I/O) and woken tasks run, without advancing the fake clock."""
    for _ in range(3):
        await asyncio.sleep(0.01)


async def _advance_until(clock: FakeClock, task: asyncio.Task, step_s: float, limit_s: float) -> float:
    """Advance fake time in steps until `task` is done; the fake time at which it was."""
    while not task.done() and clock.monotonic_s() < limit_s:
        await clock.advance(step_s)
        await _settle()
    return clock.monotonic_s()


def _frames_written(fc: ScriptedFc) -> list[object]:
    from drivers.fc.protocol import COMPANION_TO_FC, FrameDecoder

    decoder = FrameDecoder(COMPANION_TO_FC)
    decoder.receive_data(fc.port.read(), 0.0)
    return decoder.events()


def test_handshake_timeout_is_a_total_on_the_injected_clock():
    fc = ScriptedFc()

    async def main():
        clock = FakeClock()
        async with FcLink(settings(fc.port.path, request_timeout_s=0.1, handshake_timeout_s=1.0), clock) as link:
            handshake = asyncio.create_task(link.handshake())
            done_at = await _advance_until(clock, handshake, 0.02, 3.0)
            with pytest.raises(FcHandshakeError, match="within 1 s"):
                await handshake
            return done_at, _frames_written(fc)

    try:
        done_at, frames = asyncio.run(main())
    finally:
        fc.close()
    assert 1.0 <= done_at <= 1.06  # however long it really took: fake time decides
    assert 10 <= len(frames) <= 11  # one Hello every request_timeout_s


def test_request_retries_wait_on_the_injected_clock_and_a_late_answer_completes_it():
    fc = ScriptedFc()

    async def main():
        clock = FakeClock()
        async with FcLink(settings(fc.port.path, request_timeout_s=0.1, request_retries=3), clock) as link:
            fc.port.write(fc.encoder.hello_ack(1, 0, 500))
            await link.handshake()
            request = asyncio.create_task(link.get_param(Param.ROLL_KP))
            await _settle()
            await _advance_until(clock, request, 0.02, 0.25)  # two attempts time out
            assert not request.done() and link.tx.request_retries == 2
            first = [f for f in _frames_written(fc) if type(f.message).__name__ == "ParamGet"][0]
            fc.port.write(fc.encoder.param_value(first.seq, Param.ROLL_KP, AckResult.OK, 6.5))  # answers the 1st
            await _settle()
            return await request, link.tx

    try:
        value, tx = asyncio.run(main())
    finally:
        fc.close()
    assert value == 6.5 and tx.request_timeouts == 0


def test_request_gives_up_after_every_retry_on_the_injected_clock():
    fc = ScriptedFc()

    async def main():
        clock = FakeClock()
        async with FcLink(settings(fc.port.path, request_timeout_s=0.1, request_retries=3), clock) as link:
            fc.port.write(fc.encoder.hello_ack(1, 0, 500))
            await link.handshake()
            request = asyncio.create_task(link.arm(ArmAction.ARM))
            done_at = await _advance_until(clock, request, 0.02, 2.0)
            with pytest.raises(FcRequestTimeout, match="4 attempts"):
                await request
            return done_at

    try:
        done_at = asyncio.run(main())
    finally:
        fc.close()
    assert 0.4 <= done_at <= 0.46


def test_imu_silence_is_detected_on_the_injected_clock():
    fc = ScriptedFc()

    async def main():
        clock = FakeClock()
        async with FcLink(settings(fc.port.path, imu_timeout_s=0.1, handshake_timeout_s=0.5), clock) as link:
            fc.port.write(fc.encoder.imu(0, (0, 0, -9.8), (0, 0, 0)))
            await _settle()
            assert link.latest_imu is not None
            watch = asyncio.create_task(link.run())
            done_at = await _advance_until(clock, watch, 0.01, 1.0)
            with pytest.raises(FcLinkLost, match="no IMU sample for"):
                await watch
            return done_at

    try:
        done_at = asyncio.run(main())
    finally:
        fc.close()
    assert 0.1 <= done_at <= 0.16
