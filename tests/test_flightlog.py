"""The flight log: exact round trips, order, truncation at any byte, kill -9, rotation, clean-up, drops, errors.

The truncation oracle is mcap's own seeking reader on the complete file (chunk offsets from its
summary, messages per chunk from its chunk parser): the reader under test must return exactly the
messages of the chunks that end before the cut, whatever the cut.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from companiond.flightlog import (
    FlightLogError,
    FlightLogFormatError,
    FlightLogSettings,
    FlightLogWriter,
    LogReader,
    decode_json,
    encode_json,
    export_csv,
    format_summary,
    list_runs,
    main_export,
    main_info,
    read_config,
    read_messages,
    run_files,
    scan,
    summary,
)
from companiond.flightlog import schemas as fmt

REPO = Path(__file__).resolve().parent.parent
T0_NS = 1_714_564_800_000_000_000  # 2024-05-01T12:00:00Z
SCHEMA = {"type": "object"}


def _settings(tmp_path: Path, **overrides: Any) -> FlightLogSettings:
    values: dict[str, Any] = {"directory": str(tmp_path / "log"), "chunk_bytes": 4096, "flush_period_s": 0.05,
                              "retry_period_s": 0.05}
    values.update(overrides)
    return FlightLogSettings(**values)


def _same(a: Any, b: Any) -> bool:
    """Equal with floats compared bit for bit (any NaN equals any NaN) and types compared too."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _strict_json(data: bytes) -> Any:
    def refuse(token: str) -> Any:
        raise AssertionError(f"non-standard JSON token {token} (Foxglove would reject the message)")

    return json.loads(data, parse_constant=refuse)


# ---------------------------------------------------------------------------------------------- JSON

TRICKY = {
    "nan": math.nan, "inf": math.inf, "ninf": -math.inf, "negzero": -0.0, "subnormal": 1e-320, "tiny": 5e-324,
    "max": 1.7976931348623157e308, "third": 1 / 3, "big": 2**80, "nbig": -(2**70) - 1, "zero": 0,
    "strings": ["NaN", "~NaN", "Infinity", "-Infinity", "~~-Infinity", "~", "nan", "xNaN", "é\u2603\n\"q\""],
    "nested": {"list": [math.nan, [math.inf, {"deep": -0.0}]], "empty": {}, "none": None, "flag": True},
}


def test_json_encoding_is_exact_and_strict() -> None:
    data = encode_json(TRICKY)
    _strict_json(data)
    assert _same(decode_json(data), TRICKY)
    assert b'"NaN"' in data and b'"Infinity"' in data and b'"-Infinity"' in data
    # numpy values and tuples become plain JSON values
    converted = decode_json(encode_json({"f32": np.float32(1.5), "i64": np.int64(-3), "arr": np.array([1.0, np.nan]),
                                         "tup": (1, 2), "f64": np.float64(0.1), "b": np.bool_(True)}))
    assert _same(converted, {"f32": 1.5, "i64": -3, "arr": [1.0, math.nan], "tup": [1, 2], "f64": 0.1, "b": True})
    with pytest.raises(TypeError):
        encode_json({"x": object()})
    with pytest.raises(TypeError):
        encode_json([1, 2])  # type: ignore[arg-type]
    cycle: dict[str, Any] = {}
    cycle["self"] = cycle
    with pytest.raises(ValueError):
        encode_json(cycle)


_scalars = (st.none() | st.booleans() | st.integers() | st.floats()
            | st.sampled_from(["NaN", "~NaN", "Infinity", "-Infinity", "~-Infinity", "~~Infinity", "~", "-"])
            | st.text(alphabet="~NaIfinty-x\u00e9\"\\", max_size=12))
_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=24)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(max_size=6), _values, max_size=6))
def test_json_round_trip_property(payload: dict[str, Any]) -> None:
    data = encode_json(payload)
    _strict_json(data)
    assert _same(decode_json(data), payload)


# ---------------------------------------------------------------------------------------------- writer basics


def test_round_trip_json_and_images_through_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    depth = rng.integers(0, 65536, (240, 320), dtype=np.uint16)
    depth[0, :3] = (0, 1, 65535)
    depth.flags.writeable = False
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    writable = rng.integers(0, 65536, (6, 8), dtype=np.uint16)
    expected_writable = writable.copy()
    big_endian = rng.integers(0, 65536, (5, 7)).astype(">u2")
    strided = np.asarray(rng.integers(0, 65536, (6, 10), dtype=np.uint16))[:, ::2]
    with FlightLogWriter(_settings(tmp_path), clock_wall_ns=lambda: T0_NS) as writer:
        writer.register_json("/state", "companiond.State", SCHEMA)
        writer.write("/state", T0_NS, TRICKY)
        writer.write_image("/depth", T0_NS + 1, depth, "camera_depth", 12_345_678_901)
        writer.write_image("/rgb", T0_NS + 2, rgb, "camera_rgb", 5)
        writer.write_image("/depth", T0_NS + 3, writable, "camera_depth", 6)
        writable[:] = 0  # the writer copied the writeable array: this must not reach the file
        writer.write_image("/depth", T0_NS + 4, big_endian, "camera_depth", 7)
        writer.write_image("/depth", T0_NS + 5, strided, "camera_depth", 8)
    path = writer.paths()[0]
    assert os.path.basename(path) == "companiond-20240501T120000Z-000.mcap"
    messages = list(read_messages(path))
    assert [m.topic for m in messages] == ["/state", "/depth", "/rgb", "/depth", "/depth", "/depth"]
    assert _same(messages[0].payload, TRICKY) and messages[0].image is None
    assert messages[0].schema_name == "companiond.State"
    for message, image in zip(messages[1:], (depth, rgb, expected_writable, big_endian, strided), strict=True):
        assert message.image is not None and message.image.dtype == (np.uint16 if image.ndim == 2 else np.uint8)
        assert np.array_equal(message.image, image) and not message.image.flags.writeable
    depth_message = messages[1]
    assert depth_message.payload == {"timestamp": {"sec": 12, "nsec": 345_678_901}, "frame_id": "camera_depth",
                                     "width": 320, "height": 240, "encoding": "16UC1", "step": 640}
    assert depth_message.image_timestamp_ns == 12_345_678_901 and depth_message.schema_name == "foxglove.RawImage"
    assert messages[2].payload["encoding"] == "rgb8" and messages[2].payload["step"] == 64 * 3
    # what Foxglove sees: protobuf RawImage channels (a FileDescriptorSet schema), strict JSON messages
    with open(path, "rb") as handle:
        reader = make_reader(handle, validate_crcs=True)
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}  # type: ignore[union-attr]
        assert schemas["foxglove.RawImage"].encoding == "protobuf"
        assert schemas["foxglove.RawImage"].data == fmt.RAW_IMAGE_DESCRIPTOR
        assert schemas["companiond.State"].encoding == "jsonschema"
        stamps = [12_345_678_901, 5, 6, 7, 8]
        images = iter(zip((depth, rgb, expected_writable, big_endian, strided), stamps, strict=True))
        for schema, channel, message in reader.iter_messages():
            if channel.topic == "/state":
                assert channel.message_encoding == "json"
                _strict_json(message.data)
            else:
                assert channel.message_encoding == "protobuf" and schema is not None
                assert schema.name == "foxglove.RawImage"
                image, stamp = next(images)
                frame_id = "camera_rgb" if channel.topic == "/rgb" else "camera_depth"
                assert message.data == fmt.encode_raw_image(image, frame_id, stamp)


