"""The FC codec: round trips, chunking, garbage, resync and exact statistics."""

from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.fc.messages import (
    Ack,
    AckResult,
    ArmAction,
    ArmRequest,
    AttitudeCommand,
    FailsafeFlag,
    Hello,
    HelloAck,
    ImuSample,
    ParamGet,
    ParamSet,
    ParamValue,
    Status,
)
from drivers.fc.protocol import (
    ACCEL_MPS2_PER_LSB,
    COMPANION_TO_FC,
    FC_TO_COMPANION,
    GYRO_RADPS_PER_LSB,
    MAX_FRAME,
    NEED_DATA,
    CompanionProtocol,
    ConnectionState,
    FcEncoder,
    FrameDecoder,
    FrameEncoder,
    LocalProtocolError,
    MsgId,
    Request,
    encode_companion_payload,
)


def fc_frames(enc: FcEncoder | None = None) -> tuple[list[bytes], list[type]]:
    """One frame of every FC -> companion message, and the event type each must decode to.

    Pass one encoder to several calls for a stream whose sequence numbers continue.
    """
    enc = enc or FcEncoder()
    frames = [
        enc.imu(1000, (0.5, -0.25, -9.80665), (0.1, -0.2, 0.05)),
        enc.hello_ack(2, 7, 500),
        enc.status(2000, 11.87, True, FailsafeFlag.LANDING, 3, 99, 1, 250),
        enc.ack(5, MsgId.ARM, AckResult.OK),
        enc.param_value(6, 1, AckResult.OK, 6.5),
        enc.imu(3000, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0)),
    ]
    return frames, [ImuSample, HelloAck, Status, Ack, ParamValue, ImuSample]


def decode_all(decoder: FrameDecoder, data: bytes, chunk: int) -> list[object]:
    out = []
    for i in range(0, len(data), chunk):
        decoder.receive_data(data[i: i + chunk], t_rx_s=float(i))
        out.extend(decoder.events())
    return out


class TestRoundTrip:
    def test_fc_messages_decode_to_their_fields(self):
        frames, types = fc_frames()
        events = decode_all(FrameDecoder(FC_TO_COMPANION), b"".join(frames), len(b"".join(frames)))
        assert [type(e) for e in events] == types
        imu, hello, status, ack, param, _ = events
        assert imu.t_fc_us == 1000
        assert imu.accel_q_mps2 == pytest.approx((0.5, -0.25, -9.80665), abs=ACCEL_MPS2_PER_LSB / 2)
        assert imu.gyro_q_radps == pytest.approx((0.1, -0.2, 0.05), abs=GYRO_RADPS_PER_LSB / 2)
        assert (hello.protocol_version, hello.firmware_major, hello.firmware_minor, hello.imu_rate_hz) == (1, 2, 7, 500)
        assert status.battery_v == pytest.approx(11.87) and status.armed
        assert status.failsafe_flags is FailsafeFlag.LANDING
        assert (status.fc_rx_crc_errors, status.fc_rx_frames, status.fc_command_timeouts,
                status.last_command_age_ms) == (3, 99, 1, 250)
        assert (ack.request_seq, ack.request_msg_id, ack.result) == (5, MsgId.ARM, AckResult.OK)
        assert (param.request_seq, param.param, param.result, param.value) == (6, 1, AckResult.OK, 6.5)

    @pytest.mark.parametrize("message", [
        Hello(),
        AttitudeCommand(0.1, -0.2, 0.3, 12.5),
        ArmRequest(ArmAction.LAND),
        ParamGet(3),
        ParamSet(7, 750.0),
    ])
    def test_companion_messages_round_trip(self, message):
        msg_id, payload = encode_companion_payload(message)
        _, frame = FrameEncoder().frame(msg_id, payload)
        decoder = FrameDecoder(COMPANION_TO_FC)
        decoder.receive_data(frame, 1.5)
        request = decoder.next_event()
        assert isinstance(request, Request) and request.t_rx_s == 1.5
        if isinstance(message, AttitudeCommand):  # float32 on the wire
            got = request.message
            assert (got.roll_rad, got.pitch_rad, got.yaw_rate_radps, got.thrust_n) == pytest.approx(
                (0.1, -0.2, 0.3, 12.5), rel=1e-6)
        else:
            assert request.message == message

    @pytest.mark.parametrize("chunk", [1, 2, 7, 24, 1000])
    def test_any_chunking_gives_the_same_events(self, chunk):
        enc = FcEncoder()
        types = fc_frames()[1]
        data = b"".join(b"".join(fc_frames(enc)[0]) for _ in range(20))
        events = decode_all(FrameDecoder(FC_TO_COMPANION), data, chunk)
        assert [type(e) for e in events] == types * 20

    def test_imu_saturates_instead_of_wrapping(self):
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(FcEncoder().imu(0, (1e3, -1e3, 0.0), (100.0, 0.0, 0.0)), 0.0)
        sample = decoder.next_event()
        assert sample.accel_q_mps2[0] == pytest.approx(32767 * ACCEL_MPS2_PER_LSB)
        assert sample.accel_q_mps2[1] == pytest.approx(-32768 * ACCEL_MPS2_PER_LSB)
        assert sample.gyro_q_radps[0] == pytest.approx(32767 * GYRO_RADPS_PER_LSB)

    def test_fc_clock_is_unwrapped_across_32_bits(self):
        enc = FcEncoder()
        stamps = [2**32 - 4000, 2**32 - 2000, 2**32, 2**32 + 2000]
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(b"".join(enc.imu(t, (0, 0, 0), (0, 0, 0)) for t in stamps), 0.0)
        assert [e.t_fc_us for e in decoder.events()] == stamps


