"""Reading flight logs back, including files cut short by a kill, a crash or a full disk.

Why our own record loop rather than mcap's readers: the seeking reader needs the summary at the
end of the file, which a killed writer never wrote. mcap's StreamReader reads sequentially, but its
reads return short data without complaint when the file ends inside a record, and what it raises
then depends on where the cut falls: EndOfFile (mcap 1.6, a file cut every byte: 2/3 of the
offsets), struct.error (cut inside a record header: the other third), or a zstd error (cut inside a
compressed chunk's data). Here each record is framed first (opcode and length, then exactly
`length` bytes, checked against the file's size) and parsed only when complete; chunks are checked
against their CRC. So a file cut at any byte reads, without raising, as exactly the messages of its
complete chunks: a prefix of what was written.

Records are parsed with the MCAP spec's layouts (https://mcap.dev/spec) by a small bounds-checked
cursor. Message order is file order, which is the writer's enqueue order (see writer.py).

Payloads are decoded by the channel's message encoding: "json" (our JSON channels, and the JSON
RawImage with base64 data of format-1 files), "protobuf" for foxglove.RawImage channels (format 2,
decoded by hand: schemas.decode_raw_image). Other channels are skipped and counted. Chunks may be
zstd, lz4 (needs the lz4 package) or uncompressed.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import numpy as np
import zstandard

from companiond.flightlog import schemas as fmt
from companiond.flightlog.columns import ColumnsSchema

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""First and last 8 bytes of an MCAP file."""

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x09, 0x0C, 0x0F
_OP_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
             0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
             0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_MAX_CHUNK_BYTES = 1 << 31
"""A chunk claiming to decompress to more than this is treated as corrupt, not allocated."""

PathLike = str | os.PathLike[str]
"""A file path."""


class FlightLogFormatError(Exception):
    """The file is not an MCAP file at all (its first bytes are not the MCAP magic): the file's fault."""


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message read back."""

    topic: str
    """The channel's topic."""
    log_time_ns: int
    """The time the caller gave to write/write_image, nanoseconds."""
    sequence: int
    """The writer's run-wide enqueue counter (mod 2**32), 1 for a run's first message: increasing in
    file order; a gap is a message dropped before it reached the file."""
    payload: dict[str, Any]
    """The decoded JSON payload (non-finite floats restored); for an image (protobuf or JSON), the
    RawImage fields without `data` (timestamp {sec, nsec}, frame_id, width, height, encoding, step)."""
    image: np.ndarray | None = None
    """For an image topic the pixels, read-only: (h, w) uint16 for 16UC1, (h, w, 3) uint8 for rgb8."""
    schema_name: str = ""
    """The channel's schema name (foxglove.RawImage for images)."""

    @property
    def image_timestamp_ns(self) -> int | None:
        """For an image, its RawImage timestamp (the camera's time) in nanoseconds; otherwise None."""
        if self.schema_name != fmt.RAW_IMAGE_SCHEMA_NAME:
            return None
        stamp = self.payload["timestamp"]
        return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"])


@dataclass(frozen=True, slots=True)
class MessageHeader:
    """A message without its payload decoded (what the summary needs)."""

    topic: str
    """The channel's topic."""
    schema_name: str
    """The channel's schema name."""
    log_time_ns: int
    """Log time, nanoseconds."""
    sequence: int
    """The writer's sequence number (see LogMessage.sequence)."""
    data_bytes: int
    """Size of the stored payload, bytes."""


@dataclass(frozen=True, slots=True)
class LogScan:
    """What one pass over a file found."""

    path: str
    """The file read."""
    file_bytes: int
    """Its size, bytes."""
    valid_bytes: int
    """End of the last complete record: everything before it was read."""
    truncated: bool
    """True if the file has no complete footer (killed writer, crash, or still being written)."""
    stop_reason: str | None
    """Why reading stopped before a footer (None for a complete file)."""
    message_count: int
    """Messages read."""
    chunk_count: int
    """Complete chunks read (valid CRC)."""
    corrupt_chunks: int
    """Complete chunks skipped: CRC mismatch, undecompressible, or unparsable."""
    skipped_messages: int
    """Messages skipped: unknown channel (its record was in a skipped chunk) or not decodable."""
    config: str | None
    """The last configuration attachment in the file, or None."""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """Metadata records by name (the last of each name)."""


