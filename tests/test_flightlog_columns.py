"""Protobuf messages of packed columns (companiond/flightlog/columns.py): what the daemon's IMU batches are.

They must read back bit for bit (the replay compares floats exactly), be what the protobuf library
(and so Foxglove) reads from the descriptor in the file, decode from that descriptor alone, and refuse
what they cannot hold with a clear error, in the writer thread, without losing the file.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from companiond.flightlog import FlightLogSettings, FlightLogWriter, LogReader
from companiond.flightlog import schemas as fmt
from companiond.flightlog.columns import ColumnsSchema
from companiond.recorder import IMU_COLUMNS

SCHEMA = ColumnsSchema("test.pkg", "Batch", (("n", "sfixed64"), ("t_s", "double"), ("value_x", "double")))
EDGES = [0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, -1.7976931348623157e308, 0.1, 1 / 3]


@pytest.mark.parametrize("seed", range(5))
def test_values_read_back_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    size = int(rng.integers(1, 200))
    n = rng.integers(-(1 << 63), (1 << 63) - 1, size=size, dtype=np.int64)
    t = rng.standard_normal(size) * 10.0 ** rng.integers(-300, 300, size=size)
    v = np.array((EDGES * (size // len(EDGES) + 1))[:size])
    decoded = SCHEMA.decode(SCHEMA.encode(n, t.tolist(), v))
    assert decoded["n"] == n.tolist() and all(type(x) is int for x in decoded["n"])
    assert np.array_equal(np.array(decoded["t_s"]).view(np.int64), t.view(np.int64))  # the bits themselves
    assert np.array_equal(np.array(decoded["value_x"]).view(np.int64), v.view(np.int64))


def test_an_empty_batch_is_an_empty_message_with_empty_columns() -> None:
    assert SCHEMA.encode([], [], []) == b""
    assert SCHEMA.decode(b"") == {"n": [], "t_s": [], "value_x": []}


@pytest.mark.parametrize("columns, match", [
    (([1], [1.0]), "2 columns given"),
    (([1, 2], [1.0], [2.0]), "1 values, the first column has 2"),
    (([1.5], [1.0], [2.0]), "integers expected"),
    (([1 << 63], [1.0], [2.0]), "n"),
    (([[1, 2]], [1.0], [2.0]), "one value per sample"),
    (([1], ["x"], [2.0]), "t_s"),
])
def test_what_a_column_cannot_hold_is_refused_naming_it(columns: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SCHEMA.encode(*columns)


@pytest.mark.parametrize("package, message, columns", [
    ("a.b", "M", ()),
    ("a-b", "M", (("x", "double"),)),
    ("a", "1M", (("x", "double"),)),
    ("a", "M", (("x", "double"), ("x", "sfixed64"))),
    ("a", "M", (("x", "float"),)),
])
def test_a_schema_protobuf_could_not_declare_is_refused(package: str, message: str, columns: tuple) -> None:
    with pytest.raises(ValueError):
        ColumnsSchema(package, message, columns)


def test_malformed_messages_raise_value_error() -> None:
    good = SCHEMA.encode([1, 2], [1.0, 2.0], [3.0, 4.0])
    for bad in (good[:-3], good[:5], b"\x08\x01" + good, b"\x0a\x03abc", good + b"\x12\x08" + b"\0" * 8):
        with pytest.raises(ValueError):
            SCHEMA.decode(bad)  # cut, wrong wire type, not a multiple of 8, unequal lengths


def test_unpacked_values_and_unknown_fields_decode_as_protobuf_parsers_must() -> None:
    unpacked = b"".join(b"\x09" + struct.pack("<q", k) for k in (5, -6))  # field 1, wire type 1 (fixed64)
    doubles = b"\x12\x10" + struct.pack("<2d", 1.5, -2.5)
    values = b"\x19" + struct.pack("<d", 7.0) + b"\x1a\x08" + struct.pack("<d", 8.0)  # unpacked then packed
    unknown = b"\x20\x07" + b"\x2a\x02hi"  # field 4 varint, field 5 bytes
    assert SCHEMA.decode(unpacked + doubles + values + unknown) == {"n": [5, -6], "t_s": [1.5, -2.5],
                                                                   "value_x": [7.0, 8.0]}


def test_the_descriptor_declares_the_message_and_reads_back() -> None:
    assert ColumnsSchema.from_descriptor(SCHEMA.descriptor, SCHEMA.name) == SCHEMA
    assert ColumnsSchema.from_descriptor(IMU_COLUMNS.descriptor, "companiond.ImuBatch") == IMU_COLUMNS
    with pytest.raises(ValueError, match="does not declare"):
        ColumnsSchema.from_descriptor(SCHEMA.descriptor, "test.pkg.Other")
    with pytest.raises(ValueError, match="not a repeated double"):
        ColumnsSchema.from_descriptor(fmt.RAW_IMAGE_DESCRIPTOR, fmt.RAW_IMAGE_SCHEMA_NAME)


def test_the_protobuf_library_reads_and_writes_the_same_messages() -> None:
    """What Foxglove does with the descriptor in the file: build the message type from it alone."""
    descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(IMU_COLUMNS.descriptor).file:
        assert file.syntax == "proto3"
        pool.Add(file)
    batch = message_factory.GetMessageClass(pool.FindMessageTypeByName(IMU_COLUMNS.name))
    columns = [[3, 4], [65535, 0], [1 << 40, (1 << 40) + 2000], [12.5, -0.0], *([[0.1, math.nan]] * 6)]
    ours = IMU_COLUMNS.encode(*columns)
    theirs = batch.FromString(ours)
    assert list(theirs.seq) == [65535, 0] and list(theirs.t_fc_us) == columns[2]
    assert math.copysign(1.0, theirs.t_rx_s[1]) == -1.0 and math.isnan(theirs.gyro_z_q_radps[1])
    assert theirs.SerializeToString() == ours  # the library's own bytes: packed, in field order
    made = batch(n=[9], seq=[1], t_fc_us=[2], t_rx_s=[3.0], accel_x_q_mps2=[4.0], accel_y_q_mps2=[5.0],
                 accel_z_q_mps2=[-9.8], gyro_x_q_radps=[0.0], gyro_y_q_radps=[0.0], gyro_z_q_radps=[1e-9])
    assert IMU_COLUMNS.decode(made.SerializeToString())["accel_z_q_mps2"] == [-9.8]


def test_a_columns_topic_reads_back_and_a_foreign_protobuf_topic_is_skipped(tmp_path) -> None:
    writer = FlightLogWriter(FlightLogSettings(str(tmp_path)))
    writer.register_protobuf("/batch", SCHEMA.name, SCHEMA.descriptor)
    writer.register_protobuf("/foreign", "other.Thing", b"\x0a\x02\x0a\x00")  # declares no such message
    writer.write_built("/batch", 1, SCHEMA.encode, [1, 2], [0.5, 1.5], [-0.0, math.nan])
    writer.write_built("/foreign", 2, bytes, b"\x08\x01")
    writer.write_built("/batch", 3, lambda: {"not": "bytes"})  # lost in the writer thread, counted
    writer.write_built("/batch", 4, SCHEMA.encode, [3], [2.5], [1.0])
    with pytest.raises(ValueError, match="register_json first"):
        writer.write("/batch", 5, {"json": "on a protobuf topic"})
    with pytest.raises(ValueError, match="images"):
        writer.write_image("/batch", 5, np.zeros((2, 2), np.uint16), "c", 0)
    writer.close()
    stats = writer.stats()
    assert stats.messages_written == 3 and stats.messages_lost_write_error == 1
    assert "/batch" in (stats.last_error or "") and "bytes" in (stats.last_error or "")
    with LogReader(writer.paths()[0]) as reader:
        messages = list(reader.messages())
        assert [m.topic for m in messages] == ["/batch", "/batch"]
        assert messages[0].payload["n"] == [1, 2] and math.isnan(messages[0].payload["value_x"][1])
        assert messages[1].payload == {"n": [3], "t_s": [2.5], "value_x": [1.0]}
        assert reader.skipped_messages == 1


def test_corrupt_messages_and_descriptors_raise_only_value_errors() -> None:
    """What the reader catches (it skips and counts such a message, or leaves such a topic undecoded)."""
    import random

    rng = random.Random(0)
    seeds = (IMU_COLUMNS.encode(*([[1, 2]] * 3 + [[0.5, 1.5]] * 7)), IMU_COLUMNS.descriptor)
    for _ in range(3000):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randrange(1, 4)):
            where = rng.randrange(len(data) + 1)
            choice = rng.random()
            if choice < 0.4 and where < len(data):
                data[where] = rng.randrange(256)
            elif choice < 0.7:
                del data[where:]
            else:
                data.insert(where, rng.randrange(256))
        for parse in (IMU_COLUMNS.decode, lambda d: ColumnsSchema.from_descriptor(d, IMU_COLUMNS.name)):
            try:
                parse(bytes(data))
            except (ValueError, UnicodeDecodeError):
                pass
