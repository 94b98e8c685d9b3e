"""The PX4Flow's MAVLink framer: every intact frame survives corruption and garbage, in any chunking.

Frames are written by pymavlink's own encoder (sysid 81, compid 50; v1, v2, v2 signed) with random
valid field values; each carries a unique counter (time_usec, custom_mode or time_boot_ms) so a
decoded frame can be matched to the frame it came from. Three stream conditions:
(a) 10 % of the frames corrupted (a changed byte, or cut short) and about 20 % of the bytes garbage
    between frames; (b) garbage before every frame; (c) garbage made of fake 0xFE / 0xFD start
bytes and fake headers, many announcing long lengths that cover the real frames behind them.

The honest bound: the framer can lose an intact frame only to a "phantom", a fake frame whose CRC
passes by chance (about 2**-16 per plausible fake header) and whose length then covers real frames.
So every test counts phantoms (decoded frames that match no intact frame) and allows at most
PHANTOM_COVER lost frames per phantom; with no phantom, nothing may be lost.
"""

from __future__ import annotations

import dataclasses
import random
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from drivers.px4flow.codec import PX4FLOW_COMPID, PX4FLOW_SYSID, FlowSample, Px4FlowDecoder
from drivers.px4flow.mavlink_framing import (
    MAX_FRAME_BYTES,
    MavlinkFrame,
    MavlinkFramer,
    MessageSpec,
    dialect_specs,
    slotted_constructor,
    x25_crc,
)

# ---------------------------------------------------------------- frames written by pymavlink

# Field kinds in each constructor's argument order; "n" is the frame's unique counter.
_U8, _U16, _I16, _U32, _F = "u8", "u16", "i16", "u32", "f"
SCHEMAS: dict[str, tuple[type, tuple[str, ...]]] = {
    "rad": (mavlink.MAVLink_optical_flow_rad_message, ("n", _U8, _U32, _F, _F, _F, _F, _F, _I16, _U8, _U32, _F)),
    "flow": (mavlink.MAVLink_optical_flow_message, ("n", _U8, _I16, _I16, _F, _F, _U8, _F, _F, _F)),
    "heartbeat": (mavlink.MAVLink_heartbeat_message, (_U8, _U8, _U8, "n", _U8, _U8)),
    "attitude": (mavlink.MAVLink_attitude_message, ("n", _F, _F, _F, _F, _F, _F)),
}
KINDS = tuple(SCHEMAS)
VERSIONS = ("v1", "v2", "v2-signed")
_RANGES = {_U8: (0, 255), _U16: (0, 65535), _I16: (-32768, 32767), _U32: (0, 2**32 - 1)}
# A phantom frame spans at most MAX_FRAME_BYTES, so it covers at most this many of the shortest
# frames (a v1 HEARTBEAT, 17 bytes).
PHANTOM_COVER = MAX_FRAME_BYTES // 17 + 1


def _encoders() -> dict[str, mavlink.MAVLink]:
    out = {version: mavlink.MAVLink(None, srcSystem=PX4FLOW_SYSID, srcComponent=PX4FLOW_COMPID) for version in VERSIONS}
    signing = out["v2-signed"].signing
    signing.secret_key, signing.sign_outgoing, signing.link_id = bytes(range(32)), True, 3
    return out


@dataclass(frozen=True, slots=True)
class Built:
    """One frame as written, and the key its decoded form must match."""

    data: bytes
    key: tuple[int, int]
    """(message id, unique counter)."""
    signed: bool


def build(encoders: dict[str, mavlink.MAVLink], kind: str, version: str, counter: int,
          value: Callable[[str], float | int]) -> Built:
    """Pack one message with pymavlink; `value(kind)` supplies each non-counter field."""
    cls, schema = SCHEMAS[kind]
    args = [counter if field == "n" else value(field) for field in schema]
    mav = encoders[version]
    mav.seq = counter % 256  # pack() alone does not advance pymavlink's sequence number
    data = cls(*args).pack(mav, force_mavlink1=version == "v1")
    return Built(data, (cls.id, counter), version == "v2-signed")  # type: ignore[attr-defined]