@dataclass(frozen=True, slots=True)
class LogRun:
    """The files of one run in a directory."""

    prefix: str
    """The writer's name prefix."""
    stamp: str
    """The run's UTC start, yyyymmddTHHMMSSZ."""
    paths: tuple[str, ...]
    """Its files, by rotation index."""
    file_bytes: int
    """Their total size, bytes."""


@dataclass(frozen=True, slots=True)
class _ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str
    image: bool
    columns: ColumnsSchema | None = None
    """A protobuf message of packed columns (columns.py), read from the schema's descriptor."""


class _Corrupt(Exception):
    """A complete record whose contents do not parse."""


class _Cursor:
    """Bounds-checked little-endian reads over one record's body."""

    __slots__ = ("_view", "_pos")

    def __init__(self, data: bytes | memoryview) -> None:
        self._view = memoryview(data)
        self._pos = 0

    def take(self, size: int) -> memoryview:
        end = self._pos + size
        if size < 0 or end > len(self._view):
            raise _Corrupt(f"field of {size} bytes at {self._pos} overruns a {len(self._view)}-byte record")
        view = self._view[self._pos:end]
        self._pos = end
        return view

    def u16(self) -> int:
        return int.from_bytes(self.take(2), "little")

    def u32(self) -> int:
        return int.from_bytes(self.take(4), "little")

    def u64(self) -> int:
        return int.from_bytes(self.take(8), "little")

    def string(self) -> str:
        try:
            return str(self.take(self.u32()), "utf-8")
        except UnicodeDecodeError as error:
            raise _Corrupt(str(error)) from error

    def blob4(self) -> memoryview:
        return self.take(self.u32())

    def blob8(self) -> memoryview:
        return self.take(self.u64())

    def string_map(self) -> dict[str, str]:
        inner = _Cursor(self.take(self.u32()))
        result = {}
        while not inner.at_end():
            key = inner.string()
            result[key] = inner.string()
        return result

    def at_end(self) -> bool:
        return self._pos >= len(self._view)


def _decompress(compression: str, data: memoryview, uncompressed_bytes: int) -> bytes | memoryview:
    if compression == "":
        return data
    if uncompressed_bytes > _MAX_CHUNK_BYTES:
        raise _Corrupt(f"chunk claims {uncompressed_bytes} uncompressed bytes")
    if compression == "zstd":
        try:
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_bytes)
        except zstandard.ZstdError as error:
            raise _Corrupt(f"zstd: {error}") from error
    if compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-untyped]
        except ImportError as error:  # a local problem, not the file's: say so rather than skip its chunks
            raise ImportError("this flight log has lz4-compressed chunks: reading it needs the lz4 package "
                              "(pip install lz4)") from error
        try:
            result: bytes = lz4.frame.decompress(data)
        except RuntimeError as error:  # lz4.frame reports corrupt frames as RuntimeError
            raise _Corrupt(f"lz4: {error}") from error
        return result
    raise _Corrupt(f"unsupported chunk compression {compression!r}")