# ---------------------------------------------------------------------------------------------- images: protobuf


def _image_cases() -> list[tuple[np.ndarray, str, int]]:
    rng = np.random.default_rng(21)
    return [(rng.integers(0, 65536, (240, 320), dtype=np.uint16), "camera_depth", 12_345_678_901),
            (rng.integers(0, 256, (5, 7, 3), dtype=np.uint8), "camera_rgb", 5),
            (rng.integers(0, 65536, (3, 4)).astype(">u2"), "", 0),  # big-endian in: little-endian out
            (np.full((1, 1), 65535, np.uint16), "é\u2603", 2**64 - 1),
            (np.zeros((2, 3), np.uint16), "c", 999_999_999)]


def test_raw_image_round_trip_and_layout() -> None:
    for image, frame_id, stamp in _image_cases():
        data = fmt.encode_raw_image(image, frame_id, stamp)
        header, pixels = fmt.decode_raw_image(data)
        components = 3 if image.ndim == 3 else 1
        assert header == {"timestamp": {"sec": stamp // 10**9, "nsec": stamp % 10**9}, "frame_id": frame_id,
                          "width": image.shape[1], "height": image.shape[0],
                          "encoding": "rgb8" if components == 3 else "16UC1",
                          "step": image.shape[1] * components * image.dtype.itemsize}
        assert pixels is not None and np.array_equal(pixels, image) and not pixels.flags.writeable
        assert pixels.dtype == (np.dtype("u1") if components == 3 else np.dtype("<u2"))
        assert fmt.decode_raw_image(data, pixels=False) == (header, None)
    depth = _image_cases()[0][0]
    data = fmt.encode_raw_image(depth, "camera_depth", 12_345_678_901)
    head = data[:-len("camera_depth") - 2]
    assert head.endswith(depth.tobytes()) and len(data) - depth.nbytes == 50  # framing, the raw pixels, frame_id
    assert fmt.decode_raw_image(data)[1].base is not None  # type: ignore[union-attr]  # a view, not a copy


def test_raw_image_decoder_follows_protobuf_rules() -> None:
    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    data = fmt.encode_raw_image(image, "a", 7)
    # concatenated messages merge: scalars last-wins, the timestamp message merges field by field
    later = fmt.encode_raw_image(np.full((2, 2), 9, np.uint16), "b", 3 * 10**9)
    header, pixels = fmt.decode_raw_image(data + later)
    assert header["frame_id"] == "b" and header["timestamp"] == {"sec": 3, "nsec": 7} and header["width"] == 2
    assert pixels is not None and np.array_equal(pixels, np.full((2, 2), 9))
    # unknown fields of every wire type are skipped
    unknown = b"\x40\x96\x01" + b"\x49" + bytes(8) + b"\x52\x02hi" + b"\x5d" + bytes(4)
    header, pixels = fmt.decode_raw_image(unknown + data)
    assert pixels is not None and np.array_equal(pixels, image)
    # padded rows (another writer's step) are honoured
    padded = np.zeros((3, 6), np.uint16)
    padded[:, :4] = image
    custom = bytearray(fmt.encode_raw_image(padded, "a", 7))
    width_at = custom.index(b"\x15") + 1
    custom[width_at:width_at + 4] = struct.pack("<I", 4)
    header, pixels = fmt.decode_raw_image(bytes(custom))
    assert header["step"] == 12 and pixels is not None and np.array_equal(pixels, image)
    # negative int64 seconds and int32 nanos (10-byte varints)
    stamp = b"\x08" + b"\xff" * 9 + b"\x01" + b"\x10" + b"\xfe" + b"\xff" * 8 + b"\x01"
    header, _ = fmt.decode_raw_image(data + b"\x0a" + bytes([len(stamp)]) + stamp)
    assert header["timestamp"] == {"sec": -1, "nsec": -2}
    for bad in (data[:-4], data[:10], b"\x0f", b"\x15\x01", b"\x10\x01" + data,  # truncated, wire type 7,
                b"\xff" * 11, b"\x22\x01\xff"):  # width as varint, an over-long varint, non-UTF-8 encoding
        with pytest.raises(ValueError):
            fmt.decode_raw_image(bad)
    with pytest.raises(ValueError, match="unsupported RawImage encoding"):
        fmt.decode_raw_image(bytes(custom).replace(b"16UC1", b"32FC1"))
    assert fmt.decode_raw_image(b"", pixels=False) == ({"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "",
                                                        "width": 0, "height": 0, "encoding": "", "step": 0}, None)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_raw_image_decoder_survives_garbage(data: bytes) -> None:
    image = np.arange(6, dtype=np.uint16).reshape(2, 3)
    valid = fmt.encode_raw_image(image, "c", 1)
    for candidate in (data, valid[:len(data)], data + valid, valid + data):
        try:
            fmt.decode_raw_image(candidate)
        except ValueError:
            pass


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.booleans(), st.text(max_size=8), st.integers(0, 2**64 - 1),
       st.integers(0, 2**32 - 1))
def test_raw_image_round_trip_property(height: int, width: int, rgb: bool, frame_id: str, stamp: int,
                                       seed: int) -> None:
    rng = np.random.default_rng(seed)
    image = (rng.integers(0, 256, (height, width, 3), dtype=np.uint8) if rgb
             else rng.integers(0, 65536, (height, width), dtype=np.uint16))
    header, pixels = fmt.decode_raw_image(fmt.encode_raw_image(image, frame_id, stamp))
    assert pixels is not None and np.array_equal(pixels, image) and header["frame_id"] == frame_id
    assert header["timestamp"]["sec"] * 10**9 + header["timestamp"]["nsec"] == stamp


