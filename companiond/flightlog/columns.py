"""Batches of samples as protobuf messages of packed numeric columns: exact, cheap to write, and
drawn by Foxglove from the descriptor in the file (no plug-in).

Why: 25 IMU samples as JSON cost the writer thread about 75 us (the text of 175 floats); the same
batch as columns of little-endian doubles and int64s costs about 11 us to build and encode, and is
half the bytes. A `ColumnsSchema` is one proto3 message of `repeated double` / `repeated sfixed64`
fields, numbered from 1 in order, every column one value per sample:

    message ImuBatch { repeated sfixed64 n = 1; repeated sfixed64 seq = 2; repeated double t_rx_s = 3; ... }

Written packed (proto3's default: key, length, the values back to back). `descriptor` is its
FileDescriptorSet, encoded here by hand (the protobuf package is a test dependency only), and
`from_descriptor` reads one back from a file, so a reader needs nothing but the file to decode
the batches. Decoded, a message is {column: list}, every list of one length; the values read back
bit for bit (doubles as they were, -0.0 and NaN included).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from companiond.flightlog.schemas import _WIRE_FIXED64, _WIRE_LEN, _WIRE_VARINT, _fields, _varint

ColumnKind = Literal["double", "sfixed64"]
_TYPE_NUMBER: dict[ColumnKind, int] = {"double": 1, "sfixed64": 16}
"""google.protobuf.FieldDescriptorProto.Type values."""
_KIND_OF_TYPE = {number: kind for kind, number in _TYPE_NUMBER.items()}
_DTYPE: dict[ColumnKind, np.dtype[Any]] = {"double": np.dtype("<f8"), "sfixed64": np.dtype("<i8")}
_LABEL_REPEATED = 3
_IDENTIFIER_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")


def _key(number: int, wire: int) -> bytes:
    return _varint(number << 3 | wire)


def _len_field(number: int, payload: bytes) -> bytes:
    return _key(number, _WIRE_LEN) + _varint(len(payload)) + payload


def _identifier(text: str, what: str) -> str:
    if not text or text[0].isdigit() or not set(text) <= _IDENTIFIER_CHARS:
        raise ValueError(f"{what} {text!r} is not a protobuf identifier")
    return text


@dataclass(frozen=True, slots=True)
class ColumnsSchema:
    """A proto3 message `package.message` of packed repeated columns, field numbers 1, 2, ... in order."""

    package: str
    message: str
    columns: tuple[tuple[str, ColumnKind], ...]
    """(name, kind) per column, in field-number order."""

    def __post_init__(self) -> None:
        for part in self.package.split("."):
            _identifier(part, "package part")
        _identifier(self.message, "message name")
        if not self.columns:
            raise ValueError("a ColumnsSchema needs at least one column")
        names = [_identifier(name, "column name") for name, _ in self.columns]
        if len(set(names)) != len(names):
            raise ValueError(f"column names repeat: {names}")
        for name, kind in self.columns:
            if kind not in _TYPE_NUMBER:
                raise ValueError(f"column {name!r}: kind {kind!r} is not one of {sorted(_TYPE_NUMBER)}")

    @property
    def name(self) -> str:
        """The full message name (the MCAP schema name Foxglove resolves in the descriptor)."""
        return f"{self.package}.{self.message}"

    @property
    def descriptor(self) -> bytes:
        """The serialized google.protobuf.FileDescriptorSet of the one file that declares the message
        (as protoc would: name, number, label, type and json_name of each field; syntax proto3)."""
        fields = b"".join(_len_field(2, b"".join((
            _len_field(1, name.encode()), _key(3, _WIRE_VARINT) + _varint(number),
            _key(4, _WIRE_VARINT) + _varint(_LABEL_REPEATED), _key(5, _WIRE_VARINT) + _varint(_TYPE_NUMBER[kind]),
            _len_field(10, _json_name(name).encode()))))
            for number, (name, kind) in enumerate(self.columns, start=1))
        message = _len_field(1, self.message.encode()) + fields
        file = b"".join((_len_field(1, f"{self.package.replace('.', '/')}/{self.message}.proto".encode()),
                         _len_field(2, self.package.encode()), _len_field(4, message), _len_field(12, b"proto3")))
        return _len_field(1, file)

    def encode(self, *values: Sequence[Any] | np.ndarray) -> bytes:
        """One message of the columns' values (one sequence per column, in order, all of one length).
        Raises ValueError for a wrong number of columns, unequal lengths, or a value the column's kind
        cannot hold (an int64 out of range, a float in an sfixed64 column)."""
        if len(values) != len(self.columns):
            raise ValueError(f"{self.name}: {len(values)} columns given, the schema has {len(self.columns)}")
        parts: list[bytes] = []
        length = None
        for number, ((name, kind), column) in enumerate(zip(self.columns, values, strict=True), start=1):
            try:
                array = np.asarray(column, dtype=_DTYPE[kind]) if kind == "double" else _int64(column)
            except (TypeError, ValueError, OverflowError) as error:
                raise ValueError(f"{self.name}.{name}: {error}") from error
            if array.ndim != 1:
                raise ValueError(f"{self.name}.{name}: one value per sample, got shape {array.shape}")
            if length is None:
                length = array.size
            elif array.size != length:
                raise ValueError(f"{self.name}.{name}: {array.size} values, the first column has {length}")
            if array.size:  # proto3 leaves an empty repeated field out
                data = array.tobytes()
                parts += (_key(number, _WIRE_LEN), _varint(len(data)), data)
        return b"".join(parts)

    def decode(self, data: bytes | memoryview) -> dict[str, list[Any]]:
        """{column: values} of one message. Accepts packed and unpacked encodings (protobuf parsers must),
        skips unknown fields; raises ValueError for a wrong wire type or columns of unequal lengths."""
        view = memoryview(data).cast("B")
        found = _fields(view)
        decoded: dict[str, list[Any]] = {}
        for number, (name, kind) in enumerate(self.columns, start=1):
            dtype = _DTYPE[kind]
            chunks = []
            for wire, a, b in found.get(number, []):
                if wire == _WIRE_LEN:
                    if (b - a) % 8:
                        raise ValueError(f"{self.name}.{name}: packed data of {b - a} bytes is not a multiple of 8")
                    chunks.append(np.frombuffer(view[a:b], dtype=dtype))
                elif wire == _WIRE_FIXED64:
                    chunks.append(np.frombuffer(struct.pack("<Q", a), dtype=dtype))
                else:
                    raise ValueError(f"{self.name}.{name}: wire type {wire}, the schema says 64-bit values")
            values = np.concatenate(chunks) if chunks else np.empty(0, dtype)
            decoded[name] = values.tolist()
        lengths = {len(values) for values in decoded.values()}
        if len(lengths) > 1:
            raise ValueError(f"{self.name}: columns of unequal lengths {sorted(lengths)}")
        return decoded

    @staticmethod
    def from_descriptor(data: bytes | memoryview, name: str) -> ColumnsSchema:
        """The schema of message `name` (full name) in a FileDescriptorSet, as `descriptor` writes it.
        Raises ValueError when the file does not declare it or it is not a message of repeated double
        and sfixed64 fields numbered 1, 2, ... (what this module writes)."""
        view = memoryview(data).cast("B")
        for _, fa, fb in _fields(view).get(1, []):
            file_view = view[fa:fb]  # every offset _fields gives is within the view it parsed
            file = _fields(file_view)
            package = _text(file_view, file, 2)
            for _, ma, mb in file.get(4, []):
                message_view = file_view[ma:mb]
                message = _fields(message_view)
                if (f"{package}." if package else "") + _text(message_view, message, 1) != name:
                    continue
                columns = []
                for expected, (_, ca, cb) in enumerate(message.get(2, []), start=1):
                    field_view = message_view[ca:cb]
                    field = _fields(field_view)
                    number, label, kind = (_number(field, k) for k in (3, 4, 5))
                    if number != expected or label != _LABEL_REPEATED or kind not in _KIND_OF_TYPE:
                        raise ValueError(f"{name}: field {_text(field_view, field, 1)!r} is not a repeated double "
                                         f"or sfixed64 numbered {expected}")
                    columns.append((_text(field_view, field, 1), _KIND_OF_TYPE[kind]))
                return ColumnsSchema(package, _text(message_view, message, 1), tuple(columns))
        raise ValueError(f"the descriptor does not declare {name}")


def _int64(column: Sequence[Any] | np.ndarray) -> np.ndarray:
    array = np.asarray(column)
    if not array.size:
        return np.empty(0, _DTYPE["sfixed64"])
    if array.dtype.kind not in "iu":
        raise ValueError(f"integers expected, got {array.dtype}")
    if array.dtype == np.uint64 and int(array.max()) >= 1 << 63:
        raise ValueError(f"{int(array.max())} does not fit an sfixed64")
    return array.astype(_DTYPE["sfixed64"])


def _json_name(name: str) -> str:
    """protoc's json_name: lowerCamelCase of a snake_case field name."""
    head, *rest = name.split("_")
    return head + "".join(part[:1].upper() + part[1:] for part in rest)


def _text(view: memoryview, fields: dict[int, list[tuple[int, int, int]]], number: int) -> str:
    entries = [(a, b) for wire, a, b in fields.get(number, []) if wire == _WIRE_LEN]
    return str(view[entries[-1][0]:entries[-1][1]], "utf-8") if entries else ""


def _number(fields: dict[int, list[tuple[int, int, int]]], number: int) -> int | None:
    entries = [value for wire, value, _ in fields.get(number, []) if wire == _WIRE_VARINT]
    return entries[-1] if entries else None


__all__ = ["ColumnKind", "ColumnsSchema"]
