"""FC codec throughput against pymavlink's parser on the same byte volume.

Both decoders get the same number of bytes in the same chunk size (a serial read's worth), ours as
IMU frames (24 B), pymavlink's as RAW_IMU messages in MAVLink 1 framing (34 B), the closest
comparable message. Each is run REPEATS times, interleaved, and the medians are compared.
"""

from __future__ import annotations

import time

from companiond.bench.pairing import paired_medians
from drivers.fc.protocol import FC_TO_COMPANION, NEED_DATA, FcEncoder, FrameDecoder

FRAMES = 20_000
CHUNK_BYTES = 256
REPEATS = 7
TARGETS = {"fc_decode_frames_per_s": (">=", 50_000.0), "fc_decode_vs_pymavlink": (">=", 1.0)}


def _fc_stream() -> bytes:
    encoder = FcEncoder()
    return b"".join(
        encoder.imu(i * 2000, (0.12 * (i % 7), -0.05, -9.81), (0.01, -0.02 * (i % 3), 0.003))
        for i in range(FRAMES)
    )


def _mavlink_stream(volume: int) -> bytes:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)
    frames = []
    total = 0
    i = 0
    while total < volume:
        message = common.MAVLink_raw_imu_message(i * 2000, i % 100, -50, -4000, 3, -6, 1, 0, 0, 0)
        frame = message.pack(mav, force_mavlink1=True)
        frames.append(frame)
        total += len(frame)
        i += 1
    return b"".join(frames)[:volume]


def _time_fc(stream: bytes) -> float:
    decoder = FrameDecoder(FC_TO_COMPANION)
    next_event = decoder.next_event
    started = time.perf_counter()
    for offset in range(0, len(stream), CHUNK_BYTES):
        decoder.receive_data(stream[offset: offset + CHUNK_BYTES], 0.0)
        while next_event() is not NEED_DATA:
            pass
    elapsed = time.perf_counter() - started
    assert decoder.stats.frames == FRAMES and decoder.stats.crc_errors == 0
    return decoder.stats.frames / elapsed


def _time_mavlink(stream: bytes) -> float:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)
    mav.robust_parsing = True
    messages = 0
    started = time.perf_counter()
    for offset in range(0, len(stream), CHUNK_BYTES):
        parsed = mav.parse_buffer(stream[offset: offset + CHUNK_BYTES])
        if parsed:
            messages += len(parsed)
    elapsed = time.perf_counter() - started
    return messages / elapsed


def run() -> dict[str, float]:
    fc_stream = _fc_stream()
    mav_stream = _mavlink_stream(len(fc_stream))
    fc_rate, mav_rate = paired_medians(lambda: _time_fc(fc_stream), lambda: _time_mavlink(mav_stream), REPEATS)
    return {
        "fc_decode_frames_per_s": fc_rate,
        "pymavlink_decode_msgs_per_s": mav_rate,
        "fc_decode_vs_pymavlink": fc_rate / mav_rate,
    }