def test_raw_image_matches_the_protobuf_library() -> None:
    """Our hand-written protobuf against the real library: the descriptor, our bytes parsed by it, its bytes by us."""
    raw_image_pb2 = pytest.importorskip("foxglove_schemas_protobuf.RawImage_pb2")
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

    # the embedded FileDescriptorSet describes the same message as the library's RawImage
    embedded = descriptor_pb2.FileDescriptorSet.FromString(fmt.RAW_IMAGE_DESCRIPTOR)
    assert [f.name for f in embedded.file] == ["google/protobuf/timestamp.proto", "foxglove/RawImage.proto"]
    library = descriptor_pb2.FileDescriptorProto()
    raw_image_pb2.DESCRIPTOR.CopyToProto(library)
    assert embedded.file[1].message_type[0] == library.message_type[0]
    fields = {f.name: (f.number, f.type) for f in embedded.file[1].message_type[0].field}
    fd = descriptor_pb2.FieldDescriptorProto
    assert fields == {"timestamp": (1, fd.TYPE_MESSAGE), "frame_id": (7, fd.TYPE_STRING),
                      "width": (2, fd.TYPE_FIXED32), "height": (3, fd.TYPE_FIXED32), "encoding": (4, fd.TYPE_STRING),
                      "step": (5, fd.TYPE_FIXED32), "data": (6, fd.TYPE_BYTES)}  # no is_bigendian
    stamp_fields = {f.name: (f.number, f.type) for f in embedded.file[0].message_type[0].field}
    assert stamp_fields == {"seconds": (1, fd.TYPE_INT64), "nanos": (2, fd.TYPE_INT32)}
    # a message class built from the embedded descriptor alone (what Foxglove does with the schema)
    pool = descriptor_pool.DescriptorPool()
    for file in embedded.file:
        pool.Add(file)
    from_schema = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.RawImage"))

    for image, frame_id, stamp in _image_cases():
        if stamp >= 2**63:
            stamp = 2**63 - 1  # int64 seconds: the library refuses more; ours are from a clock
        ours = fmt.encode_raw_image(image, frame_id, stamp)
        for parse in (raw_image_pb2.RawImage.FromString, from_schema.FromString):
            parsed = parse(ours)
            assert (parsed.timestamp.seconds, parsed.timestamp.nanos) == divmod(stamp, 10**9)
            assert (parsed.frame_id, parsed.width, parsed.height) == (frame_id, image.shape[1], image.shape[0])
            assert parsed.encoding == ("rgb8" if image.ndim == 3 else "16UC1")
            assert parsed.step == image.shape[1] * (3 if image.ndim == 3 else 2)
            assert parsed.data == np.ascontiguousarray(image, dtype="<u2" if image.ndim == 2 else "u1").tobytes()
        theirs = raw_image_pb2.RawImage(
            timestamp=timestamp_pb2.Timestamp(seconds=stamp // 10**9, nanos=stamp % 10**9), frame_id=frame_id,
            width=image.shape[1], height=image.shape[0], encoding="rgb8" if image.ndim == 3 else "16UC1",
            step=image.shape[1] * (3 if image.ndim == 3 else 2),
            data=np.ascontiguousarray(image, dtype="<u2" if image.ndim == 2 else "u1").tobytes())
        serialized = theirs.SerializeToString()
        assert serialized == ours  # field order and left-out defaults as the library's
        header, pixels = fmt.decode_raw_image(serialized)
        assert header["frame_id"] == frame_id and pixels is not None and np.array_equal(pixels, image)
    # the library's own defaults: no timestamp, no frame_id, padded rows
    padded = raw_image_pb2.RawImage(width=2, height=2, encoding="16UC1", step=6,
                                    data=struct.pack("<6H", 1, 2, 0xFFFF, 3, 4, 0xFFFF)).SerializeToString()
    header, pixels = fmt.decode_raw_image(padded)
    assert header["timestamp"] == {"sec": 0, "nsec": 0} and header["frame_id"] == ""
    assert pixels is not None and pixels.tolist() == [[1, 2], [3, 4]]


def test_format_1_files_json_base64_images_still_read(tmp_path: Path) -> None:
    """A file as format 1 wrote it (mcap's Writer, JSON RawImage with base64 data) reads as before."""
    import base64

    from mcap.writer import Writer

    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    path = tmp_path / "companiond-20240501T120000Z-000.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        image_schema = writer.register_schema("foxglove.RawImage", "jsonschema", b'{"type":"object"}')
        state_schema = writer.register_schema("State", "jsonschema", b'{"type":"object"}')
        depth_channel = writer.register_channel("/depth", "json", image_schema)
        state_channel = writer.register_channel("/state", "json", state_schema)
        for index, (image, encoding, step) in enumerate(((depth, "16UC1", 8), (rgb, "rgb8", 9))):
            payload = {"timestamp": {"sec": 1, "nsec": index}, "frame_id": "cam", "width": image.shape[1],
                       "height": image.shape[0], "encoding": encoding, "step": step,
                       "data": base64.b64encode(image.tobytes()).decode()}
            writer.add_message(depth_channel, T0_NS + index, json.dumps(payload).encode(), T0_NS + index, index + 1)
        writer.add_message(state_channel, T0_NS + 5, encode_json({"nan": math.nan}), T0_NS + 5, 3)
        writer.finish()
    messages = list(read_messages(path))
    assert [m.topic for m in messages] == ["/depth", "/depth", "/state"]
    assert np.array_equal(messages[0].image, depth) and np.array_equal(messages[1].image, rgb)  # type: ignore[arg-type]
    assert messages[1].payload == {"timestamp": {"sec": 1, "nsec": 1}, "frame_id": "cam", "width": 3, "height": 2,
                                   "encoding": "rgb8", "step": 9}
    assert messages[0].image_timestamp_ns == 1_000_000_000 and math.isnan(messages[2].payload["nan"])


# ---------------------------------------------------------------------------------------------- compression


def _compression_cases() -> list[tuple[str, int]]:
    return [("zstd", 1), ("zstd", 3), ("zstd", 19), ("lz4", 1), ("none", 1)]


@pytest.mark.parametrize(("compression", "level"), _compression_cases())
def test_each_compression_reads_back_through_both_readers(tmp_path: Path, compression: str, level: int) -> None:
    if compression == "lz4":
        pytest.importorskip("lz4.frame")
    import zlib

    import zstandard

    rng = np.random.default_rng(13)
    ramp = np.add.outer(np.arange(96), np.arange(128)) * 10 + 1000
    frames = [(ramp + rng.integers(0, 40, ramp.shape)).astype(np.uint16) for _ in range(12)]  # 24 kB: streamed
    frames[3] = frames[3][:20, :30].copy()  # and a small one, joined with its neighbours
    payloads = [{"i": i, "v": rng.normal(size=4).tolist(), "nan": math.nan} for i in range(300)]
    written: list[tuple[str, int, bytes]] = []
    s = _settings(tmp_path, compression=compression, compression_level=level, chunk_bytes=64 * 1024)
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS) as writer:
        writer.attach_config("c = 1\n")
        writer.register_json("/state", "State", SCHEMA)
        for i, payload in enumerate(payloads):
            writer.write("/state", T0_NS + i * 1000, payload)
            written.append(("/state", T0_NS + i * 1000, encode_json(payload)))
            if i % 25 == 0:
                frame = frames[i // 25]
                writer.write_image("/depth", T0_NS + i * 1000, frame, "cam", i)
                written.append(("/depth", T0_NS + i * 1000, fmt.encode_raw_image(frame, "cam", i)))
    (path,) = writer.paths()
    data = Path(path).read_bytes()
    ours = list(read_messages(path))
    assert [(m.topic, m.log_time_ns) for m in ours] == [(topic, t) for topic, t, _ in written]
    assert [m.sequence for m in ours] == list(range(1, len(written) + 1))
    assert all(np.array_equal(m.image, frames[i]) for i, m in enumerate(m for m in ours if m.topic == "/depth"))
    assert all(_same(m.payload, p) for m, p in zip((m for m in ours if m.topic == "/state"), payloads, strict=True))
    # mcap's seeking reader (summary, chunk indexes, CRCs validated) and its streaming reader
    with open(path, "rb") as handle:
        reader = make_reader(handle, validate_crcs=True)
        theirs = [(channel.topic, message.log_time, message.data) for _, channel, message in reader.iter_messages()]
        summary_ = reader.get_summary()
        assert summary_ is not None and summary_.statistics is not None
        assert summary_.statistics.message_count == len(written) and summary_.statistics.chunk_count > 3
        statistics = summary_.statistics
        assert (statistics.message_start_time, statistics.message_end_time) == (T0_NS, T0_NS + 299_000)
        assert sorted(summary_.statistics.channel_message_counts.values()) == [12, 300]
        assert {index.compression for index in summary_.chunk_indexes} == {"" if compression == "none" else compression}
        assert [a.name for a in reader.iter_attachments()] == ["config.toml"]
        assert [m.name for m in reader.iter_metadata()] == ["companiond.flight_log"]
    assert theirs == written
    streamed = [r for r in StreamReader(io.BytesIO(data), validate_crcs=True, emit_chunks=True).records]
    chunks = [r for r in streamed if isinstance(r, Chunk)]
    assert sum(sum(isinstance(r, Message) for r in breakup_chunk(c, validate_crc=True)) for c in chunks) == len(written)
    if compression == "zstd":  # the level is the one asked for: sizes as zstd gives at it, not at another
        other = 19 if level != 19 else 1
        stored = sum(len(chunk.data) for chunk in chunks)
        records = [zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size) for c in chunks]
        expected, otherwise = (sum(len(zstandard.ZstdCompressor(level=lv).compress(r)) for r in records)
                               for lv in (level, other))
        assert abs(stored - expected) < 0.02 * expected < abs(stored - otherwise), (stored, expected, otherwise)
    # the footer's summary CRC covers the summary and the footer's own first fields
    summary_start, _summary_offset_start, crc = struct.unpack_from("<QQI", data, len(data) - 8 - 20)
    assert crc == zlib.crc32(data[summary_start:len(data) - 8 - 4])


