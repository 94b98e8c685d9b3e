"""PX4Flow decoding throughput: our framer + struct decoder against pymavlink's parser, same bytes.

The stream is what the PX4Flow sends: OPTICAL_FLOW_RAD in MAVLink 1 framing from sysid 81 /
compid 50, written by pymavlink's own encoder. Ours runs the whole Px4FlowDecoder path (framing,
CRC, payload unpack, validity rules, FlowSample); pymavlink's `parse_buffer` only frames and
builds message objects, so the ratio is conservative. Both get the same chunk size (a serial
read's worth), REPEATS interleaved runs each, and the medians are compared.
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mavlink

from companiond.bench.pairing import paired_medians
from drivers.px4flow.codec import PX4FLOW_COMPID, PX4FLOW_SYSID, Px4FlowDecoder

FRAMES = 20_000
CHUNK_BYTES = 256
REPEATS = 7
TARGETS = {"px4flow_decode_vs_pymavlink": (">=", 1.0)}


def _stream() -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=PX4FLOW_SYSID, srcComponent=PX4FLOW_COMPID)
    frames = []
    for i in range(FRAMES):
        mav.seq = i % 256
        message = mavlink.MAVLink_optical_flow_rad_message(
            (i + 1) * 20_000, 0, 20_000, 0.001 * (i % 13), -0.002 * (i % 7), 0.0005, -0.0004, 0.0001, 3500,
            150 + i % 100, 5_000 + i % 90_000, 0.5 + 0.001 * (i % 1000))
        frames.append(message.pack(mav, force_mavlink1=True))
    return b"".join(frames)


def _time_ours(stream: bytes) -> float:
    decoder = Px4FlowDecoder()
    receive = decoder.receive_data
    samples = 0
    started = time.perf_counter()
    for offset in range(0, len(stream), CHUNK_BYTES):
        samples += len(receive(stream[offset: offset + CHUNK_BYTES], 0.0))
    elapsed = time.perf_counter() - started
    if samples != FRAMES or decoder.stats.parse_errors:
        raise RuntimeError(f"px4flow bench decoded {samples} of {FRAMES} frames: {decoder.stats_dict()}")
    return samples / elapsed


def _time_pymavlink(stream: bytes) -> float:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    parse = parser.parse_buffer
    messages = 0
    started = time.perf_counter()
    for offset in range(0, len(stream), CHUNK_BYTES):
        parsed = parse(stream[offset: offset + CHUNK_BYTES])
        if parsed:
            messages += len(parsed)
    elapsed = time.perf_counter() - started
    if messages != FRAMES:
        raise RuntimeError(f"pymavlink bench parsed {messages} of {FRAMES} frames")
    return messages / elapsed


def run() -> dict[str, float]:
    stream = _stream()
    ours_rate, theirs_rate = paired_medians(lambda: _time_ours(stream), lambda: _time_pymavlink(stream), REPEATS)
    return {
        "px4flow_decode_msgs_per_s": ours_rate,
        "pymavlink_parse_msgs_per_s": theirs_rate,
        "px4flow_decode_vs_pymavlink": ours_rate / theirs_rate,
    }
