"""The flight log writer: MCAP files written by one background thread, fed by a bounded queue.

Why it is built this way:
- The 500 Hz control path must never wait for a disk (an SD card stalls for hundreds of ms). Callers
  only take a lock and append to a bounded deque; the first message after a rest wakes the worker,
  which then lets a batch gather for batch_period_s (waking a thread costs the caller 10-90 us,
  appending ~1 us). Everything that can be deferred (protobuf framing of images, MCAP records,
  compression, writes) happens in the `flight-log` thread, which takes queued messages in batches.
  `write` encodes a JSON payload on the caller's thread (a few microseconds; it snapshots a dict the
  caller may reuse, and a payload that cannot be stored raises where the bug is); `write_deferred`
  and `write_built` leave the encoding, and even the building of the payload, to the writer thread
  (what the daemon's recorder does: its callers only enqueue). Images are enqueued as the
  (read-only by contract) array itself: no copy, no encoding.
- Telemetry drops the oldest (DESIGN.md): when the queue is full (in messages or in bytes) the
  oldest queued message is dropped and counted. Every message gets a run-wide sequence number when
  it is enqueued, so a drop is also visible in the file as a gap in `sequence`.
- A kill -9 or a crash must cost at most the last fraction of a second: the chunk in progress is
  closed and the file flushed to the OS at least every `flush_period_s`. The file then ends without
  its summary; the reader reads such a file up to its last complete chunk.
- A disk error never reaches the caller: the worker counts it, logs it once, drops what it cannot
  write (counted), and retries with a new file every `retry_period_s`. Only the construction raises,
  for a directory or first file that cannot be created: that is the caller's (configuration's) fault.
- Every file stands alone: each starts with the configuration as an attachment and its schemas and
  channels are registered inside it, so one rotated file can be replayed without its neighbours.
- The MCAP records are written by mcap_writer.py, not the mcap package's Writer, whose zstd level is
  fixed at 3 (see mcap_writer.py for why, and docs/flight-log.md for what each level costs).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import operator
import os
import stat
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Literal

import numpy as np

from companiond.flightlog import schemas as fmt
from companiond.flightlog.mcap_writer import MESSAGE_RECORD_OVERHEAD, McapWriter, compressor

log = logging.getLogger(__name__)

MIB = 1 << 20
"""One mebibyte."""
GIB = 1 << 30
"""One gibibyte."""

_LIBRARY = f"companiond.flightlog/{fmt.FORMAT_VERSION}"
"""The Header record's library field."""
_BATCH_MESSAGES = 256
_BATCH_BYTES = 1 * MIB
"""The worker takes up to this many messages (and, past the first, this many payload bytes) from the
queue per lock hold: the per-message lock, checks and clock reads were most of a small JSON message's
writer-thread CPU. A batch taken is no longer subject to drop-oldest: the bounds grow by at most this."""


class FlightLogError(Exception):
    """The flight log cannot be started (a local problem: directory, permissions, settings)."""