class TestCorruption:
    def test_garbage_between_frames_is_counted_exactly(self):
        enc = FcEncoder()
        frames = [f for _ in range(9) for f in fc_frames(enc)[0]]
        rng = random.Random(4)
        data = bytearray()
        garbage_total = 0
        for i in range(50):
            data += frames[i]
            junk = bytes(rng.choice(range(0x00, 0xA5)) for _ in range(rng.randint(1, 40)))  # no A5: no false sync
            garbage_total += len(junk)
            data += junk
        decoder = FrameDecoder(FC_TO_COMPANION)
        events = decode_all(decoder, bytes(data), 13)
        assert len(events) == 50
        assert decoder.stats.bytes_discarded == garbage_total
        assert decoder.stats.resyncs == 50
        assert decoder.stats.crc_errors == 0

    def test_resync_right_after_garbage_and_crc_error(self):
        frames, types = fc_frames()
        corrupted = bytearray(frames[0])
        corrupted[10] ^= 0x40  # bit flip in the payload
        data = b"\x13\x37" + bytes(corrupted) + frames[1]
        decoder = FrameDecoder(FC_TO_COMPANION)
        events = decode_all(decoder, data, len(data))
        assert [type(e) for e in events] == [HelloAck]
        assert decoder.stats.crc_errors == 1
        assert decoder.stats.bytes_discarded == 2 + len(corrupted)

    def test_oversize_length_is_rejected_without_waiting(self):
        frames, _ = fc_frames()
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(b"\xa5\x5a\xff\x01\x00\x00" + frames[0], 0.0)
        assert type(decoder.next_event()) is ImuSample
        assert decoder.stats.oversize_frames == 1

    def test_sequence_gaps_count_lost_frames(self):
        enc = FcEncoder()
        frames = [enc.imu(i * 2000, (0, 0, 0), (0, 0, 0)) for i in range(10)]
        kept = [f for i, f in enumerate(frames) if i not in (3, 4, 7)]
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(b"".join(kept), 0.0)
        assert len(decoder.events()) == 7
        assert decoder.stats.seq_gaps == 2 and decoder.stats.frames_lost == 3

    def test_unknown_id_and_wrong_length_are_skipped_and_counted(self):
        framer = FrameEncoder()
        data = framer.frame(0x3E, b"future")[1] + framer.frame(MsgId.IMU, b"short")[1]
        data += framer.frame(MsgId.IMU, bytes(16))[1]
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(data, 0.0)
        assert [type(e) for e in decoder.events()] == [ImuSample]
        assert decoder.stats.unknown_ids == 1 and decoder.stats.malformed_payloads == 1

    def test_invalid_values_are_rejected_and_counted(self):
        import struct
        framer = FrameEncoder()
        nan_attitude = framer.frame(MsgId.ATTITUDE, struct.pack("<4f", math.nan, 0, 0, 1))[1]
        negative_thrust = framer.frame(MsgId.ATTITUDE, struct.pack("<4f", 0, 0, 0, -1))[1]
        bad_action = framer.frame(MsgId.ARM, bytes([9]))[1]
        decoder = FrameDecoder(COMPANION_TO_FC)
        decoder.receive_data(nan_attitude + negative_thrust + bad_action, 0.0)
        assert decoder.events() == []
        assert decoder.stats.invalid_values == 3

    def test_buffer_is_capped(self):
        decoder = FrameDecoder(FC_TO_COMPANION, max_buffered_bytes=256)
        frames, _ = fc_frames()
        decoder.receive_data(b"\xa5\x5a\x40" + b"\x00" * 1000, 0.0)  # a header promising more, then zeros
        assert decoder.buffered_bytes <= 256
        assert decoder.stats.buffer_overflows == 1
        decoder.receive_data(frames[0], 0.0)
        assert type(decoder.events()[-1]) is ImuSample

    def test_sender_refuses_non_finite_values(self):
        with pytest.raises(LocalProtocolError):
            encode_companion_payload(AttitudeCommand(math.nan, 0.0, 0.0, 1.0))
        with pytest.raises(LocalProtocolError):
            encode_companion_payload(AttitudeCommand(0.0, 0.0, 0.0, -1.0))
        with pytest.raises(LocalProtocolError):
            encode_companion_payload(ParamSet(1, math.inf))