class LogReader:
    """One flight log file (or any MCAP file of JSON and protobuf RawImage channels), read sequentially.

    Each of messages(), headers(), scan() and read_config() is a full pass from the start; after
    a pass has run to its end, `truncated`, `stop_reason`, `valid_bytes` and the counters describe
    it. `source` is a path or a seekable binary stream (not closed by close()).
    """

    def __init__(self, source: PathLike | BinaryIO) -> None:
        if isinstance(source, str | os.PathLike):
            self.path = os.fspath(source)
            self._stream: BinaryIO = open(self.path, "rb")
            self._owned = True
        else:
            name = getattr(source, "name", None)
            self.path = name if isinstance(name, str) else "<stream>"
            self._stream = source
            self._owned = False
        self._reset()

    def _reset(self) -> None:
        self.truncated: bool | None = None
        """None until a pass has reached the end of what can be read; then whether the footer is missing."""
        self.stop_reason: str | None = None
        """Why the last pass stopped before a footer, or None."""
        self.valid_bytes = 0
        """End of the last complete record of the last pass."""
        self.file_bytes = 0
        """Size of the file when the last pass started."""
        self.message_count = 0
        """Messages met by the last pass (before any topic filter)."""
        self.chunk_count = 0
        """Complete, valid chunks met by the last pass."""
        self.corrupt_chunks = 0
        """Complete chunks the last pass skipped (bad CRC, undecompressible, unparsable)."""
        self.skipped_messages = 0
        """Messages the last pass skipped (unknown channel, unknown encoding, undecodable)."""
        self.config: str | None = None
        """The last configuration attachment met by the last pass."""
        self.metadata: dict[str, dict[str, str]] = {}
        """Metadata records met by the last pass, by name."""
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, _ChannelInfo] = {}

    def close(self) -> None:
        """Close the file (if this reader opened it)."""
        if self._owned:
            self._stream.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ passes

    def messages(self, topics: Collection[str] | None = None, *, images: bool = True) -> Iterator[LogMessage]:
        """The messages of the file in file order (= the writer's enqueue order), decoded.

        `topics` keeps only those topics (None: all). Stops quietly at the end of the last complete
        record; see `truncated` afterwards. Messages that cannot be decoded are skipped and counted.
        images=False leaves `image` None for image topics (their payload still holds the metadata).
        """
        wanted = None if topics is None else frozenset(topics)
        for channel, sequence, log_time_ns, data in self._raw_messages():
            if wanted is not None and channel.topic not in wanted:
                continue
            image = None
            try:
                if channel.message_encoding == fmt.MESSAGE_ENCODING_PROTOBUF and channel.image:
                    payload, image = fmt.decode_raw_image(data, pixels=images)
                elif channel.message_encoding == fmt.MESSAGE_ENCODING_PROTOBUF and channel.columns is not None:
                    payload = channel.columns.decode(data)
                elif channel.message_encoding == fmt.MESSAGE_ENCODING_JSON:
                    payload = fmt.decode_json(data)
                    if channel.image:  # format 1: JSON RawImage, data in base64
                        if images:
                            image = fmt.decode_raw_image_json(payload)
                        payload = {key: value for key, value in payload.items() if key != "data"}
                else:
                    self.skipped_messages += 1
                    continue
            except (ValueError, KeyError, TypeError):
                self.skipped_messages += 1
                continue
            yield LogMessage(channel.topic, log_time_ns, sequence, payload, image, channel.schema_name)

    def headers(self, topics: Collection[str] | None = None) -> Iterator[MessageHeader]:
        """The messages without decoding their payloads (fast: for summaries)."""
        wanted = None if topics is None else frozenset(topics)
        for channel, sequence, log_time_ns, data in self._raw_messages():
            if wanted is None or channel.topic in wanted:
                yield MessageHeader(channel.topic, channel.schema_name, log_time_ns, sequence, len(data))

    def scan(self) -> LogScan:
        """One pass over every record (payloads not decoded): what the file holds and how it ends."""
        for _ in self._raw_messages():
            pass
        return self._result()

    def read_config(self) -> str | None:
        """The last configuration attachment, reading only the records outside chunks (fast)."""
        for _ in self._records(with_chunks=False):
            pass
        return self.config

    def topics(self) -> dict[str, str]:
        """Topic -> schema name of the channels the last pass met."""
        return {channel.topic: channel.schema_name for channel in self._channels.values()}

    def _result(self) -> LogScan:
        return LogScan(path=self.path, file_bytes=self.file_bytes, valid_bytes=self.valid_bytes,
                       truncated=bool(self.truncated), stop_reason=self.stop_reason,
                       message_count=self.message_count, chunk_count=self.chunk_count,
                       corrupt_chunks=self.corrupt_chunks, skipped_messages=self.skipped_messages,
                       config=self.config, metadata=dict(self.metadata))

    # ------------------------------------------------------------------------------------------ records

    def _raw_messages(self) -> Iterator[tuple[_ChannelInfo, int, int, bytes]]:
        for opcode, body in self._records(with_chunks=True):
            if opcode == _OP_CHUNK:
                yield from self._chunk_messages(body)
            elif opcode == _OP_MESSAGE:  # a message outside chunks (not ours: our writer always chunks)
                try:
                    message = self._message(body)
                except _Corrupt:
                    self.skipped_messages += 1
                    continue
                if message is not None:
                    yield message
            elif opcode == _OP_SCHEMA:
                self._schema(_Cursor(body))
            elif opcode == _OP_CHANNEL:
                self._channel(_Cursor(body))

    def _records(self, with_chunks: bool) -> Iterator[tuple[int, memoryview]]:
        """Complete top-level records (opcode, body) of the wanted kinds, in file order, until the
        footer or the first incomplete record. Attachments and metadata are handled here."""
        self._reset()
        stream = self._stream
        stream.seek(0, io.SEEK_END)
        size = self.file_bytes = stream.tell()
        stream.seek(0)
        wanted = {_OP_ATTACHMENT, _OP_METADATA}
        if with_chunks:
            wanted |= {_OP_CHUNK, _OP_MESSAGE, _OP_SCHEMA, _OP_CHANNEL}
        magic = stream.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if len(magic) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(magic):
                self._stop(f"the file ends inside the opening magic ({len(magic)} bytes)")
                return
            raise FlightLogFormatError(f"{self.path}: not an MCAP file (it starts with {magic[:8]!r})")
        offset = self.valid_bytes = len(MCAP_MAGIC)
        while True:
            head = stream.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                self._stop("the file ends before its footer" if not head
                           else f"the file ends inside a record header at byte {offset}")
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            name = _OP_NAMES.get(opcode, f"opcode 0x{opcode:02x}")
            if opcode == 0:
                self._stop(f"invalid record opcode 0 at byte {offset} (a zero-filled tail after a power loss?)")
                return
            end = offset + _RECORD_HEAD.size + length
            if end > size:
                self._stop(f"the file ends inside a {name} record at byte {offset} "
                           f"({size - offset - _RECORD_HEAD.size} of {length} bytes present)")
                return
            if opcode in wanted or opcode == _OP_FOOTER:
                body = stream.read(length)
                if len(body) < length:  # the file shrank under us
                    self._stop(f"the file ends inside a {name} record at byte {offset}")
                    return
                view = memoryview(body)
                if opcode == _OP_ATTACHMENT:
                    self._attachment(view)
                elif opcode == _OP_METADATA:
                    self._metadata(view)
                elif opcode != _OP_FOOTER:
                    yield opcode, view
            else:
                stream.seek(length, io.SEEK_CUR)
            offset = self.valid_bytes = end
            if opcode == _OP_FOOTER:
                if stream.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                    self.valid_bytes += len(MCAP_MAGIC)
                    self.truncated = False
                    self.stop_reason = None
                else:
                    self._stop("the file ends inside its closing magic")
                return

    def _stop(self, reason: str) -> None:
        self.truncated = True
        self.stop_reason = reason

    def _chunk_messages(self, body: memoryview) -> Iterator[tuple[_ChannelInfo, int, int, bytes]]:
        try:
            cursor = _Cursor(body)
            cursor.u64()  # message start time
            cursor.u64()  # message end time
            uncompressed_bytes = cursor.u64()
            crc = cursor.u32()
            compression = cursor.string()
            records = _decompress(compression, cursor.blob8(), uncompressed_bytes)
            if len(records) != uncompressed_bytes:
                raise _Corrupt(f"chunk decompressed to {len(records)} bytes, expected {uncompressed_bytes}")
            if crc != 0 and zlib.crc32(records) != crc:
                raise _Corrupt("chunk CRC mismatch")
        except _Corrupt:
            self.corrupt_chunks += 1
            return
        self.chunk_count += 1
        view = memoryview(records)
        position = 0
        try:
            while position < len(view):
                if position + _RECORD_HEAD.size > len(view):
                    raise _Corrupt("record header overruns the chunk")
                opcode, length = _RECORD_HEAD.unpack_from(view, position)
                start = position + _RECORD_HEAD.size
                position = start + length
                if position > len(view):
                    raise _Corrupt("record overruns the chunk")
                inner = view[start:position]
                if opcode == _OP_MESSAGE:
                    message = self._message(inner)
                    if message is not None:
                        yield message
                elif opcode == _OP_SCHEMA:
                    self._schema(_Cursor(inner))
                elif opcode == _OP_CHANNEL:
                    self._channel(_Cursor(inner))
        except _Corrupt:
            self.corrupt_chunks += 1  # CRC-valid but unparsable: not our writer's file

    def _message(self, body: memoryview) -> tuple[_ChannelInfo, int, int, bytes] | None:
        if len(body) < _MESSAGE_HEAD.size:
            raise _Corrupt("message record too short")
        channel_id, sequence, log_time_ns, _publish_time_ns = _MESSAGE_HEAD.unpack_from(body)
        self.message_count += 1
        channel = self._channels.get(channel_id)
        if channel is None:
            self.skipped_messages += 1
            return None
        return channel, sequence, log_time_ns, bytes(body[_MESSAGE_HEAD.size:])

    def _schema(self, cursor: _Cursor) -> None:
        try:
            schema_id = cursor.u16()
            name = cursor.string()
            encoding = cursor.string()
            data = bytes(cursor.blob4())
        except _Corrupt:
            return
        self._schemas[schema_id] = (name, encoding, data)

    def _channel(self, cursor: _Cursor) -> None:
        try:
            channel_id = cursor.u16()
            schema_id = cursor.u16()
            topic = cursor.string()
            message_encoding = cursor.string()
        except _Corrupt:
            return
        schema_name, schema_encoding, schema_data = self._schemas.get(schema_id, ("", "", b""))
        image = schema_name == fmt.RAW_IMAGE_SCHEMA_NAME
        columns = None
        if not image and message_encoding == fmt.MESSAGE_ENCODING_PROTOBUF \
                and schema_encoding == fmt.SCHEMA_ENCODING_PROTOBUF:
            try:
                columns = ColumnsSchema.from_descriptor(schema_data, schema_name)
            except (ValueError, UnicodeDecodeError):
                columns = None  # another writer's protobuf message: its messages are skipped (counted)
        self._channels[channel_id] = _ChannelInfo(topic, message_encoding, schema_name, image, columns)

    def _attachment(self, body: memoryview) -> None:
        try:
            cursor = _Cursor(body)
            cursor.u64()  # log time
            cursor.u64()  # create time
            name = cursor.string()
            cursor.string()  # media type
            data = cursor.blob8()
        except _Corrupt:
            return
        if name == fmt.CONFIG_ATTACHMENT_NAME:
            self.config = str(data, "utf-8", errors="replace")

    def _metadata(self, body: memoryview) -> None:
        try:
            cursor = _Cursor(body)
            name = cursor.string()
            self.metadata[name] = cursor.string_map()
        except _Corrupt:
            return