def rng_value(rng: random.Random) -> Callable[[str], float | int]:
    """Random valid values, zero one time in four so MAVLink 2 truncation gets exercised."""
    def value(field: str) -> float | int:
        if rng.random() < 0.25:
            return 0 if field != _F else 0.0
        if field == _F:
            return rng.uniform(-50.0, 50.0)
        lo, hi = _RANGES[field]
        return rng.randint(lo, hi)
    return value


def seeded_frames(rng: random.Random, count: int) -> list[Built]:
    encoders = _encoders()
    value = rng_value(rng)
    return [build(encoders, rng.choice(KINDS), rng.choice(VERSIONS), i + 1, value) for i in range(count)]


def _field_strategy(field: str) -> st.SearchStrategy[float | int]:
    if field == _F:
        return st.floats(width=32, allow_nan=False, allow_infinity=False)
    lo, hi = _RANGES[field]
    return st.integers(lo, hi)


@st.composite
def frame_lists(draw: st.DrawFn, max_frames: int = 25) -> list[Built]:
    """Hypothesis-drawn frames: kinds, versions and every field value (edge floats included)."""
    encoders = _encoders()
    specs = draw(st.lists(st.tuples(st.sampled_from(KINDS), st.sampled_from(VERSIONS)),
                          min_size=1, max_size=max_frames))
    return [build(encoders, kind, version, i + 1, lambda field: draw(_field_strategy(field)))
            for i, (kind, version) in enumerate(specs)]


# ---------------------------------------------------------------- corruption and garbage

_SPECS = dialect_specs()
_LONG_IDS = [msg_id for msg_id, spec in _SPECS.items() if spec.max_payload_bytes >= 200]
_FLOW_IDS = [0, 100, 106]


def _random_bytes(rng: random.Random, n: int) -> bytes:
    return rng.randbytes(n)


def _corrupt(rng: random.Random, frame: Built) -> bytes:
    data = bytearray(frame.data)
    if rng.random() < 0.5:
        return bytes(data[: rng.randint(1, len(data) - 1)])  # cut short
    # A changed byte inside what the CRC covers (a signature byte is not checked: see the framer).
    covered = len(data) - (13 if frame.signed else 0)
    data[rng.randrange(covered)] ^= rng.randint(1, 255)
    return bytes(data)


def _fake_header(rng: random.Random, frames: Sequence[Built], written: int) -> bytes:
    # Only frames[:written] (already in the stream) are copied: a copy never announces a frame to come.
    """One piece of adversarial garbage: start bytes, plausible headers, long announced lengths."""
    choice = rng.randrange(5)
    if choice == 3 and not written:
        choice = 0
    if choice == 0:  # dense start bytes
        return bytes(rng.choice((0xFE, 0xFD)) if rng.random() < 0.3 else rng.randrange(256)
                     for _ in range(rng.randint(1, 20)))
    if choice == 1:  # a known id announcing its longest payload: the framer must wait, then reject
        msg_id = rng.choice(_LONG_IDS + _FLOW_IDS)
        length = _SPECS[msg_id].max_payload_bytes
        if msg_id < 256 and rng.random() < 0.5:
            head = bytes((0xFE, length, rng.randrange(256), PX4FLOW_SYSID, PX4FLOW_COMPID, msg_id))
        else:
            head = bytes((0xFD, length, rng.choice((0, 1)), 0, rng.randrange(256), PX4FLOW_SYSID, PX4FLOW_COMPID)) \
                + msg_id.to_bytes(3, "little")
        return head + _random_bytes(rng, rng.randint(0, 8))
    if choice == 2:  # an unknown id announcing 255 bytes
        return bytes((0xFD, 255, 0, 0, 0, 1, 1)) + rng.randrange(20_000, 2**24).to_bytes(3, "little")
    if choice == 3:  # the beginning of an earlier frame: a real header over the next frame
        frame = frames[rng.randrange(written)]
        crc_at = len(frame.data) - 2 - (13 if frame.signed else 0)
        return frame.data[: rng.randint(1, crc_at)]  # cut before the CRC: not a whole copy
    return bytes((0xFD, rng.randint(1, 255), rng.randrange(2, 256))) + _random_bytes(rng, 7)  # bad incompat


