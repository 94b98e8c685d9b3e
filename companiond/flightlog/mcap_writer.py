"""An MCAP file writer for the flight log: chunks compressed at the level we choose, nothing per message in Python
beyond one struct.pack.

Why our own rather than the `mcap` package's Writer (1.6): its Writer compresses every chunk with
`zstandard.compress(data)`, level 3, with no way to pass a level. At 30 Hz of depth that one call was
most of the log's CPU (level 3 on the base64 JSON image: 1.1-2.3 ms a QVGA frame; level 1 on the raw
pixels: 0.16-0.36 ms). The ways to reach in were
all fragile: replacing the module global `mcap.writer.zstandard` (process-wide, and breaks when the
call changes), or subclassing and overriding the name-mangled `_Writer__finalize_chunk` (it reads
half a dozen other mangled attributes). Writing the records ourselves depends only on the MCAP
specification (https://mcap.dev/spec, format "MCAP0", whose record layouts are frozen), the same
one reader.py parses, and costs ~300 lines. It also drops the per-message Python of mcap's
ChunkBuilder (a Message object, a RecordBuilder of BytesIO writes, a message index entry).
The tests read every compression and level back through mcap's own readers (seeking and streaming).

What the file holds, the same as the mcap Writer wrote for us: magic, Header, then in the data
section Metadata, Attachments, Schemas and Channels (as top-level records, so that a corrupt chunk
cannot take the channel definitions of later chunks with it) and Chunks of Message records; then
DataEnd and a summary: the schemas and channels again, Statistics, a ChunkIndex per chunk (no
MessageIndex records: no reader we use needs them, and they cost per message), AttachmentIndex and
MetadataIndex records, SummaryOffsets, the Footer with the summary CRC, and the closing magic.

Not thread-safe: one thread (the flight log's writer thread) owns a file.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Sequence
from typing import Any, Literal, Protocol

import zstandard

MAGIC = b"\x89MCAP0\r\n"
"""First and last 8 bytes of an MCAP file."""

Compression = Literal["zstd", "lz4", "none"]
"""Chunk compression: zstd (at a chosen level), lz4 (lz4 frame, its default fast mode) or none."""

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS = 0x08, 0x09, 0x0A, 0x0B
OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0C, 0x0D, 0x0E, 0x0F

MESSAGE_RECORD_OVERHEAD = 9 + 22
"""Bytes a Message record adds to its payload: opcode, length, channel id, sequence, log and publish time."""

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<BQHIQQ")
_CHUNK_HEAD = struct.Struct("<BQQQQI")
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_LARGE_PIECE_BYTES = 16384
"""At chunk close, runs of pieces smaller than this are joined (one C call for many small records);
larger ones (image pixels) go to the compressor and the CRC as they are: no copy of them, and no
GIL-holding memcpy of a whole chunk (~0.1-0.7 ms per MiB) in the writer thread."""


class _Stream(Protocol):
    def write(self, data: bytes | memoryview, /) -> Any: ...


def _string(text: str) -> bytes:
    data = text.encode()
    return _U32.pack(len(data)) + data


def _string_map(values: dict[str, str]) -> bytes:
    body = b"".join(_string(key) + _string(value) for key, value in values.items())
    return _U32.pack(len(body)) + body


def _record(opcode: int, *fields: bytes) -> bytes:
    body = b"".join(fields)
    return _RECORD.pack(opcode, len(body)) + body


class _Streamer(Protocol):
    """One chunk's compression, fed piece by piece (so that a chunk is never joined into one buffer)."""

    def compress(self, data: bytes | memoryview, /) -> bytes | memoryview: ...

    def flush(self) -> bytes: ...


class _Stored:
    """compression "none": the pieces as they are."""

    def compress(self, data: bytes | memoryview, /) -> bytes | memoryview:
        return data

    def flush(self) -> bytes:
        return b""


class _Lz4:
    """lz4 frame, fed piece by piece (its header comes with the first piece)."""

    def __init__(self, frame: Any, size: int) -> None:
        self._compressor = frame.LZ4FrameCompressor()
        self._head: bytes = self._compressor.begin(source_size=size)

    def compress(self, data: bytes | memoryview, /) -> bytes:
        out: bytes = self._head + self._compressor.compress(data)
        self._head = b""
        return out

    def flush(self) -> bytes:
        return self._head + self._compressor.flush()