class TestConnection:
    def test_commands_wait_for_the_handshake(self):
        conn = CompanionProtocol()
        with pytest.raises(LocalProtocolError):
            conn.send(AttitudeCommand(0, 0, 0, 1))
        conn.send(Hello())
        conn.receive_data(FcEncoder().hello_ack(1, 0, 500), 0.0)
        assert isinstance(conn.next_event(), HelloAck)
        assert conn.state is ConnectionState.CONNECTED
        conn.send(AttitudeCommand(0, 0, 0, 1))

    def test_other_protocol_version_is_incompatible(self):
        conn = CompanionProtocol()
        conn.receive_data(FcEncoder().hello_ack(1, 0, 500, protocol_version=2), 0.0)
        conn.next_event()
        assert conn.state is ConnectionState.INCOMPATIBLE
        with pytest.raises(LocalProtocolError):
            conn.send(ParamGet(1))

    def test_connection_pair_pumps_requests_and_answers(self):
        """h11's ConnectionPair idea: the companion codec and the emulated FC talk to each other."""
        from sim.fc_emulator import FcEmulator, FcEmulatorSettings
        from sim.imu_model import ImuErrorModel, ImuErrors
        from sim.motion import AtRest

        fc = FcEmulator(FcEmulatorSettings(), AtRest(), ImuErrorModel(ImuErrors(), 500, seed=3))
        conn = CompanionProtocol()

        def exchange(message):
            seq, frame = conn.send(message)
            conn.receive_data(fc.receive_data(frame, 0.0), 0.0)
            return seq, conn.events()

        _, (hello,) = exchange(Hello())
        assert hello.imu_rate_hz == 500
        seq, (value,) = exchange(ParamSet(1, 7.25))
        assert (value.request_seq, value.result, value.value) == (seq, AckResult.OK, 7.25)
        _, (value,) = exchange(ParamSet(1, 99.0))
        assert (value.result, value.value) == (AckResult.OUT_OF_RANGE, 7.25)
        _, (value,) = exchange(ParamGet(200))
        assert value.result is AckResult.UNKNOWN_PARAM
        seq, (ack,) = exchange(ArmRequest(ArmAction.ARM))
        assert (ack.request_seq, ack.result) == (seq, AckResult.OK) and fc.armed
        conn.receive_data(fc.tick(0.1), 0.1)
        events = conn.events()
        assert sum(type(e) is ImuSample for e in events) == 51  # t = 0, 2, ..., 100 ms
        assert any(type(e) is Status and e.armed for e in events)


# ---------------------------------------------------------------- property tests

_finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)
_vector = st.tuples(_finite, _finite, _finite)