def test_compression_settings_are_validated(tmp_path: Path) -> None:
    for bad in (0, 23, True, 1.5):
        with pytest.raises(ValueError, match="compression_level"):
            FlightLogSettings(directory="x", compression_level=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="compression must be"):
        FlightLogSettings(directory="x", compression="gzip")  # type: ignore[arg-type]
    assert FlightLogSettings(directory="x").compression_level == 1


def test_lz4_without_its_package_is_a_local_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("lz4.frame")
    with FlightLogWriter(_settings(tmp_path, compression="lz4"), name_prefix="lz4") as writer:
        writer.register_json("/a", "A", SCHEMA)
        writer.write("/a", 1, {"x": 1})
    monkeypatch.setitem(sys.modules, "lz4.frame", None)  # as if the package were not installed
    with pytest.raises(FlightLogError, match="needs the lz4 package"):
        FlightLogWriter(_settings(tmp_path, compression="lz4"))
    with pytest.raises(ImportError, match="needs the lz4 package"):
        list(read_messages(writer.paths()))


def test_invalid_writes_raise_locally(tmp_path: Path) -> None:
    with FlightLogWriter(_settings(tmp_path)) as writer:
        with pytest.raises(ValueError, match="not registered"):
            writer.write("/nope", 1, {})
        writer.register_json("/a", "A", SCHEMA)
        writer.register_json("/a", "A", SCHEMA)  # the same again: fine
        with pytest.raises(ValueError, match="already registered"):
            writer.register_json("/a", "B", SCHEMA)
        with pytest.raises(TypeError):
            writer.write("/a", 1.5, {})  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            writer.write("/a", -1, {})
        with pytest.raises(TypeError):
            writer.write("/a", 1, {"x": {1, 2}})
        with pytest.raises(ValueError, match="registered for JSON"):
            writer.write_image("/a", 1, np.zeros((2, 2), np.uint16), "c", 0)
        for bad in (np.zeros((2, 2), np.float32), np.zeros((2, 2, 4), np.uint8), np.zeros((0, 3), np.uint16)):
            with pytest.raises(ValueError):
                writer.write_image("/img", 1, bad, "c", 0)
        with pytest.raises(ValueError, match="UTF-8"):
            writer.write_image("/img", 1, np.zeros((2, 2), np.uint16), "bad\ud800", 0)
        writer.write_image("/img", 1, np.zeros((2, 2), np.uint16), "c", 0)
        with pytest.raises(ValueError, match="not registered for JSON"):
            writer.write("/img", 1, {})
        assert writer.stats().messages_enqueued == 1


def test_order_and_sequence_across_topics_and_threads(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    topics = ["/imu", "/flow", "/cmd"]
    written = []
    with FlightLogWriter(_settings(tmp_path, chunk_bytes=2048)) as writer:
        for topic in topics:
            writer.register_json(topic, topic.strip("/"), SCHEMA)
        for i in range(600):  # log times deliberately out of order: file order is enqueue order
            topic = topics[int(rng.integers(3))]
            t = T0_NS + int(rng.integers(0, 10**9))
            writer.write(topic, t, {"i": i})
            written.append((topic, t, i))
            if i == 300:
                writer.write_image("/depth", t, np.full((4, 4), i, np.uint16), "c", t)
                written.append(("/depth", t, -1))

        def burst(name: str) -> None:
            for k in range(200):
                writer.write("/cmd", T0_NS, {"thread": name, "k": k})

        threads = [threading.Thread(target=burst, args=(f"t{n}",)) for n in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    messages = list(read_messages(writer.paths()))
    head = messages[:len(written)]
    assert [(m.topic, m.log_time_ns, m.payload.get("i", -1)) for m in head] == written
    sequences = [m.sequence for m in messages]
    assert sequences == list(range(1, len(written) + 801))
    for name in ("t0", "t1", "t2", "t3"):  # each thread's own order survives the interleaving
        assert [m.payload["k"] for m in messages if m.payload.get("thread") == name] == list(range(200))


def test_names_and_stamps(tmp_path: Path) -> None:
    s = _settings(tmp_path)
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS + 999_999_999) as first:
        pass
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS) as second:  # same second: the next free one
        pass
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS, name_prefix="bench-rig_2") as third:
        pass
    assert [os.path.basename(p) for p in first.paths() + second.paths() + third.paths()] == [
        "companiond-20240501T120000Z-000.mcap", "companiond-20240501T120001Z-000.mcap",
        "bench-rig_2-20240501T120000Z-000.mcap"]
    parsed = fmt.parse_file_name("bench-rig_2-20240501T120000Z-012.mcap")
    assert parsed == fmt.LogFileName("bench-rig_2", "20240501T120000Z", 12)
    assert fmt.parse_file_name("companiond-20240501T120000Z-000.mcap.tmp") is None
    with pytest.raises(ValueError):
        FlightLogWriter(s, name_prefix="../evil")
    assert [run.stamp for run in list_runs(s.directory, prefix="companiond")] == ["20240501T120000Z",
                                                                                  "20240501T120001Z"]