def make_stream(rng: random.Random, frames: Sequence[Built],
                condition: str) -> tuple[bytes, list[tuple[int, int]], int]:
    """(stream, keys of the intact frames in order, garbage bytes) for condition a, b or c."""
    out = bytearray()
    intact: list[tuple[int, int]] = []
    garbage = 0
    for index, frame in enumerate(frames):
        if condition == "a":
            if rng.random() < 0.5:
                noise = _random_bytes(rng, rng.randint(1, 44))
                out += noise
                garbage += len(noise)
            if rng.random() < 0.10:
                out += _corrupt(rng, frame)
                continue
        elif condition == "b":
            noise = _random_bytes(rng, rng.randint(1, 40))
            out += noise
            garbage += len(noise)
        else:
            for _ in range(rng.randint(1, 3)):
                noise = _fake_header(rng, frames, index)
                out += noise
                garbage += len(noise)
        out += frame.data
        intact.append(frame.key)
    return bytes(out), intact, garbage


# ---------------------------------------------------------------- decoding and scoring


def frame_key(frame: MavlinkFrame) -> tuple[int, int]:
    counter_bytes = 8 if frame.msg_id in (100, 106) else 4
    return frame.msg_id, int.from_bytes(frame.payload[:counter_bytes].ljust(counter_bytes, b"\0"), "little")


def frame_bytes(frame: MavlinkFrame) -> int:
    return (6 if frame.version == 1 else 10) + len(frame.payload) + 2 + (13 if frame.signed else 0)


def decode(stream: bytes, chunks: Sequence[int] | None = None, framer: MavlinkFramer | None = None,
           ) -> tuple[list[MavlinkFrame], MavlinkFramer]:
    """Every frame of `stream`, fed in `chunks` (cycled) or whole, draining after each chunk."""
    if framer is None:
        framer = MavlinkFramer(max_buffered_bytes=max(4096, len(stream) + MAX_FRAME_BYTES))
    out: list[MavlinkFrame] = []
    if not chunks:
        framer.receive_data(stream)
        return framer.frames(), framer
    offset, i = 0, 0
    while offset < len(stream):
        size = chunks[i % len(chunks)]
        framer.receive_data(stream[offset: offset + size])
        out += framer.frames()
        assert framer.buffered_bytes <= MAX_FRAME_BYTES  # drained: only a frame's start can wait
        offset += size
        i += 1
    return out, framer


@dataclass(frozen=True, slots=True)
class Score:
    intact: int
    recovered: int
    phantoms: int
    in_order: bool

    @property
    def rate(self) -> float:
        return self.recovered / self.intact


def score(decoded_keys: Sequence[tuple[int, int]], intact: Sequence[tuple[int, int]],
          written: Sequence[Built] = ()) -> Score:
    """Intact frames recovered, in order; phantoms are decoded frames that were never written.

    A corrupted frame can still decode when only its (unchecked) signature was cut: that is a frame
    written, not a phantom.
    """
    wanted = set(intact)
    known = wanted | {frame.key for frame in written}
    first: dict[tuple[int, int], None] = {}  # a chance copy of an earlier frame may follow it: order by first sight
    for key in decoded_keys:
        if key in wanted:
            first.setdefault(key)
    return Score(len(intact), len(first), sum(key not in known for key in decoded_keys),
                 list(first) == [key for key in intact if key in first])


def assert_honest(result: Score) -> None:
    assert result.in_order
    assert result.intact - result.recovered <= PHANTOM_COVER * result.phantoms, result