@dataclass(frozen=True, slots=True)
class FlightLogSettings:
    """Where and how the flight log is written."""

    directory: str
    """Directory of the log files; created (with parents) if missing."""
    max_file_bytes: int = 256 * MIB
    """A file is finished and the next one started when its size would pass this (data section;
    the summary written at the end adds a few kB). Rotation keeps each file small enough to copy."""
    max_total_bytes: int | None = 4 * GIB
    """When a file is started, the oldest files of this writer's naming pattern (same prefix) are
    deleted until they and the new file's full max_file_bytes fit in this; files of other runs go
    first, then this run's lowest indices; the file being written and other files are never
    touched. None: never delete."""
    chunk_bytes: int = 1 * MIB
    """A chunk (the unit of compression and of loss in a crash) is closed when its uncompressed
    messages reach this size."""
    flush_period_s: float = 0.5
    """The chunk in progress is also closed, and the file flushed to the OS, at least this often
    while messages arrive: a kill -9 loses at most about this much (the OS keeps what was flushed)."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    """Chunk compression (lossless). zstd at compression_level; lz4 (lz4 frame, fast mode) needs the lz4
    package and costs a little less CPU than zstd level 1 for a third more bytes (docs/flight-log.md)."""
    compression_level: int = 1
    """zstd level, 1 (fastest) to 22. A QVGA depth frame costs the writer thread 0.3-0.55 ms at level 1,
    0.8-1.2 ms at level 3 (the mcap package's fixed level) for 17 % fewer bytes. Ignored by lz4 and none."""
    queue_messages: int = 4096
    """Bound of the queue between the callers and the writer thread, in messages; when full the
    oldest queued message is dropped and counted."""
    queue_bytes: int = 64 * MIB
    """Bound of the same queue in payload bytes (JSON text, image pixels): 4096 VGA depth frames
    would be 2.5 GB, so images are bounded by size too. The newest message is always kept."""
    retry_period_s: float = 1.0
    """After a write error, a new file is tried at most this often (while messages arrive)."""
    batch_period_s: float = 0.2
    """The writer thread, woken by the first message after a rest, lets messages gather this long
    before it takes them: one thread wake-up per batch instead of one per message (a wake-up costs
    the caller 10-90 us), and few warm passes instead of many cold ones: in the daemon at full rates
    0.2 s costs the log a third less CPU than 0.02 s (longer gains nothing more). Adds at
    most this much to the loss window of flush_period_s (it is capped at flush_period_s). 0: no wait."""

    def __post_init__(self) -> None:
        problems = []
        if not self.directory:
            problems.append("directory must not be empty")
        if self.chunk_bytes < 1024:
            problems.append(f"chunk_bytes must be >= 1024, got {self.chunk_bytes}")
        if self.max_file_bytes < self.chunk_bytes:
            problems.append(f"max_file_bytes ({self.max_file_bytes}) must be >= chunk_bytes ({self.chunk_bytes})")
        if self.max_total_bytes is not None and self.max_total_bytes < self.max_file_bytes:
            problems.append(f"max_total_bytes ({self.max_total_bytes}) must be >= max_file_bytes "
                            f"({self.max_file_bytes}) or None")
        if not self.flush_period_s > 0.0:
            problems.append(f"flush_period_s must be > 0, got {self.flush_period_s}")
        if self.compression not in ("zstd", "lz4", "none"):
            problems.append(f"compression must be 'zstd', 'lz4' or 'none', got {self.compression!r}")
        if isinstance(self.compression_level, bool) or not isinstance(self.compression_level, int) \
                or not 1 <= self.compression_level <= 22:
            problems.append(f"compression_level must be an int in [1, 22], got {self.compression_level!r}")
        if self.queue_messages < 1 or self.queue_bytes < 1:
            problems.append("queue_messages and queue_bytes must be >= 1")
        if not self.retry_period_s > 0.0:
            problems.append(f"retry_period_s must be > 0, got {self.retry_period_s}")
        if not 0.0 <= self.batch_period_s < math.inf:
            problems.append(f"batch_period_s must be >= 0 and finite, got {self.batch_period_s}")
        if problems:
            raise ValueError("FlightLogSettings: " + "; ".join(problems))


@dataclass(frozen=True, slots=True)
class FlightLogStats:
    """Counters of one writer since it was built (a snapshot: the worker's fields may lag a message)."""

    messages_enqueued: int
    """Messages accepted by write/write_image (each got a sequence number)."""
    messages_written: int
    """Messages in chunks handed to the OS (what a kill -9 can no longer take away)."""
    messages_dropped_queue_full: int
    """Oldest queued messages dropped because the queue was full (messages or bytes)."""
    messages_dropped_closed: int
    """Writes after close(), ignored."""
    messages_lost_write_error: int
    """Messages that were dequeued but could not be written (disk full, I/O error, no file open)."""
    write_errors: int
    """Errors of the writer thread: writes, flushes, opens, deletions; see last_error."""
    bytes_written: int
    """Bytes written to files (all files of this writer, including deleted ones)."""
    files_opened: int
    """Files started (the first, rotations, and new files after errors)."""
    files_deleted: int
    """Old files deleted to respect max_total_bytes."""
    queue_messages: int
    """Messages waiting in the queue now."""
    queue_bytes: int
    """Payload bytes waiting in the queue now."""
    current_file: str | None
    """The file being written, or None (after an error, until a retry succeeds; after close)."""
    last_error: str | None
    """The last writer-thread error, as text, or None."""
    worker_cpu_s: float
    """CPU time used by the writer thread so far (time.thread_time), seconds; updated when the thread
    goes idle and at each chunk close."""


@dataclass(frozen=True, slots=True)
class _Channel:
    """A topic as registered by the callers: immutable, hashable, shared by all files of the run."""

    topic: str
    schema_name: str
    schema_data: bytes
    image: bool
    protobuf: bool = False
    """Messages the caller's `build` encodes as protobuf (bytes) itself (register_protobuf); images are
    protobuf too, framed here."""


@dataclass(slots=True)
class _FlushWaiter:
    target_sequence: int
    done: threading.Event = field(default_factory=threading.Event)


@dataclass(slots=True)
class _OpenFile:
    path: str
    stream: BinaryIO
    mcap: McapWriter
    channel_ids: dict[str, int] = field(default_factory=dict)
    """By topic (a topic keeps one schema for the run): a str hashes faster than the _Channel dataclass."""
    schema_ids: dict[tuple[str, bytes], int] = field(default_factory=dict)
    messages: int = 0


def _open_exclusive(path: str) -> BinaryIO:
    """The default opener: a new buffered binary file; never truncates an existing one."""
    return open(path, "xb")


@dataclass(frozen=True, slots=True)
class _Deferred:
    """A message the writer thread builds (`build(*args)`: a JSON payload, or a protobuf message's
    bytes) and encodes (write_deferred, write_built)."""

    build: Callable[..., Any]
    args: tuple[Any, ...]


def _as_is(payload: dict[str, Any]) -> dict[str, Any]:
    return payload


def _encoded(channel: _Channel, built: Any) -> bytes:
    """What `build` returned, as the channel stores it: JSON text, or the protobuf bytes as they are."""
    if not channel.protobuf:
        return fmt.encode_json(built)
    if not isinstance(built, bytes):
        raise TypeError(f"a protobuf topic's build returns bytes, got {type(built).__name__}")
    return built


_DEFERRED_BYTES_ESTIMATE = 512
"""What a deferred payload counts against queue_bytes before it is encoded (a step record's size)."""
_GIL_BREAK_EVERY = 16
"""The writer thread lets other threads take the GIL after this many encodings of a batch (encoding
holds it; without a break a batch of 256 could keep the event loop waiting for milliseconds)."""


class FlightLogWriter:
    """Writes the flight log: JSON messages and images to MCAP files, off the caller's thread.

    Every public method is thread-safe and cheap; write/write_image never block on I/O and never
    raise for a full queue or a disk problem (see stats()). Use as a context manager, sync or async,
    or call close(). `clock_wall_ns` (default time.time_ns) names the files (UTC) and stamps the
    configuration attachment (it is called from the writer thread too); `open_file(path)` (default:
    exclusive create of a buffered binary file) is for fault injection in tests.
    """

    def __init__(self, settings: FlightLogSettings, clock_wall_ns: Callable[[], int] | None = None,
                 name_prefix: str = "companiond", *, open_file: Callable[[str], BinaryIO] | None = None) -> None:
        if not fmt.valid_prefix(name_prefix):
            raise ValueError(f"name_prefix must be letters, digits, '_', '.', '-' (not starting with one of the "
                             f"last three), got {name_prefix!r}")
        self._settings = settings
        self._clock_wall_ns = clock_wall_ns or time.time_ns
        self._prefix = name_prefix
        self._open_file = open_file or _open_exclusive
        self._directory = os.path.abspath(settings.directory)
        try:
            os.makedirs(self._directory, exist_ok=True)
        except OSError as error:
            raise FlightLogError(f"cannot create the flight log directory {self._directory!r}: "
                                 f"{error.strerror or error}") from error
        if not os.access(self._directory, os.W_OK | os.X_OK):
            raise FlightLogError(f"the flight log directory {self._directory!r} is not writable")
        try:
            self._stamp = self._free_stamp(fmt.format_stamp(self._clock_wall_ns()))
        except OSError as error:
            raise FlightLogError(f"cannot list the flight log directory {self._directory!r}: {error}") from error
        try:
            compressor(settings.compression, settings.compression_level)  # lz4 without its package: say so now
        except ImportError as error:
            raise FlightLogError(str(error)) from error

        # shared with the callers, under _lock
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._channels: dict[str, _Channel] = {}
        self._queue: deque[tuple[int, _Channel, int, Any, int]] = deque()
        self._queued_bytes = 0
        self._sequence = 0
        self._dropped_full = 0
        self._dropped_closed = 0
        self._config_text: str | None = None
        self._config_new: str | None = None
        self._flush_waiters: list[_FlushWaiter] = []
        self._worker_idle = False
        self._collecting = False
        self._closed = False
        self._high_messages = max(1, settings.queue_messages // 2)
        self._high_bytes = max(1, settings.queue_bytes // 2)

        # owned by the worker (the constructor's first open happens before it starts)
        self._file: _OpenFile | None = None
        self._index = 0
        self._pending_bytes = 0
        self._pending_messages = 0
        self._chunk_started_s: float | None = None
        self._collect_until_s: float | None = None
        self._draining = False
        self._retry_at_s = 0.0
        self._error_logged = False
        self._written = 0
        self._lost = 0
        self._write_errors = 0
        self._closed_bytes = 0
        self._files_opened = 0
        self._files_deleted = 0
        self._last_error: str | None = None
        self._worker_cpu_s = 0.0
        self._paths: list[str] = []

        try:
            self._open_next()
        except OSError as error:
            raise FlightLogError(f"cannot start a flight log file in {self._directory!r}: {error}") from error
        self._thread = threading.Thread(target=self._run, name="flight-log", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------------ callers' API

    @property
    def settings(self) -> FlightLogSettings:
        """The settings this writer was built with."""
        return self._settings

    @property
    def run_stamp(self) -> str:
        """The UTC stamp shared by this run's file names (yyyymmddTHHMMSSZ)."""
        return self._stamp

    def register_json(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        """Declare `topic` as JSON messages of the JSON schema `schema` called `schema_name`.

        Needed once before the topic's first write; registering the same again is a no-op, a
        different schema for a registered topic raises ValueError.
        """
        if not topic or not isinstance(topic, str):
            raise ValueError(f"a topic is a non-empty string, got {topic!r}")
        if not schema_name:
            raise ValueError(f"topic {topic!r}: the schema needs a name")
        self._register(_Channel(topic, schema_name, fmt.encode_schema(schema), image=False))

    def register_protobuf(self, topic: str, schema_name: str, descriptor: bytes) -> None:
        """Declare `topic` as protobuf messages of the message `schema_name` (its full name) declared in
        `descriptor`, a serialized FileDescriptorSet (e.g. columns.ColumnsSchema.descriptor); they are
        written with `write_built`, whose `build` returns the message's bytes. Same rules as register_json."""
        if not topic or not isinstance(topic, str):
            raise ValueError(f"a topic is a non-empty string, got {topic!r}")
        if not schema_name or not isinstance(descriptor, bytes) or not descriptor:
            raise ValueError(f"topic {topic!r}: the schema needs a name and a descriptor")
        self._register(_Channel(topic, schema_name, descriptor, image=False, protobuf=True))

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        """Enqueue one JSON message on a registered topic (encoded now: the dict may be reused after).

        `log_time_ns` is the message's time, nanoseconds (an int in [0, 2**64)); Foxglove shows it
        as a date, so a wall-clock-based time reads best there. Raises ValueError for an
        unregistered topic or time and TypeError for a payload that JSON cannot hold; a full queue
        drops the oldest message instead (counted).
        """
        channel, time_ns = self._message_channel(topic, log_time_ns)
        data = fmt.encode_json(payload)
        self._enqueue(channel, time_ns, data, len(data))

    def write_deferred(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        """`write`, with the JSON encoding done by the writer thread: off the caller's thread (the event
        loop's IMU path), at about the same CPU in all. The payload must not change after the call (build
        it fresh, of immutable values); one the format cannot hold is counted as lost and recorded as an
        error by the writer thread instead of raising here."""
        self.write_built(topic, log_time_ns, _as_is, payload)

    def write_built(self, topic: str, log_time_ns: int, build: Callable[..., Any], *args: Any) -> None:
        """The message `build(*args)`, which the writer thread calls: the caller only enqueues (the
        payload is built off its thread too). On a JSON topic `build` returns the payload dict, on a
        protobuf one (register_protobuf) the message's bytes. `args` must not change after the call
        (frozen dataclasses, tuples, lists handed over); an exception of `build`, or what the topic
        cannot hold, is counted as a lost message and recorded as an error."""
        channel, time_ns = self._message_channel(topic, log_time_ns, protobuf=True)
        self._enqueue(channel, time_ns, _Deferred(build, args), _DEFERRED_BYTES_ESTIMATE)

    def _message_channel(self, topic: str, log_time_ns: int, protobuf: bool = False) -> tuple[_Channel, int]:
        """The registered JSON (or, with protobuf, also protobuf) channel of `topic` and the checked time
        (ValueError otherwise)."""
        channel = self._channels.get(topic)
        if channel is None or channel.image or (channel.protobuf and not protobuf):
            raise ValueError(f"topic {topic!r} is not registered for JSON messages (register_json first)"
                             if not protobuf else f"topic {topic!r} is not registered for JSON or protobuf "
                             "messages (register_json or register_protobuf first)")
        time_ns = operator.index(log_time_ns)
        if not 0 <= time_ns < 1 << 64:
            raise ValueError(f"log_time_ns must be in [0, 2**64), got {log_time_ns}")
        return channel, time_ns

    def write_image(self, topic: str, log_time_ns: int, image: np.ndarray, frame_id: str, timestamp_ns: int) -> None:
        """Enqueue one image as a foxglove.RawImage: (h, w) uint16 depth (16UC1) or (h, w, 3) uint8 RGB (rgb8).

        The array itself is queued, not a copy: it must not change afterwards (the drivers' frames
        are read-only). A writeable array is copied first (costs a memcpy on this thread). The
        protobuf message is framed by the writer thread around the array's own bytes. `timestamp_ns`
        is the image's own time (RawImage timestamp, >= 0). The topic is registered with the protobuf
        RawImage schema on first use.
        """
        if not isinstance(image, np.ndarray):
            raise TypeError(f"write_image takes a numpy array, got {type(image).__name__}")
        if fmt.image_encoding(image) is None or image.size == 0:
            raise ValueError(f"write_image takes a non-empty (h, w) uint16 or (h, w, 3) uint8 array, "
                             f"got {image.shape} {image.dtype}")
        time_ns, stamp_ns = operator.index(log_time_ns), operator.index(timestamp_ns)
        if not (0 <= time_ns < 1 << 64 and 0 <= stamp_ns < 1 << 64):
            raise ValueError(f"log_time_ns and timestamp_ns must be in [0, 2**64), got {log_time_ns}, {timestamp_ns}")
        if not isinstance(frame_id, str):
            raise TypeError(f"frame_id is a str, got {type(frame_id).__name__}")
        try:
            frame_id.encode()
        except UnicodeEncodeError as error:  # the protobuf string is UTF-8: refuse here, not in the writer thread
            raise ValueError(f"frame_id must be encodable as UTF-8, got {frame_id!r}") from error
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(_Channel(topic, fmt.RAW_IMAGE_SCHEMA_NAME, fmt.RAW_IMAGE_DESCRIPTOR, image=True))
        if not channel.image:
            raise ValueError(f"topic {topic!r} is registered for JSON messages, not images")
        if image.flags.writeable:
            image = image.copy()
            image.flags.writeable = False
        self._enqueue(channel, time_ns, (image, frame_id, stamp_ns), image.nbytes)

    def attach_config(self, text: str) -> None:
        """Store the configuration `text` in the current file now and at the start of every later file."""
        if not isinstance(text, str):
            raise TypeError(f"the configuration is text, got {type(text).__name__}")
        with self._cond:
            self._config_text = text
            self._config_new = text
            self._wake()

    def flush(self, timeout_s: float | None = None) -> bool:
        """Block until everything enqueued before this call is written and flushed to the OS.

        Returns False if that did not happen within `timeout_s`. Not needed in normal operation
        (the writer flushes every flush_period_s); for tests and before a deliberate shutdown.
        """
        with self._cond:
            if not self._thread.is_alive():
                return True
            waiter = _FlushWaiter(self._sequence)
            self._flush_waiters.append(waiter)
            self._wake()
        return waiter.done.wait(timeout_s)

    def stats(self) -> FlightLogStats:
        """The counters (see FlightLogStats)."""
        with self._lock:
            enqueued, dropped_full, dropped_closed = self._sequence, self._dropped_full, self._dropped_closed
            queued, queued_bytes = len(self._queue), self._queued_bytes
        current = self._file
        return FlightLogStats(
            messages_enqueued=enqueued, messages_written=self._written,
            messages_dropped_queue_full=dropped_full, messages_dropped_closed=dropped_closed,
            messages_lost_write_error=self._lost, write_errors=self._write_errors,
            bytes_written=self._closed_bytes + (current.mcap.bytes_written if current is not None else 0),
            files_opened=self._files_opened, files_deleted=self._files_deleted, queue_messages=queued,
            queue_bytes=queued_bytes, current_file=current.path if current is not None else None,
            last_error=self._last_error, worker_cpu_s=self._worker_cpu_s)

    def paths(self) -> list[str]:
        """The files this writer started and has not deleted, oldest first."""
        return list(self._paths)

    def close(self, timeout_s: float | None = 10.0) -> bool:
        """Write what is queued, finish the file (summary and footer) and stop the thread.

        Later writes are ignored (counted). Returns False if the thread did not finish within
        `timeout_s` (a hung disk); the file then lacks its summary but reads as a truncated file.
        """
        with self._cond:
            self._closed = True
            self._wake()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("flight log: the writer thread did not finish within %s s; %s may lack its summary",
                        timeout_s, self._file.path if self._file else "the last file")
            return False
        return True

    async def aclose(self, timeout_s: float | None = 10.0) -> bool:
        """close() in a worker thread, so that the event loop keeps running while the queue drains."""
        return await asyncio.to_thread(self.close, timeout_s)

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    async def __aenter__(self) -> FlightLogWriter:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    # ------------------------------------------------------------------------------------------ caller side

    def _register(self, channel: _Channel) -> _Channel:
        with self._lock:
            existing = self._channels.get(channel.topic)
            if existing is None:
                self._channels[channel.topic] = channel
                return channel
        if existing != channel:
            raise ValueError(f"topic {channel.topic!r} is already registered with schema {existing.schema_name!r}"
                             f"{' (image)' if existing.image else ''}; a topic keeps one schema")
        return existing

    def _enqueue(self, channel: _Channel, log_time_ns: int, data: Any, size_bytes: int) -> None:
        settings = self._settings
        with self._cond:
            if self._closed:
                self._dropped_closed += 1
                return
            self._sequence += 1
            queue = self._queue
            queue.append((self._sequence, channel, log_time_ns, data, size_bytes))
            self._queued_bytes += size_bytes
            while len(queue) > settings.queue_messages or (self._queued_bytes > settings.queue_bytes
                                                            and len(queue) > 1):
                self._queued_bytes -= queue.popleft()[4]
                self._dropped_full += 1
            if self._worker_idle:  # the first message after a rest starts a batch
                self._worker_idle = False
                self._cond.notify()
            elif self._collecting and (len(queue) >= self._high_messages or self._queued_bytes >= self._high_bytes):
                self._collecting = False  # half full: take the batch now rather than drop
                self._cond.notify()

    def _wake(self) -> None:
        """Wake the worker now if it rests or gathers a batch (call with the lock held; for flush, config, close)."""
        if self._worker_idle or self._collecting:
            self._worker_idle = self._collecting = False
            self._cond.notify()

    # ------------------------------------------------------------------------------------------ worker

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as error:  # a bug: keep the process flying, make it visible
            self._record_error(error, "the writer thread stopped")
            raise
        finally:
            self._worker_cpu_s = time.thread_time()
            with self._lock:
                waiters, self._flush_waiters = self._flush_waiters, []
            for waiter in waiters:
                waiter.done.set()

    def _loop(self) -> None:
        batch_s = min(self._settings.batch_period_s, self._settings.flush_period_s)
        while True:
            batch: list[tuple[int, _Channel, int, Any, int]] = []
            config = None
            ready: list[_FlushWaiter] = []
            closing = False
            with self._cond:
                while True:
                    if self._flush_waiters:
                        head = self._queue[0][0] if self._queue else None
                        ready = [w for w in self._flush_waiters if head is None or head > w.target_sequence]
                        if ready:
                            self._flush_waiters = [w for w in self._flush_waiters if w not in ready]
                            break
                    if self._config_new is not None:
                        config, self._config_new = self._config_new, None
                        break
                    now_s = time.monotonic()
                    due_s = self._flush_due_in_s(now_s)
                    if self._queue:
                        if not self._draining:
                            # woken by the first message after a rest: let a batch gather (one wake-up per
                            # batch, not per message), unless someone waits, or a flush or close is due
                            if self._collect_until_s is None:
                                self._collect_until_s = now_s + batch_s
                            wait_s = self._collect_until_s - now_s if due_s is None else \
                                min(self._collect_until_s - now_s, due_s)
                            if wait_s > 0.0 and not self._closed and not self._flush_waiters:
                                self._collecting = True
                                self._cond.wait(wait_s)
                                self._collecting = False
                                continue
                            self._draining = True
                            self._collect_until_s = None
                        queue, taken_bytes = self._queue, 0
                        while queue and len(batch) < _BATCH_MESSAGES and taken_bytes < _BATCH_BYTES:
                            item = queue.popleft()
                            taken_bytes += item[4]
                            batch.append(item)
                        self._queued_bytes -= taken_bytes
                        break
                    self._draining = False
                    if self._closed:
                        closing = True
                        break
                    if due_s is not None and due_s <= 0.0:
                        break
                    self._worker_cpu_s = time.thread_time()
                    self._worker_idle = True
                    self._cond.wait(due_s)
                    self._worker_idle = False
            if closing:
                self._finish_file()
                return
            if batch:
                for index, item in enumerate(batch):
                    self._write_item(item)
                    if index % _GIL_BREAK_EVERY == _GIL_BREAK_EVERY - 1:
                        time.sleep(0)  # releases the GIL: the event loop's callbacks go first
            elif config is not None:
                self._write_config(config)
            elif ready:
                self._close_chunk()
                for waiter in ready:
                    waiter.done.set()
            due_s = self._flush_due_in_s(time.monotonic())
            if due_s is not None and due_s <= 0.0:
                self._close_chunk()

    def _flush_due_in_s(self, now_s: float) -> float | None:
        if self._chunk_started_s is None:
            return None
        return self._chunk_started_s + self._settings.flush_period_s - now_s

    def _write_item(self, item: tuple[int, _Channel, int, Any, int]) -> None:
        sequence, channel, log_time_ns, data, _ = item
        if self._file is None and not self._reopen():
            self._lost += 1
            return
        if channel.image:
            try:
                image, frame_id, stamp_ns = data
                data = fmt.raw_image_parts(image, frame_id, stamp_ns)  # pieces: the pixels are not copied here
                size = sum(len(piece) for piece in data) + MESSAGE_RECORD_OVERHEAD
            except Exception as error:  # validated by write_image: a bug, not the file's fault; keep the file
                self._lost += 1
                self._record_error(error, f"cannot encode an image of {channel.topic!r}", file_retried=False)
                return
        else:
            if isinstance(data, _Deferred):
                try:
                    data = _encoded(channel, data.build(*data.args))
                except Exception as error:  # noqa: BLE001 - the caller's payload: lost, the file goes on
                    self._lost += 1
                    self._record_error(error, f"cannot encode a message of {channel.topic!r}", file_retried=False)
                    return
            size = len(data) + MESSAGE_RECORD_OVERHEAD
        try:
            file = self._file
            assert file is not None
            if file.messages and file.mcap.bytes_written + self._pending_bytes + size > self._settings.max_file_bytes:
                self._rotate()
                file = self._file
                if file is None:
                    self._lost += 1
                    return
            channel_id = file.channel_ids.get(channel.topic)
            if channel_id is None:
                channel_id = self._add_channel(file, channel)
            file.mcap.add_message(channel_id, sequence % fmt.SEQUENCE_MODULUS, log_time_ns, log_time_ns, data)
            file.messages += 1
            self._pending_messages += 1
            self._pending_bytes += size
            if self._chunk_started_s is None:
                self._chunk_started_s = time.monotonic()
            if self._pending_bytes >= self._settings.chunk_bytes:
                self._close_chunk()
        except Exception as error:
            self._fail(error, lost=1)

    def _add_channel(self, file: _OpenFile, channel: _Channel) -> int:
        key = (channel.schema_name, channel.schema_data)
        schema_id = file.schema_ids.get(key)
        if schema_id is None:
            encoding = fmt.SCHEMA_ENCODING_PROTOBUF if channel.image or channel.protobuf else fmt.SCHEMA_ENCODING_JSON
            schema_id = file.mcap.register_schema(channel.schema_name, encoding, channel.schema_data)
            file.schema_ids[key] = schema_id
        message_encoding = fmt.MESSAGE_ENCODING_PROTOBUF if channel.image or channel.protobuf \
            else fmt.MESSAGE_ENCODING_JSON
        channel_id = file.mcap.register_channel(channel.topic, message_encoding, schema_id)
        file.channel_ids[channel.topic] = channel_id
        return channel_id

    def _close_chunk(self) -> None:
        file = self._file
        if file is None or self._pending_messages == 0:
            self._chunk_started_s = None
            return
        try:
            file.mcap.close_chunk()
            file.stream.flush()
        except Exception as error:
            self._fail(error, lost=0)
            return
        self._pending_now_written()
        self._worker_cpu_s = time.thread_time()

    def _pending_now_written(self) -> None:
        """The messages of the closed chunk (or file) are in the file: count them, start a new chunk."""
        self._written += self._pending_messages
        self._pending_messages = self._pending_bytes = 0
        self._chunk_started_s = None

    def _write_config(self, text: str) -> None:
        file = self._file
        if file is None:
            return  # written at the start of the next file
        try:
            now_ns = self._clock_wall_ns()
            file.mcap.add_attachment(now_ns, now_ns, fmt.CONFIG_ATTACHMENT_NAME, fmt.CONFIG_MEDIA_TYPE, text.encode())
            file.stream.flush()
        except Exception as error:
            self._fail(error, lost=0)

    def _rotate(self) -> None:
        self._finish_file()
        if self._file is None and self._last_failed_recently():
            return
        try:
            self._open_next()
        except Exception as error:
            self._fail(error, lost=0)

    def _last_failed_recently(self) -> bool:
        return time.monotonic() < self._retry_at_s

    def _finish_file(self) -> None:
        file = self._file
        if file is None:
            return
        try:
            file.mcap.finish()
            file.stream.flush()
            file.stream.close()
        except Exception as error:
            self._fail(error, lost=0)
            return
        self._pending_now_written()
        self._closed_bytes += file.mcap.bytes_written
        self._file = None

    def _reopen(self) -> bool:
        """After an error: try a new file if the retry period has passed."""
        if self._last_failed_recently():
            return False
        try:
            self._open_next()
        except Exception as error:
            self._fail(error, lost=0)
            return False
        if self._error_logged:
            log.warning("flight log: writing again, to %s (%d write errors so far, %d messages lost)",
                        self._file.path if self._file else "?", self._write_errors, self._lost)
            self._error_logged = False
        return True

    def _open_next(self) -> None:
        """Start the next file of the run: header, metadata, configuration; after freeing room for it."""
        self._enforce_total(reserve_bytes=self._settings.max_file_bytes)
        path = os.path.join(self._directory, fmt.format_file_name(self._prefix, self._stamp, self._index))
        self._index += 1
        stream = self._open_file(path)
        self._files_opened += 1
        self._paths.append(path)
        writer: McapWriter | None = None
        try:
            writer = McapWriter(stream, self._settings.compression, self._settings.compression_level)
            writer.start(profile="", library=_LIBRARY)
            writer.add_metadata(fmt.FILE_METADATA_NAME, {
                "prefix": self._prefix, "run_stamp": self._stamp, "file_index": str(self._index - 1),
                "format": fmt.FORMAT_VERSION})
            with self._lock:
                config = self._config_text
            if config is not None:
                now_ns = self._clock_wall_ns()
                writer.add_attachment(now_ns, now_ns, fmt.CONFIG_ATTACHMENT_NAME, fmt.CONFIG_MEDIA_TYPE,
                                      config.encode())
            stream.flush()
        except BaseException:
            self._closed_bytes += writer.bytes_written if writer is not None else 0
            try:
                stream.close()
            except Exception:
                pass  # the first error is the one reported
            raise
        self._file = _OpenFile(path, stream, writer)

    def _enforce_total(self, reserve_bytes: int) -> None:
        limit = self._settings.max_total_bytes
        if limit is None:
            return
        current = self._file.path if self._file is not None else None
        ours: list[tuple[tuple[int, str, int], str, int]] = []
        try:
            names = os.listdir(self._directory)
        except OSError as error:
            self._record_error(error, f"cannot list {self._directory!r}")
            return
        for name in names:
            parsed = fmt.parse_file_name(name)
            if parsed is None or parsed.prefix != self._prefix:
                continue
            path = os.path.join(self._directory, name)
            try:
                info = os.lstat(path)
            except OSError:
                continue
            if not stat.S_ISREG(info.st_mode):
                continue
            this_run = parsed.stamp == self._stamp
            # other runs first (by stamp: a board without a clock can stamp a new run "older"), then ours
            ours.append(((1 if this_run else 0, parsed.stamp, parsed.index), path, info.st_size))
        ours.sort()
        total = sum(size for _, _, size in ours) + reserve_bytes
        for _, path, size in ours:
            if total <= limit:
                break
            if path == current:
                continue
            try:
                os.remove(path)
            except FileNotFoundError:
                pass
            except OSError as error:
                self._record_error(error, f"cannot delete {path!r}")
                continue
            total -= size
            self._files_deleted += 1
            if path in self._paths:
                self._paths.remove(path)

    def _fail(self, error: BaseException, lost: int) -> None:
        """A write failed: count, log once, abandon the file (its written prefix stays readable), retry later."""
        file, self._file = self._file, None
        self._lost += lost + self._pending_messages
        self._pending_messages = self._pending_bytes = 0
        self._chunk_started_s = None
        self._retry_at_s = time.monotonic() + self._settings.retry_period_s
        self._record_error(error, f"cannot write {file.path!r}" if file is not None else "cannot start a file")
        if file is not None:
            self._closed_bytes += file.mcap.bytes_written
            try:
                file.stream.close()
            except Exception:
                pass  # flushing the rest fails the same way; already counted

    def _record_error(self, error: BaseException, what: str, file_retried: bool = True) -> None:
        self._write_errors += 1
        detail = errno.errorcode.get(error.errno, "") if isinstance(error, OSError) and error.errno else ""
        self._last_error = f"{what}: {type(error).__name__}{' ' + detail if detail else ''}: {error}"
        if not self._error_logged:
            self._error_logged = True
            if file_retried:
                log.error("flight log: %s; dropping messages (counted) and retrying a new file every %.1f s "
                          "(further errors are counted, not logged, until it works again)",
                          self._last_error, self._settings.retry_period_s)
            else:
                log.error("flight log: %s; that message is dropped (counted; further errors are counted, not "
                          "logged)", self._last_error)

    def _free_stamp(self, stamp: str) -> str:
        """`stamp`, or the next second not used by a run of this prefix already in the directory."""
        taken = set()
        for name in os.listdir(self._directory):
            parsed = fmt.parse_file_name(name)
            if parsed is not None and parsed.prefix == self._prefix:
                taken.add(parsed.stamp)
        while stamp in taken:
            stamp = fmt.stamp_plus_seconds(stamp, 1)
        return stamp


__all__ = ["GIB", "MIB", "FlightLogError", "FlightLogSettings", "FlightLogStats", "FlightLogWriter"]