def compressor(compression: Compression, level: int) -> tuple[str, Callable[[int], _Streamer]]:
    """(the Chunk record's compression name, a factory: uncompressed size -> a streaming compressor).

    Raises ImportError for lz4 without the lz4 package, ValueError for an unknown compression.
    """
    if compression == "zstd":
        context = zstandard.ZstdCompressor(level=level)
        return "zstd", lambda size: context.compressobj(size=size)
    if compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-untyped]
        except ImportError as error:
            raise ImportError("flight log compression 'lz4' needs the lz4 package (pip install lz4)") from error
        return "lz4", lambda size: _Lz4(lz4.frame, size)
    if compression == "none":
        return "", lambda size: _Stored()
    raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")


class McapWriter:
    """Writes one MCAP file to `stream` (anything with write(); never seeks, never flushes or closes it).

    Messages gather in an open chunk until `close_chunk()`; the caller decides when (size, age), so
    it always knows what is pending. `bytes_written` counts what was handed to the stream. After an
    exception from the stream the file is abandoned (its written prefix stays readable).
    """

    def __init__(self, stream: _Stream, compression: Compression = "zstd", level: int = 1) -> None:
        self._stream = stream
        self._compression, self._new_stream = compressor(compression, level)
        self.bytes_written = 0
        """Bytes handed to the stream so far."""
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._message_counts: dict[int, int] = {}
        self._message_count = self._attachment_count = self._metadata_count = 0
        self._start_ns = self._end_ns = 0
        # the open chunk
        self._pieces: list[bytes | memoryview] = []
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_start_ns = self._chunk_end_ns = 0

    @property
    def pending_bytes(self) -> int:
        """Uncompressed bytes of the records in the open chunk."""
        return self._chunk_bytes

    @property
    def pending_messages(self) -> int:
        """Messages in the open chunk."""
        return self._chunk_messages

    def _write(self, *parts: bytes | memoryview) -> None:
        for part in parts:
            self._stream.write(part)
            self.bytes_written += len(part) if isinstance(part, bytes) else part.nbytes

    def start(self, profile: str, library: str) -> None:
        """The magic and the Header record."""
        self._write(MAGIC + _record(OP_HEADER, _string(profile), _string(library)))

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A Metadata record (written now, outside the open chunk) and its index."""
        record = _record(OP_METADATA, _string(name), _string_map(values))
        offset = self.bytes_written
        self._write(record)
        self._metadata_count += 1
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, _U64.pack(offset), _U64.pack(len(record)),
                                              _string(name)))

    def add_attachment(self, log_time_ns: int, create_time_ns: int, name: str, media_type: str, data: bytes) -> None:
        """An Attachment record (written now, outside the open chunk, with its CRC) and its index."""
        fields = b"".join((_U64.pack(log_time_ns), _U64.pack(create_time_ns), _string(name), _string(media_type),
                           _U64.pack(len(data)), data))
        record = _record(OP_ATTACHMENT, fields, _U32.pack(zlib.crc32(fields)))
        offset = self.bytes_written
        self._write(record)
        self._attachment_count += 1
        self._attachment_indexes.append(_record(
            OP_ATTACHMENT_INDEX, _U64.pack(offset), _U64.pack(len(record)), _U64.pack(log_time_ns),
            _U64.pack(create_time_ns), _U64.pack(len(data)), _string(name), _string(media_type)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a Schema record now (before any chunk that uses it); returns its id (1, 2, ...)."""
        schema_id = len(self._schemas) + 1
        record = _record(OP_SCHEMA, _U16.pack(schema_id), _string(name), _string(encoding), _U32.pack(len(data)), data)
        self._write(record)
        self._schemas.append(record)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """Write a Channel record now (before any chunk that uses it); returns its id (1, 2, ...)."""
        channel_id = len(self._channels) + 1
        record = _record(OP_CHANNEL, _U16.pack(channel_id), _U16.pack(schema_id), _string(topic),
                         _string(message_encoding), _string_map(metadata or {}))
        self._write(record)
        self._channels.append(record)
        self._message_counts[channel_id] = 0
        return channel_id

    def add_message(self, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int,
                    data: bytes | Sequence[bytes | memoryview]) -> None:
        """Append a Message record to the open chunk. `data` is the payload, or pieces that join into it
        (kept by reference until the chunk closes: they must not change until then)."""
        if isinstance(data, bytes):
            size = len(data)
            pieces: Sequence[bytes | memoryview] = (data,)
        else:
            size = sum(len(p) if isinstance(p, bytes) else p.nbytes for p in data)
            pieces = data
        self._pieces.append(_MESSAGE.pack(OP_MESSAGE, size + 22, channel_id, sequence, log_time_ns, publish_time_ns))
        self._pieces.extend(pieces)
        self._chunk_bytes += size + MESSAGE_RECORD_OVERHEAD
        if self._chunk_messages == 0:
            self._chunk_start_ns = self._chunk_end_ns = log_time_ns
        elif log_time_ns < self._chunk_start_ns:
            self._chunk_start_ns = log_time_ns
        elif log_time_ns > self._chunk_end_ns:
            self._chunk_end_ns = log_time_ns
        self._chunk_messages += 1
        self._message_counts[channel_id] += 1

    def close_chunk(self) -> None:
        """Compress the open chunk and write it (no-op without messages); the pieces are released.

        The pieces are compressed and CRC'd as a stream (runs of small ones joined first), not joined
        into one buffer: zstd, lz4, zlib.crc32 and the file write release the GIL on large pieces.
        """
        if self._chunk_messages == 0:
            return
        pieces, self._pieces = self._pieces, []
        uncompressed = self._chunk_bytes
        stream = self._new_stream(uncompressed)
        out: list[bytes | memoryview] = []
        crc = 0
        run: list[bytes | memoryview] = []
        for piece in pieces:
            if len(piece) < _LARGE_PIECE_BYTES:
                run.append(piece)
                continue
            if run:
                joined = b"".join(run)
                crc = zlib.crc32(joined, crc)
                out.append(stream.compress(joined))
                run = []
            crc = zlib.crc32(piece, crc)
            out.append(stream.compress(piece))
        if run:
            joined = b"".join(run)
            crc = zlib.crc32(joined, crc)
            out.append(stream.compress(joined))
        out.append(stream.flush())
        size = sum(len(part) if isinstance(part, bytes) else part.nbytes for part in out)
        name = _string(self._compression)
        head = b"".join((_CHUNK_HEAD.pack(OP_CHUNK, 8 + 8 + 8 + 4 + len(name) + 8 + size, self._chunk_start_ns,
                                          self._chunk_end_ns, uncompressed, crc), name, _U64.pack(size)))
        offset = self.bytes_written
        self._write(head, *(part for part in out if len(part)))
        self._chunk_indexes.append(_record(
            OP_CHUNK_INDEX, _U64.pack(self._chunk_start_ns), _U64.pack(self._chunk_end_ns), _U64.pack(offset),
            _U64.pack(len(head) + size), _U32.pack(0), _U64.pack(0), name, _U64.pack(size),
            _U64.pack(uncompressed)))
        if self._message_count == 0:
            self._start_ns, self._end_ns = self._chunk_start_ns, self._chunk_end_ns
        else:
            self._start_ns = min(self._start_ns, self._chunk_start_ns)
            self._end_ns = max(self._end_ns, self._chunk_end_ns)
        self._message_count += self._chunk_messages
        self._chunk_bytes = self._chunk_messages = 0

    def finish(self) -> None:
        """Close the open chunk, then DataEnd, the summary, the Footer and the closing magic."""
        self.close_chunk()
        self._write(_record(OP_DATA_END, _U32.pack(0)))  # data section CRC 0: not computed
        summary_start = self.bytes_written
        statistics = _record(
            OP_STATISTICS, _U64.pack(self._message_count), _U16.pack(len(self._schemas)),
            _U32.pack(len(self._channels)), _U32.pack(self._attachment_count), _U32.pack(self._metadata_count),
            _U32.pack(len(self._chunk_indexes)), _U64.pack(self._start_ns), _U64.pack(self._end_ns),
            _U32.pack(10 * len(self._message_counts)),
            b"".join(_U16.pack(channel) + _U64.pack(count) for channel, count in self._message_counts.items()))
        groups = [(OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels), (OP_STATISTICS, [statistics]),
                  (OP_CHUNK_INDEX, self._chunk_indexes), (OP_ATTACHMENT_INDEX, self._attachment_indexes),
                  (OP_METADATA_INDEX, self._metadata_indexes)]
        parts: list[bytes] = []
        offsets: list[bytes] = []
        position = summary_start
        for opcode, records in groups:
            if not records:
                continue
            group = b"".join(records)
            parts.append(group)
            offsets.append(_record(OP_SUMMARY_OFFSET, bytes((opcode,)), _U64.pack(position), _U64.pack(len(group))))
            position += len(group)
        summary_offset_start = position
        summary = b"".join(parts + offsets)
        footer_head = _RECORD.pack(OP_FOOTER, 8 + 8 + 4) + _U64.pack(summary_start) + _U64.pack(summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(summary, footer_head + _U32.pack(crc) + MAGIC)


__all__ = ["MAGIC", "MESSAGE_RECORD_OVERHEAD", "Compression", "McapWriter", "compressor"]