def test_construction_errors_name_the_directory(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(FlightLogError, match=str(blocker / "sub")):
        FlightLogWriter(FlightLogSettings(directory=str(blocker / "sub")))

    def refuse(path: str) -> BinaryIO:
        raise PermissionError(13, "Permission denied", path)

    with pytest.raises(FlightLogError, match="Permission denied"):
        FlightLogWriter(_settings(tmp_path), open_file=refuse)
    with pytest.raises(ValueError, match="max_total_bytes"):
        FlightLogSettings(directory="x", max_file_bytes=10 * 4096, max_total_bytes=4096, chunk_bytes=4096)


def test_close_is_idempotent_and_async(tmp_path: Path) -> None:
    async def fly() -> FlightLogWriter:
        async with FlightLogWriter(_settings(tmp_path)) as writer:
            writer.register_json("/a", "A", SCHEMA)
            writer.write("/a", 1, {"x": 1})
        return writer

    writer = asyncio.run(fly())
    writer.write("/a", 2, {"x": 2})  # after close: ignored, counted, never raises
    assert writer.close() and writer.flush()
    stats = writer.stats()
    assert (stats.messages_written, stats.messages_dropped_closed, stats.current_file) == (1, 1, None)
    assert scan(writer.paths()[0]).truncated is False


# ---------------------------------------------------------------------------------------------- truncation


def _write_reference_log(tmp_path: Path, compression: str) -> tuple[str, list[tuple[str, int, int]]]:
    """A log of many small chunks (JSON and small images) and the (topic, log_time, sequence) written."""
    rng = np.random.default_rng(11)
    written = []
    with FlightLogWriter(_settings(tmp_path, chunk_bytes=1024, compression=compression, flush_period_s=10.0),
                         name_prefix=f"trunc-{compression}") as writer:
        writer.attach_config("[log]\nlevel = 'info'\n")
        writer.register_json("/imu", "Imu", SCHEMA)
        for i in range(240):
            t = T0_NS + i * 2_000_000
            writer.write("/imu", t, {"gyro": rng.normal(size=3).tolist(), "i": i, "nan": math.nan})
            written.append(("/imu", t))
            if i % 30 == 0:
                writer.write_image("/depth", t, rng.integers(0, 4000, (6, 8), dtype=np.uint16), "c", t)
                written.append(("/depth", t))
    return writer.paths()[0], [(topic, t, seq) for seq, (topic, t) in enumerate(written, start=1)]


def _chunk_ends(data: bytes) -> list[tuple[int, int]]:
    """(end offset, messages) of each chunk, from mcap's own reader of the complete file."""
    ends = []
    summary_ = make_reader(io.BytesIO(data)).get_summary()
    assert summary_ is not None
    for index in summary_.chunk_indexes:
        start, length = index.chunk_start_offset, index.chunk_length
        record = next(iter(StreamReader(io.BytesIO(data[start:start + length]), skip_magic=True,
                                        emit_chunks=True).records))
        assert isinstance(record, Chunk)
        ends.append((start + length, sum(isinstance(r, Message) for r in breakup_chunk(record))))
    return ends


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_truncated_at_many_offsets_reads_a_prefix(tmp_path: Path, compression: str) -> None:
    if compression == "lz4":
        pytest.importorskip("lz4.frame")
    path, written = _write_reference_log(tmp_path, compression)
    data = Path(path).read_bytes()
    ends = _chunk_ends(data)
    assert len(ends) > 15 and sum(n for _, n in ends) == len(written)
    cuts = set(range(0, len(data), 41))
    for end, _ in ends:  # around every chunk boundary, and inside each chunk's header and data
        cuts.update(range(max(end - 8, 0), min(end + 12, len(data))))
    cuts.update(end - 300 for end, _ in ends if end > 300)
    for cut in sorted(cuts):
        expected = sum(n for end, n in ends if end <= cut)
        with LogReader(io.BytesIO(data[:cut])) as reader:
            got = [(h.topic, h.log_time_ns, h.sequence) for h in reader.headers()]
            assert reader.truncated is True and reader.stop_reason, cut
            assert reader.valid_bytes <= cut
        assert got == written[:expected], f"cut at {cut} of {len(data)}"
        if cut % 7 == 0:  # full decoding on a sample of the cuts
            with LogReader(io.BytesIO(data[:cut])) as reader:
                assert len(list(reader.messages())) == expected
    assert LogReader(io.BytesIO(data[:len(data) // 2])).read_config() == "[log]\nlevel = 'info'\n"
    with LogReader(io.BytesIO(data)) as whole:
        assert len(list(whole.headers())) == len(written) and whole.truncated is False


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_truncated_file_on_disk_and_corruption(tmp_path: Path, compression: str) -> None:
    if compression == "lz4":
        pytest.importorskip("lz4.frame")
    path, written = _write_reference_log(tmp_path, compression)
    data = Path(path).read_bytes()
    ends = _chunk_ends(data)
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:ends[5][0] + 100])
    result = scan(cut_path)
    assert result.truncated and "Chunk" in (result.stop_reason or "") and result.message_count == sum(
        n for _, n in ends[:6])
    assert result.config is not None and read_config(cut_path) == result.config
    text = format_summary(summary([cut_path]))
    assert "TRUNCATED" in text and "/imu" in text
    # a zero-filled tail (power loss) stops cleanly; a corrupted chunk is skipped, the rest read
    zero_path = tmp_path / "zeros.mcap"
    zero_path.write_bytes(data[:ends[3][0]] + bytes(4096))
    zero = scan(zero_path)
    assert zero.truncated and "opcode 0" in (zero.stop_reason or "") and zero.message_count == sum(
        n for _, n in ends[:4])
    corrupt = bytearray(data)
    corrupt[ends[2][0] - 20] ^= 0xFF  # inside the third chunk's compressed data
    with LogReader(io.BytesIO(bytes(corrupt))) as reader:
        got = [h.sequence for h in reader.headers()]
        assert reader.corrupt_chunks == 1 and reader.truncated is False
    lost = set(range(sum(n for _, n in ends[:2]) + 1, sum(n for _, n in ends[:3]) + 1))
    assert got == [seq for _, _, seq in written if seq not in lost]
    (tmp_path / "not.mcap").write_bytes(b"hello world, not an mcap")
    with pytest.raises(FlightLogFormatError):
        scan(tmp_path / "not.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert scan(empty).truncated and scan(empty).message_count == 0


_KILL_SCRIPT = """
import sys, time
from companiond.flightlog import FlightLogSettings, FlightLogWriter
writer = FlightLogWriter(FlightLogSettings(directory=sys.argv[1], flush_period_s=0.1))
writer.register_json("/t", "T", {"type": "object"})
writer.attach_config("k = 1")
start = time.monotonic()
told = False
while True:
    writer.write("/t", time.time_ns(), {"x": 1.5, "pad": "p" * 40})
    if not told and time.monotonic() - start > 0.3:
        print("ready", flush=True)
        told = True
    time.sleep(0.001)
"""


def test_kill_minus_9_loses_at_most_the_last_flush_period(tmp_path: Path) -> None:
    directory = tmp_path / "log"
    child = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(directory)], cwd=REPO,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        killed_ns = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(10)
    (path,) = [str(p) for p in directory.iterdir()]
    with LogReader(path) as reader:
        messages = list(reader.messages())
        assert reader.truncated and reader.config == "k = 1"
    assert len(messages) > 200
    assert [m.sequence for m in messages] == list(range(1, len(messages) + 1))
    lost_s = (killed_ns - messages[-1].log_time_ns) * 1e-9
    assert lost_s < 1.0, f"the last message read is {lost_s:.3f} s older than the kill"


# ---------------------------------------------------------------------------------------------- rotation, space


def test_rotation_by_size_each_file_alone(tmp_path: Path) -> None:
    s = _settings(tmp_path, max_file_bytes=64 * 1024, chunk_bytes=4096, compression="none")
    rng = np.random.default_rng(5)
    count = 0
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS) as writer:
        writer.attach_config("version = 1\n")
        writer.register_json("/state", "State", SCHEMA)
        for i in range(1500):
            writer.write("/state", T0_NS + i, {"i": i, "v": rng.normal(size=8).tolist()})
            count += 1
            if i % 100 == 0:
                writer.write_image("/depth", T0_NS + i, rng.integers(0, 4000, (40, 50), dtype=np.uint16), "c", i)
                count += 1
            if i == 1000:
                writer.flush()
                writer.attach_config("version = 2\n")
    paths = writer.paths()
    assert len(paths) >= 5 and writer.stats().files_opened == len(paths)
    assert run_files(paths[2]) == paths
    sequences: list[int] = []
    for path in paths:
        file_scan = scan(path)
        assert not file_scan.truncated and file_scan.config in ("version = 1\n", "version = 2\n")
        assert os.path.getsize(path) <= s.max_file_bytes + 4096, "a file grew well past max_file_bytes"
        alone = list(read_messages(path))  # decodable without its neighbours: its own schemas and channels
        assert alone and all(m.topic in ("/state", "/depth") for m in alone)
        sequences += [m.sequence for m in alone]
    assert sequences == list(range(1, count + 1))
    assert read_config(paths[0]) == "version = 1\n" and read_config(paths[-1]) == "version = 2\n"
    log = summary(paths)
    assert log.message_count == count and log.missing_messages == 0 and not log.truncated


def test_max_total_bytes_deletes_oldest_of_ours_only(tmp_path: Path) -> None:
    directory = tmp_path / "log"
    directory.mkdir()
    old_run = directory / "companiond-20000101T000000Z-000.mcap"
    old_run.write_bytes(b"x" * 20_000)
    keep = [directory / "other-20000101T000000Z-000.mcap", directory / "notes.txt",
            directory / "companiond-notes.mcap", directory / "companiond-19990101T000000Z-000.mcap.bak"]
    for path in keep:
        path.write_bytes(b"y" * 50_000)
    (directory / "companiond-19990101T000000Z-001.mcap").mkdir()  # named like ours, not a file
    s = _settings(tmp_path, max_file_bytes=32 * 1024, max_total_bytes=100 * 1024, chunk_bytes=4096,
                  compression="none")
    with FlightLogWriter(s, clock_wall_ns=lambda: T0_NS) as writer:
        writer.register_json("/a", "A", SCHEMA)
        for i in range(4000):
            writer.write("/a", T0_NS + i, {"i": i, "pad": "z" * 60})
    ours = sorted(p for p in directory.iterdir() if p.is_file() and (parsed := fmt.parse_file_name(p.name))
                  and parsed.prefix == "companiond")
    assert not old_run.exists(), "the older run goes first"
    assert all(path.exists() for path in keep) and (directory / "companiond-19990101T000000Z-001.mcap").is_dir()
    assert sum(p.stat().st_size for p in ours) <= s.max_total_bytes  # type: ignore[operator]
    stats = writer.stats()
    assert stats.files_deleted == stats.files_opened - len(ours) + 1 and stats.files_deleted >= 5
    indices = [fmt.parse_file_name(p.name).index for p in ours]  # type: ignore[union-attr]
    assert indices == list(range(stats.files_opened - len(ours), stats.files_opened)), "the newest are kept"
    assert [str(p) for p in ours] == writer.paths()


# ---------------------------------------------------------------------------------------------- drops, errors


class _Gate:
    """An opener whose files can be made to block in write() (a stalled disk) or fail (a full one)."""

    def __init__(self) -> None:
        self.files: list[_GatedFile] = []
        self.fail_first = False

    def __call__(self, path: str) -> BinaryIO:
        gated = _GatedFile(open(path, "xb"), fail=self.fail_first and not self.files)
        self.files.append(gated)
        return gated  # type: ignore[return-value]


class _GatedFile:
    def __init__(self, raw: BinaryIO, fail: bool) -> None:
        self._raw = raw
        self.block = False
        self.fail = fail
        self.blocked = threading.Event()
        self.release = threading.Event()
        self.written = 0

    def write(self, data: bytes) -> int:
        if self.block:
            self.blocked.set()
            self.release.wait(5.0)
        if self.fail and self.written > 2000:
            raise OSError(28, "No space left on device")
        self.written += len(data)
        return self._raw.write(data)

    def flush(self) -> None:
        self._raw.flush()

    def close(self) -> None:
        self._raw.close()


def test_queue_full_drops_oldest_and_counts(tmp_path: Path) -> None:
    gate = _Gate()
    writer = FlightLogWriter(_settings(tmp_path, queue_messages=10, flush_period_s=10.0), open_file=gate)
    writer.register_json("/a", "A", SCHEMA)
    writer.write("/a", 1, {"i": 1})
    gate.files[0].block = True
    assert not writer.flush(timeout_s=0.0)
    assert gate.files[0].blocked.wait(5.0), "the writer thread should be stuck in write()"
    for i in range(2, 32):
        writer.write("/a", i, {"i": i})
    stats = writer.stats()
    assert (stats.messages_dropped_queue_full, stats.queue_messages, stats.messages_enqueued) == (20, 10, 31)
    gate.files[0].block = False
    gate.files[0].release.set()
    assert writer.close()
    messages = list(read_messages(writer.paths()))
    assert [m.sequence for m in messages] == [1, *range(22, 32)]
    assert [m.payload["i"] for m in messages] == [1, *range(22, 32)]
    assert summary(writer.paths()).missing_messages == 20
    assert writer.stats().messages_written == 11


def test_queue_bytes_bound_drops_oldest_images(tmp_path: Path) -> None:
    gate = _Gate()
    frame = np.zeros((100, 100), np.uint16)  # 20 kB each
    frame.flags.writeable = False
    writer = FlightLogWriter(_settings(tmp_path, queue_bytes=3 * frame.nbytes, flush_period_s=10.0), open_file=gate)
    writer.write_image("/d", 1, frame, "c", 1)
    gate.files[0].block = True
    writer.flush(timeout_s=0.0)
    assert gate.files[0].blocked.wait(5.0)
    for i in range(2, 12):
        writer.write_image("/d", i, frame, "c", i)
    assert (writer.stats().queue_messages, writer.stats().messages_dropped_queue_full) == (3, 7)
    gate.files[0].block = False
    gate.files[0].release.set()
    writer.close()
    assert [m.sequence for m in read_messages(writer.paths())] == [1, 9, 10, 11]


def test_write_errors_are_counted_logged_once_and_recovered(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    gate = _Gate()
    gate.fail_first = True  # the first file fails after 2000 bytes (ENOSPC); later files work
    caplog.set_level(logging.WARNING, logger="companiond.flightlog.writer")
    writer = FlightLogWriter(_settings(tmp_path, chunk_bytes=1024, retry_period_s=0.3), open_file=gate)
    writer.register_json("/a", "A", SCHEMA)
    for i in range(1, 201):
        writer.write("/a", i, {"i": i, "pad": "q" * 40})
    writer.flush(5.0)
    stats = writer.stats()
    assert stats.write_errors >= 1 and stats.messages_lost_write_error > 0 and stats.current_file is None
    assert "ENOSPC" in (stats.last_error or "")
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "No space left" in errors[0].getMessage()
    time.sleep(0.35)  # the retry period: the writer thread's own (real) clock
    writer.write("/a", 1000, {"i": 1000})
    assert writer.close()
    stats = writer.stats()
    assert stats.files_opened == 2 and stats.messages_written + stats.messages_lost_write_error == 201
    assert any("writing again" in r.getMessage() for r in caplog.records)
    first, second = writer.paths()
    assert scan(first).truncated and [m.payload["i"] for m in read_messages(second)] == [1000]
    survivors = [m.sequence for m in read_messages(first)]
    assert survivors == list(range(1, len(survivors) + 1)), "the failed file keeps a readable prefix"


def test_directory_removed_mid_run_is_counted_then_recovered(tmp_path: Path) -> None:
    s = _settings(tmp_path, max_file_bytes=8192, chunk_bytes=2048, retry_period_s=0.1, max_total_bytes=None,
                  compression="none")
    writer = FlightLogWriter(s)
    writer.register_json("/a", "A", SCHEMA)
    shutil.rmtree(s.directory)
    for i in range(400):
        writer.write("/a", i, {"i": i, "pad": "w" * 50})
    writer.flush(5.0)
    assert writer.stats().write_errors >= 1 and "FileNotFoundError" in (writer.stats().last_error or "")
    os.makedirs(s.directory)
    time.sleep(0.15)
    for i in range(400, 420):
        writer.write("/a", i, {"i": i})
    assert writer.close()
    assert [m.payload["i"] for m in read_messages(run_files(writer.paths()[-1]))] == list(range(400, 420))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_directory_is_counted(tmp_path: Path) -> None:  # pragma: no cover - run as a normal user
    s = _settings(tmp_path, max_file_bytes=8192, chunk_bytes=2048, compression="none")
    writer = FlightLogWriter(s)
    writer.register_json("/a", "A", SCHEMA)
    os.chmod(s.directory, 0o500)
    try:
        for i in range(400):
            writer.write("/a", i, {"i": i, "pad": "w" * 50})
        writer.flush(5.0)
        assert writer.stats().write_errors >= 1
    finally:
        os.chmod(s.directory, 0o700)
        writer.close()


# ---------------------------------------------------------------------------------------------- summary, CSV


def _synthetic_log(tmp_path: Path) -> list[str]:
    with FlightLogWriter(_settings(tmp_path), clock_wall_ns=lambda: T0_NS) as writer:
        writer.register_json("/a", "A", SCHEMA)
        writer.register_json("/b", "B", SCHEMA)
        for k in range(201):  # 100 Hz for 2 s, with nothing between 1.0 s and 1.5 s
            if not 100 < k < 150:
                writer.write("/a", T0_NS + k * 10_000_000, {"k": k, "v": {"x": k / 3, "l": [k, -k]}})
        for k in range(21):  # 10 Hz
            writer.write("/b", T0_NS + k * 100_000_000 + 5_000_000, {"k": k, "nan": math.nan})
        writer.write_image("/d", T0_NS, np.zeros((2, 3), np.uint16), "cam", 42)
    return writer.paths()


def test_summary_figures(tmp_path: Path) -> None:
    log = summary(_synthetic_log(tmp_path))
    a, b, d = log.topics
    assert (a.topic, a.message_count, b.message_count, d.message_count) == ("/a", 152, 21, 1)
    assert a.rate_hz == pytest.approx(151 / 2.0) and b.rate_hz == pytest.approx(10.0)
    assert a.max_gap_s == pytest.approx(0.5) and b.max_gap_s == pytest.approx(0.1)
    assert d.rate_hz is None and d.max_gap_s is None and d.schema_name == "foxglove.RawImage"
    assert log.duration_s == pytest.approx(2.005) and log.start_time_ns == T0_NS
    assert (log.message_count, log.missing_messages, log.truncated) == (174, 0, False)
    text = format_summary(log)
    assert "2024-05-01 12:00:00 UTC" in text and "75.50" in text and "0.5000" in text and "complete" in text


def test_export_csv_content(tmp_path: Path) -> None:
    paths = _synthetic_log(tmp_path)
    with FlightLogWriter(_settings(tmp_path), clock_wall_ns=lambda: T0_NS, name_prefix="csv") as writer:
        writer.register_json("/mixed/t", "M", SCHEMA)
        writer.write("/mixed/t", T0_NS + 1, {"a": {"b": 0.1, "c": [1, 2]}, "s": "x,\"y\"", "f": True, "o": None})
        writer.write("/mixed/t", T0_NS + 2, {"a": {"b": -0.0}, "z": math.inf, "log_time_s": 3})
    out = tmp_path / "csv"
    files = export_csv(writer.paths(), ["/mixed/t"], out)
    assert files == {"/mixed/t": (str(out / "mixed_t.csv"), 2)}
    assert (out / "mixed_t.csv").read_text().splitlines() == [
        "log_time_s,a.b,a.c[0],a.c[1],s,f,o,z,payload.log_time_s",
        '1714564800.000000001,0.1,1,2,"x,""y""",true,,,',
        "1714564800.000000002,-0.0,,,,,,inf,3",
    ]
    files = export_csv(paths, None, tmp_path / "all")
    assert {topic: rows for topic, (_, rows) in files.items()} == {"/a": 152, "/b": 21, "/d": 1}
    assert (tmp_path / "all" / "a.csv").read_text().splitlines()[:2] == [
        "log_time_s,k,v.x,v.l[0],v.l[1]", "1714564800.000000000,0,0.0,0,0"]
    assert (tmp_path / "all" / "b.csv").read_text().splitlines()[1] == "1714564800.005000000,0,nan"
    assert (tmp_path / "all" / "d.csv").read_text().splitlines() == [
        "log_time_s,timestamp.sec,timestamp.nsec,frame_id,width,height,encoding,step",
        "1714564800.000000000,0,42,cam,3,2,16UC1,6"]
    with pytest.raises(ValueError, match="not in the log"):
        export_csv(paths, ["/nope"], tmp_path / "x")


def test_a_batch_exports_a_row_per_sample(tmp_path: Path) -> None:
    """The recorder's batches (`n` a list, every field a list of its length) export sample by sample; a
    payload that only looks alike (its n is not a list, or a field of another length) stays one row."""
    from companiond.flightlog.columns import ColumnsSchema
    from companiond.flightlog.info import rows_of

    columns = ColumnsSchema("t", "Batch", (("n", "sfixed64"), ("t_rx_s", "double")))
    with FlightLogWriter(_settings(tmp_path), clock_wall_ns=lambda: T0_NS, name_prefix="batch") as writer:
        writer.register_protobuf("/imu", columns.name, columns.descriptor)
        writer.register_json("/flow", "F", SCHEMA)
        writer.write_built("/imu", T0_NS + 1, columns.encode, [4, 6, 7], [1.0, 1.002, 1.004])
        writer.write("/flow", T0_NS + 2, {"n": [5, 8], "samples": [{"q": 200, "x": 0.5}, {"q": 90, "x": -0.0}]})
    out = tmp_path / "csv"
    assert {t: rows for t, (_, rows) in export_csv(writer.paths(), None, out).items()} == {"/flow": 2, "/imu": 3}
    assert (out / "imu.csv").read_text().splitlines() == [
        "log_time_s,n,t_rx_s", "1714564800.000000001,4,1.0", "1714564800.000000001,6,1.002",
        "1714564800.000000001,7,1.004"]
    assert (out / "flow.csv").read_text().splitlines() == [
        "log_time_s,n,samples.q,samples.x", "1714564800.000000002,5,200,0.5", "1714564800.000000002,8,90,-0.0"]
    assert rows_of({"n": 3, "v": [1, 2]}) == [{"n": 3, "v[0]": 1, "v[1]": 2}]
    assert rows_of({"n": [1, 2], "v": [1, 2, 3]}) == [{"n[0]": 1, "n[1]": 2, "v[0]": 1, "v[1]": 2, "v[2]": 3}]
    assert rows_of({"n": []}) == [{}]


def test_entry_points(tmp_path: Path) -> None:
    paths = _synthetic_log(tmp_path)
    out, err = io.StringIO(), io.StringIO()
    assert main_info(paths[0], out, err=err) == 0 and "/a" in out.getvalue() and not err.getvalue()
    out = io.StringIO()
    assert main_info(paths[0], out, run=True) == 0 and "1 file(s)" in out.getvalue()
    out = io.StringIO()
    assert main_info(str(tmp_path / "log"), out) == 0 and "1 run(s)" in out.getvalue()
    assert main_info(str(tmp_path / "missing.mcap"), out, err=err) == 1 and "no such file" in err.getvalue()
    out, err = io.StringIO(), io.StringIO()
    assert main_export(paths[0], ["/b"], "-", stdout=out, err=err) == 0
    assert out.getvalue().startswith("log_time_s,k,nan\n") and "21 rows" in err.getvalue()
    out = io.StringIO()
    assert main_export(paths[0], ["/b"], str(tmp_path / "one" / "b.csv"), stdout=out) == 0
    assert (tmp_path / "one" / "b.csv").read_text().count("\n") == 22
    assert main_export(paths[0], [], str(tmp_path / "dir"), stdout=out) == 0 and (tmp_path / "dir" / "d.csv").exists()
    err = io.StringIO()
    assert main_export(paths[0], ["/a", "/b"], "-", stdout=out, err=err) == 1 and "exactly one" in err.getvalue()
    assert main_export(paths[0], ["/zz"], str(tmp_path / "dir"), stdout=out, err=err) == 1


def test_a_deferred_payload_is_encoded_by_the_writer_and_an_unencodable_one_is_counted(tmp_path):
    from companiond.flightlog import FlightLogSettings as Settings
    from companiond.flightlog import FlightLogWriter as Writer
    from companiond.flightlog import read_messages as read

    writer = Writer(Settings(str(tmp_path)))
    writer.register_json("/x", "x", {"type": "object"})
    writer.write_deferred("/x", 1, {"v": [1.5, math.nan, -0.0], "s": "NaN"})
    writer.write_deferred("/x", 2, {"bad": object()})  # not JSON: lost in the writer thread, not raised here
    writer.write_deferred("/x", 3, {"after": True})
    with pytest.raises(ValueError, match="not registered"):
        writer.write_deferred("/y", 4, {})
    writer.close()
    stats = writer.stats()
    assert stats.messages_written == 2 and stats.write_errors == 1 and "cannot encode" in (stats.last_error or "")
    got = [m.payload for m in read(writer.paths())]
    assert got[0]["s"] == "NaN" and math.isnan(got[0]["v"][1]) and math.copysign(1.0, got[0]["v"][2]) == -1.0
    assert got[1] == {"after": True}