def pymavlink_keys(stream: bytes, chunk_bytes: int = 256) -> list[tuple[int, int]]:
    """What pymavlink's parse_buffer recovers from the same stream (the baseline we replaced)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    keys = []
    for offset in range(0, len(stream), chunk_bytes):
        for message in parser.parse_buffer(stream[offset: offset + chunk_bytes]) or []:
            name = message.get_type()
            if name in ("OPTICAL_FLOW_RAD", "OPTICAL_FLOW"):
                keys.append((message.get_msgId(), message.time_usec))
            elif name == "HEARTBEAT":
                keys.append((0, message.custom_mode))
            elif name == "ATTITUDE":
                keys.append((30, message.time_boot_ms))
    return keys


# ---------------------------------------------------------------- CRC and single-frame rules


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 255))
def test_crc_matches_pymavlinks_x25(data: bytes, extra: int) -> None:
    assert x25_crc(data) == mavlink.x25crc(data).crc
    assert x25_crc(data, extra) == mavlink.x25crc(data + bytes((extra,))).crc


def test_crc_extra_comes_from_the_dialect() -> None:
    specs = dialect_specs()
    assert specs[106] == MessageSpec(mavlink.MAVLink_optical_flow_rad_message.crc_extra, 44)
    assert specs[100] == MessageSpec(175, 34) and specs[0].crc_extra == 50


def _one(version: str, kind: str = "rad", counter: int = 7) -> Built:
    return build(_encoders(), kind, version, counter, rng_value(random.Random(counter)))


def test_signed_v2_frame_decodes_and_is_counted() -> None:
    frame = _one("v2-signed")
    assert frame.data[2] == 0x01 and len(frame.data) == 10 + frame.data[1] + 2 + 13
    frames, framer = decode(frame.data + _one("v1", counter=8).data)
    assert [frame_key(f) for f in frames] == [(106, 7), (106, 8)] and frames[0].signed
    assert framer.stats.signed_frames == 1 and framer.stats.bytes_discarded == 0


def _with_incompat(data: bytes, flags: int) -> bytes:
    """The same v2 frame with other incompat_flags and a CRC that matches them."""
    body = bytearray(data[: len(data) - 2])
    body[2] = flags
    return bytes(body) + x25_crc(body[1:], _SPECS[int.from_bytes(body[7:10], "little")].crc_extra).to_bytes(2, "little")


def test_a_v2_frame_with_an_unknown_incompat_flag_is_refused_and_counted() -> None:
    frame = _one("v2")
    assert frame.data[2] == 0
    refused = _with_incompat(frame.data, 0x02)
    frames, framer = decode(refused + _one("v2", counter=9).data)
    assert [frame_key(f) for f in frames] == [(106, 9)]  # the next frame is still found
    assert framer.stats.incompat_refused == 1 and framer.stats.crc_errors == 0
    # the control: the same rewrite with the flags left at 0 is accepted, so the refusal is the flag's
    assert [frame_key(f) for f in decode(_with_incompat(frame.data, 0x00))[0]] == [(106, 7)]


def test_an_impossible_length_is_refused_without_waiting_for_it() -> None:
    framer = MavlinkFramer()
    framer.receive_data(bytes((0xFE, 200, 0, PX4FLOW_SYSID, PX4FLOW_COMPID, 106)))  # RAD is at most 44 bytes
    assert framer.frames() == [] and framer.stats.bad_lengths == 1 and framer.buffered_bytes == 0


def test_unknown_ids_are_hunted_through_not_skipped() -> None:
    specs = {msg_id: spec for msg_id, spec in dialect_specs().items() if msg_id != 30}  # ATTITUDE "unknown"
    framer = MavlinkFramer(specs)
    unknown = _one("v1", "attitude", counter=1).data
    frames, framer = decode(unknown + _one("v1", counter=2).data + unknown, framer=framer)
    assert [frame_key(f) for f in frames] == [(106, 2)]
    assert framer.stats.unknown_ids == 2 and framer.stats.bytes_discarded == 2 * len(unknown)


def test_truncated_v2_payloads_decode_to_the_v1_values() -> None:
    encoders = _encoders()
    zeros = lambda field: 0 if field != _F else 0.0  # noqa: E731 - every optional byte zero: maximal truncation
    for kind in ("rad", "flow"):
        v1, v2 = (build(encoders, kind, version, 5, zeros) for version in ("v1", "v2"))
        assert v2.data[1] < v1.data[1]
        samples = [Px4FlowDecoder(rad_timeout_s=-1.0).receive_data(b.data, 1.0) for b in (v1, v2)]
        assert samples[0] == samples[1]


@settings(max_examples=40, deadline=None)
@given(st.tuples(st.integers(0, 2**32 - 1), st.sampled_from([0, 20_000])),
       st.lists(st.floats(-1.0, 1.0, width=32), min_size=5, max_size=5),
       st.tuples(st.integers(0, 255), st.integers(0, 2**32 - 1), st.sampled_from([0.0, 1.25])))
def test_property_v1_v2_and_signed_give_the_same_samples(times: tuple[int, int], floats: list[float],
                                                         rest: tuple[int, int, float]) -> None:
    (t_us, dt_us), (ix, iy, gx, gy, gz), (quality, age_us, distance) = times, floats, rest
    message = mavlink.MAVLink_optical_flow_rad_message(t_us, 0, dt_us, ix, iy, gx, gy, gz, 0, quality, age_us, distance)
    encoders = _encoders()
    results = []
    for version in VERSIONS:
        decoder = Px4FlowDecoder()
        results.append(decoder.receive_data(message.pack(encoders[version], force_mavlink1=version == "v1"), 0.5))
        assert decoder.stats.rad_messages == 1
    assert results[0] == results[1] == results[2]


# ---------------------------------------------------------------- recovery: seeded, large


@pytest.mark.parametrize("condition", ["a", "b", "c"])
def test_seeded_recovery_is_at_least_99_9_percent(condition: str) -> None:
    rng = random.Random(f"px4flow-{condition}")
    frames = seeded_frames(rng, 5000)
    stream, intact, garbage = make_stream(rng, frames, condition)
    if condition == "a":
        assert 0.17 <= garbage / len(stream) <= 0.23 and 0.08 <= 1 - len(intact) / len(frames) <= 0.12
    decoded, _ = decode(stream, chunks=[64, 1, 300, 17])
    result = score([frame_key(f) for f in decoded], intact, frames)
    assert_honest(result)
    assert result.rate >= 0.999, result


def test_seeded_stream_through_the_px4flow_decoder_loses_no_flow_sample() -> None:
    rng = random.Random("px4flow-decoder")
    encoders = _encoders()
    frames = [build(encoders, "rad", rng.choice(VERSIONS), (i + 1) * 20_000, rng_value(rng)) for i in range(800)]
    stream, intact, _ = make_stream(rng, frames, "c")
    decoder = Px4FlowDecoder()
    samples = decoder.receive_data(stream, 0.0)
    result = score([(106, s.t_sensor_us) for s in samples], intact, frames)
    assert_honest(result)
    assert result.rate >= 0.999, result
    assert decoder.stats_dict()["crc_errors"] > 0 and decoder.stats_dict()["mavlink_receive_errors"] > 0


# ---------------------------------------------------------------- recovery and chunking: hypothesis


@settings(max_examples=40, deadline=None)
@given(frame_lists(), st.integers(0, 2**32), st.sampled_from(["a", "b", "c"]),
       st.lists(st.integers(1, 97), min_size=1, max_size=8))
def test_property_every_intact_frame_is_recovered_in_any_chunking(frames: list[Built], seed: int, condition: str,
                                                                 chunks: list[int]) -> None:
    stream, intact, _ = make_stream(random.Random(seed), frames, condition)
    whole, whole_framer = decode(stream)
    by_byte, byte_framer = decode(stream, chunks=[1])
    chunked, chunk_framer = decode(stream, chunks=chunks)
    assert whole == by_byte == chunked
    assert whole_framer.stats == byte_framer.stats == chunk_framer.stats
    assert_honest(score([frame_key(f) for f in whole], intact, frames))


@settings(max_examples=25, deadline=None)
@given(frame_lists(max_frames=12), st.integers(0, 2**32), st.lists(st.integers(1, 200), min_size=1, max_size=6))
def test_property_px4flow_decoder_is_chunking_independent(frames: list[Built], seed: int, chunks: list[int]) -> None:
    stream, _, _ = make_stream(random.Random(seed), frames, "c")
    stream = stream * 30  # longer than the framer's cap: the decoder must feed it in slices
    results = []
    for sizes in ([len(stream)], [1], chunks):
        decoder = Px4FlowDecoder(rad_timeout_s=-1.0)
        samples = []
        offset, i = 0, 0
        while offset < len(stream):
            samples += decoder.receive_data(stream[offset: offset + sizes[i % len(sizes)]], 0.0)
            offset += sizes[i % len(sizes)]
            i += 1
        results.append((samples, decoder.stats_dict()))
    assert results[0] == results[1] == results[2]
    assert results[0][1]["buffer_overflows"] == 0


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=3000), st.lists(st.integers(1, 700), min_size=1, max_size=5))
def test_property_garbage_never_raises_and_the_buffer_stays_capped(garbage: bytes, chunks: list[int]) -> None:
    cap = MAX_FRAME_BYTES
    framer = MavlinkFramer(max_buffered_bytes=cap)
    offset, i = 0, 0
    while offset < len(garbage):  # never drained until the end: only the cap bounds the buffer
        framer.receive_data(garbage[offset: offset + chunks[i % len(chunks)]])
        assert framer.buffered_bytes <= cap
        offset += chunks[i % len(chunks)]
        i += 1
    frames = framer.frames()
    framer.receive_data(_one("v1", counter=3).data)
    frames += framer.frames()
    assert [frame_key(f) for f in frames][-1:] == [(106, 3)]  # and the framer still works
    # every byte is accounted for: in a frame, discarded, or still waiting
    stats = framer.stats
    assert stats.bytes_received == stats.bytes_discarded + framer.buffered_bytes + sum(map(frame_bytes, frames))


def test_the_buffer_cap_is_refused_below_one_frame() -> None:
    with pytest.raises(ValueError, match="whole frame"):
        MavlinkFramer(max_buffered_bytes=MAX_FRAME_BYTES - 1)


def test_slotted_constructor_builds_the_same_frozen_object() -> None:
    new = slotted_constructor(FlowSample)
    args = (1, 2.0, "optical_flow_rad", (0.5, -0.5), 200, 0.02, 1.25, 15_000, True)
    fast, plain = new(*args), FlowSample(*args)
    assert fast == plain and hash(fast) == hash(plain) and repr(fast) == repr(plain)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.quality = 3  # type: ignore[misc]
    with pytest.raises(TypeError):
        new(*args[:-1])


def test_a_fake_header_announcing_255_bytes_does_not_hold_back_the_frame_behind_it() -> None:
    """Preemption: the real frame comes out when its own last byte is in, not 263 bytes later."""
    fake = bytes((0xFE, 255, 0, 1, 1, 131))  # ENCAPSULATED_DATA is 255 bytes long: a plausible header
    assert _SPECS[131].max_payload_bytes == 255
    frame = _one("v1")
    framer = MavlinkFramer()
    framer.receive_data(fake + frame.data)
    assert [frame_key(f) for f in framer.frames()] == [(106, 7)]
    assert framer.stats.preempted == 1 and framer.stats.bytes_discarded == len(fake) and framer.buffered_bytes == 0


def test_a_signature_cut_short_does_not_eat_the_next_frame() -> None:
    signed, following = _one("v2-signed"), _one("v1", counter=8)
    cut = signed.data[:-6]  # 7 of the 13 signature bytes
    frames, framer = decode(cut + following.data, chunks=[1])
    assert [frame_key(f) for f in frames] == [(106, 7), (106, 8)]
    assert framer.stats.signatures_cut == 1 and framer.stats.bytes_discarded == 0


def test_the_decoder_counts_what_it_does_not_use() -> None:
    encoders = _encoders()
    value = rng_value(random.Random(2))
    stream = b"".join(build(encoders, kind, "v2", i + 1, value).data
                      for i, kind in enumerate(("heartbeat", "attitude")))
    stranger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stream += mavlink.MAVLink_optical_flow_rad_message(1, 0, 20_000, 0, 0, 0, 0, 0, 0, 0, 0, 1.0).pack(stranger)
    decoder = Px4FlowDecoder()
    assert decoder.receive_data(stream, 0.0) == []
    stats = decoder.stats_dict()
    assert (stats["heartbeats"], stats["other_messages"], stats["foreign_messages"], stats["frames"]) == (1, 1, 1, 3)


def test_payload_layouts_match_pymavlink() -> None:
    """The decoder unpacks with pymavlink's own layouts; MAVLink 2 payloads are their prefixes."""
    for cls in (mavlink.MAVLink_optical_flow_rad_message, mavlink.MAVLink_optical_flow_message):
        assert struct.calcsize(cls.unpacker.format) == _SPECS[cls.id].max_payload_bytes