# ---------------------------------------------------------------------------------------------- functions


def _as_paths(paths: PathLike | Sequence[PathLike]) -> list[str]:
    if isinstance(paths, str | os.PathLike):
        return [os.fspath(paths)]
    return [os.fspath(path) for path in paths]


def read_messages(paths: PathLike | Sequence[PathLike], topics: Collection[str] | None = None, *,
                  images: bool = True) -> Iterator[LogMessage]:
    """The messages of one file or of several files in the order given (a run: `run_files`).

    Truncated files are read up to their last complete chunk without raising; use LogReader or
    scan() to learn whether a file was truncated. `images` as in LogReader.messages.
    """
    for path in _as_paths(paths):
        with LogReader(path) as reader:
            yield from reader.messages(topics, images=images)


def scan(path: PathLike) -> LogScan:
    """One pass over a file: counts, whether it is truncated and why, its configuration."""
    with LogReader(path) as reader:
        return reader.scan()


def read_config(path: PathLike) -> str | None:
    """The configuration stored in the file (the last attachment_config), or None."""
    with LogReader(path) as reader:
        return reader.read_config()


def run_files(path: PathLike) -> list[str]:
    """All files of the run `path` belongs to (same directory, prefix and stamp), by rotation index.

    Raises ValueError if `path`'s name is not a flight log file name.
    """
    path = os.fspath(path)
    parsed = fmt.parse_file_name(os.path.basename(path))
    if parsed is None:
        raise ValueError(f"{path!r} is not named like a flight log file (<prefix>-<yyyymmddTHHMMSSZ>-<nnn>.mcap)")
    directory = os.path.dirname(path) or "."
    found = []
    for name in os.listdir(directory):
        other = fmt.parse_file_name(name)
        if other is not None and other.run_key == parsed.run_key:
            found.append((other.index, os.path.join(os.path.dirname(path), name)))
    return [name for _, name in sorted(found)]


def list_runs(directory: PathLike, prefix: str | None = None) -> list[LogRun]:
    """The runs in `directory` (optionally of one prefix), oldest stamp first."""
    directory = os.fspath(directory)
    runs: dict[tuple[str, str], list[tuple[int, str, int]]] = {}
    for name in os.listdir(directory):
        parsed = fmt.parse_file_name(name)
        if parsed is None or (prefix is not None and parsed.prefix != prefix):
            continue
        path = os.path.join(directory, name)
        try:
            size = os.stat(path).st_size
        except OSError:
            continue
        runs.setdefault(parsed.run_key, []).append((parsed.index, path, size))
    return [LogRun(prefix=key[0], stamp=key[1], paths=tuple(path for _, path, _ in sorted(files)),
                   file_bytes=sum(size for _, _, size in files))
            for key, files in sorted(runs.items(), key=lambda item: (item[0][1], item[0][0]))]


__all__ = ["MCAP_MAGIC", "FlightLogFormatError", "LogMessage", "LogReader", "LogRun", "LogScan", "MessageHeader",
           "list_runs", "read_config", "read_messages", "run_files", "scan"]