@st.composite
def fc_message_frames(draw) -> list[bytes]:
    enc = FcEncoder()
    out = []
    for kind in draw(st.lists(st.sampled_from(["imu", "status", "ack", "param"]), min_size=1, max_size=12)):
        if kind == "imu":
            out.append(enc.imu(draw(st.integers(0, 2**32 - 1)), draw(_vector), draw(_vector)))
        elif kind == "status":
            out.append(enc.status(draw(st.integers(0, 2**32 - 1)), draw(st.floats(0, 60)), draw(st.booleans()),
                                  FailsafeFlag(draw(st.integers(0, 7))), 0, 0, 0, draw(st.integers(0, 65535))))
        elif kind == "ack":
            out.append(enc.ack(draw(st.integers(0, 65535)), MsgId.ARM, AckResult(draw(st.integers(0, 4)))))
        else:
            out.append(enc.param_value(draw(st.integers(0, 65535)), draw(st.integers(0, 255)), AckResult.OK,
                                       draw(_finite)))
    return out


def _decode_reference(frames: list[bytes]) -> list[object]:
    decoder = FrameDecoder(FC_TO_COMPANION)
    decoder.receive_data(b"".join(frames), 0.0)
    return decoder.events()


def _strip_rx(event: object) -> object:
    return (type(event).__name__,) + tuple(getattr(event, f) for f in event.__slots__ if f not in ("t_rx_s", "t_fc_us"))


@settings(max_examples=150, deadline=None)
@given(frames=fc_message_frames(), chunk=st.integers(1, 80))
def test_property_decode_of_encode_is_identity_for_any_chunking(frames, chunk):
    whole = [_strip_rx(e) for e in _decode_reference(frames)]
    assert len(whole) == len(frames)
    pieces = [_strip_rx(e) for e in decode_all(FrameDecoder(FC_TO_COMPANION), b"".join(frames), chunk)]
    assert pieces == whole


@settings(max_examples=200, deadline=None)
@given(garbage=st.binary(max_size=600), chunk=st.integers(1, 64))
def test_property_garbage_never_raises_and_never_decodes(garbage, chunk):
    decoder = FrameDecoder(FC_TO_COMPANION)
    events = decode_all(decoder, garbage, chunk)
    # A random 2-byte sync plus a matching CRC-16 is a 2^-32 event per position: none expected.
    assert events == []
    assert decoder.stats.bytes_discarded <= len(garbage)


@settings(max_examples=200, deadline=None)
@given(frames=fc_message_frames(), data=st.data())
def test_property_bit_flips_and_truncations_never_yield_a_corrupt_frame(frames, data):
    originals = [_strip_rx(e) for e in _decode_reference(frames)]
    stream = bytearray(b"".join(frames))
    for _ in range(data.draw(st.integers(1, 4))):
        bit = data.draw(st.integers(0, len(stream) * 8 - 1))
        stream[bit // 8] ^= 1 << (bit % 8)
    cut = data.draw(st.integers(0, len(stream)))
    stream = stream[:cut] + bytes(data.draw(st.binary(max_size=MAX_FRAME)))
    events = [_strip_rx(e) for e in decode_all(FrameDecoder(FC_TO_COMPANION), bytes(stream), 17)]
    for event in events:
        assert event in originals


@settings(max_examples=100, deadline=None)
@given(prefix=st.binary(max_size=200).filter(lambda b: b"\xa5" not in b), frames=fc_message_frames())
def test_property_resync_after_garbage_recovers_every_frame(prefix, frames):
    events = decode_all(FrameDecoder(FC_TO_COMPANION), prefix + b"".join(frames), 9)
    assert len(events) == len(frames)


def test_decoder_requires_a_buffer_larger_than_a_frame():
    with pytest.raises(ValueError):
        FrameDecoder(FC_TO_COMPANION, max_buffered_bytes=16)


def test_need_data_on_partial_frame():
    frames, _ = fc_frames()
    decoder = FrameDecoder(FC_TO_COMPANION)
    decoder.receive_data(frames[0][:-1], 0.0)
    assert decoder.next_event() is NEED_DATA
    decoder.receive_data(frames[0][-1:], 0.0)
    assert type(decoder.next_event()) is ImuSample


# ---------------------------------------------------------------- sequence numbers


def _imu_frame(seq: int, t_us: int) -> bytes:
    framer = FrameEncoder()
    framer._next_seq[0] = seq  # noqa: SLF001 - a frame with a chosen sequence number
    return framer.frame(MsgId.IMU, struct.pack("<I6h", t_us, 0, 0, -4096, 0, 0, 0))[1]


class TestSequence:
    def test_sequences_of_unknown_ids_are_not_tracked(self):
        framer = FrameEncoder()
        data = b"".join(framer.frame(MsgId.IMU, bytes(16))[1] for _ in range(3))
        data += _frame_with_seq(0x3E, 40_000, b"future")  # an id we do not know, far-off number
        data += b"".join(framer.frame(MsgId.IMU, bytes(16))[1] for _ in range(3))
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(data, 0.0)
        assert len(decoder.events()) == 6
        assert decoder.stats.frames_lost == 0 and decoder.stats.seq_outliers == 0

    def test_a_spurious_frame_is_dropped_and_real_losses_still_counted(self):
        frames = [_imu_frame(i, i * 2000) for i in range(20)]
        stream = frames[:5] + [_imu_frame(31_337, 123)] + frames[6:12] + frames[15:]  # 1 replaced, 3 lost
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(b"".join(stream), 0.0)
        events = decoder.events()
        assert [e.seq for e in events] == [*range(5), *range(6, 12), *range(15, 20)]
        assert decoder.stats.seq_outliers == 1 and decoder.stats.seq_resyncs == 0
        assert decoder.stats.frames_lost == 4 and decoder.stats.seq_gaps == 2  # the replaced one and 3
        assert [e.t_fc_us for e in events] == sorted(e.t_fc_us for e in events)  # the clock never jumped

    def test_a_peer_restart_is_a_resync_not_a_loss(self):
        before = [_imu_frame(i, 10_000_000 + i * 2000) for i in range(40_000, 40_010)]
        after = [_imu_frame(i, i * 2000) for i in range(10)]
        decoder = FrameDecoder(FC_TO_COMPANION)
        decoder.receive_data(b"".join(before + after), 0.0)
        events = decoder.events()
        assert len(events) == 20 and [e.seq for e in events[10:]] == list(range(10))
        assert decoder.stats.seq_resyncs == 1 and decoder.stats.frames_lost == 0

    def test_five_garbage_frames_move_frames_lost_by_the_frames_really_missing(self):
        import random
        rng = random.Random(7)
        frames = [_imu_frame(i & 0xFFFF, i * 2000) for i in range(3000)]
        missing = set(rng.sample(range(100, 2900), 9))
        spurious_at = set(rng.sample(sorted(set(range(100, 2900)) - missing), 5))
        stream = []
        for i, frame in enumerate(frames):
            if i in spurious_at:
                stream.append(_imu_frame(rng.randrange(65536), rng.randrange(2**32)))
            if i not in missing:
                stream.append(frame)
        decoder = FrameDecoder(FC_TO_COMPANION)
        assert len(decode_all(decoder, b"".join(stream), 997)) == 3000 - 9
        assert decoder.stats.frames_lost == 9 and decoder.stats.seq_outliers == 5

    def test_without_holding_a_jump_is_a_resync(self):
        decoder = FrameDecoder(FC_TO_COMPANION, hold_implausible=False)
        decoder.receive_data(_imu_frame(5, 0) + _imu_frame(30_000, 2000), 0.0)
        assert len(decoder.events()) == 2 and decoder.stats.seq_resyncs == 1 and decoder.stats.frames_lost == 0


def _frame_with_seq(msg_id: int, seq: int, payload: bytes) -> bytes:
    framer = FrameEncoder()
    framer._next_seq[1 if msg_id >= 0x40 else 0] = seq  # noqa: SLF001
    return framer.frame(msg_id, payload)[1]


def test_a_stray_hello_ack_of_another_version_is_ignored_and_counted_once_connected():
    conn = CompanionProtocol()
    conn.send(Hello())
    enc = FcEncoder()
    conn.receive_data(enc.hello_ack(1, 0, 500), 0.0)
    conn.events()
    conn.receive_data(enc.hello_ack(1, 0, 500, protocol_version=9), 0.0)
    conn.events()
    assert conn.state is ConnectionState.CONNECTED and conn.stray_hello_acks == 1
    assert conn.peer is not None and conn.peer.protocol_version == 1
    conn.send(AttitudeCommand(0.0, 0.0, 0.0, 1.0))  # still allowed
