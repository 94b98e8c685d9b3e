"""Looking at a flight log without Foxglove: a summary table and a CSV export per topic.

For the field: after a flight, the first questions are "is the log whole, how long, at what rates,
did anything stall or drop" (summary: rates, the largest gap per topic, sequence gaps = drops) and
"give me this topic as a table" (CSV for a spreadsheet or pandas). Functions return values or write
to the streams they are given; `main_info` and `main_export` are the entry points the CLI wires in
(companiond/cli.py), returning an exit status. Nothing here prints or reads a clock.
"""

from __future__ import annotations

import csv
import os
import re
import sys
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, TextIO

import numpy as np

from companiond.flightlog import schemas as fmt
from companiond.flightlog.reader import FlightLogFormatError, LogReader, PathLike, list_runs, run_files

_TIME_COLUMN = "log_time_s"


@dataclass(frozen=True, slots=True)
class TopicSummary:
    """One topic of a log."""

    topic: str
    """The topic."""
    schema_name: str
    """Its schema's name."""
    message_count: int
    """Messages read."""
    rate_hz: float | None
    """(count - 1) / (last - first log time); None with fewer than 2 messages or no time span."""
    max_gap_s: float | None
    """Largest interval between consecutive log times of the topic (sorted), seconds; None below 2."""
    first_time_ns: int
    """Earliest log time, nanoseconds."""
    last_time_ns: int
    """Latest log time, nanoseconds."""
    payload_bytes: int
    """Stored payload bytes (uncompressed: JSON text, protobuf images)."""


@dataclass(frozen=True, slots=True)
class FileSummary:
    """One file of a log."""

    path: str
    """The file."""
    file_bytes: int
    """Its size, bytes."""
    message_count: int
    """Messages read from it."""
    truncated: bool
    """True if it has no complete footer (read up to its last complete chunk)."""
    stop_reason: str | None
    """Why reading stopped early, or None."""
    corrupt_chunks: int
    """Complete but invalid chunks skipped."""
    config_present: bool
    """Whether it holds a configuration attachment."""


@dataclass(frozen=True, slots=True)
class LogSummary:
    """A log of one or more files, as `summary` found it."""

    files: tuple[FileSummary, ...]
    """Per file, in the order given."""
    file_bytes: int
    """Total size, bytes."""
    message_count: int
    """Messages read."""
    start_time_ns: int | None
    """Earliest log time, or None without messages."""
    end_time_ns: int | None
    """Latest log time, or None without messages."""
    duration_s: float
    """end - start, seconds (0 without messages)."""
    missing_messages: int
    """Gaps in the writer's sequence numbers within each run: messages dropped (queue full, write
    errors) or lost with a missing file. A truncated tail is not counted (it has no successor)."""
    truncated: bool
    """True if any file is truncated."""
    topics: tuple[TopicSummary, ...]
    """Per topic, by name."""


def summary(paths: PathLike | Sequence[PathLike]) -> LogSummary:
    """Counts, rates, gaps, sizes and truncation of one file or of several (e.g. `run_files`)."""
    path_list = [os.fspath(paths)] if isinstance(paths, str | os.PathLike) else [os.fspath(p) for p in paths]
    times: dict[str, list[int]] = {}
    schema_names: dict[str, str] = {}
    payload_bytes: dict[str, int] = {}
    files = []
    missing = 0
    previous_run: tuple[str, str] | None = None
    previous_sequence: int | None = None
    for path in path_list:
        parsed = fmt.parse_file_name(os.path.basename(path))
        run = parsed.run_key if parsed is not None else None
        if run is None or run != previous_run:
            previous_sequence = None
        previous_run = run
        count = 0
        with LogReader(path) as reader:
            for header in reader.headers():
                count += 1
                times.setdefault(header.topic, []).append(header.log_time_ns)
                schema_names.setdefault(header.topic, header.schema_name)
                payload_bytes[header.topic] = payload_bytes.get(header.topic, 0) + header.data_bytes
                if previous_sequence is not None:
                    step = (header.sequence - previous_sequence) % fmt.SEQUENCE_MODULUS
                    missing += max(step - 1, 0)
                previous_sequence = header.sequence
            files.append(FileSummary(path=path, file_bytes=reader.file_bytes, message_count=count,
                                     truncated=bool(reader.truncated), stop_reason=reader.stop_reason,
                                     corrupt_chunks=reader.corrupt_chunks, config_present=reader.config is not None))
    topics = []
    for topic in sorted(times):
        stamps = np.sort(np.array(times[topic], dtype=np.uint64)).astype(np.int64)
        span_ns = int(stamps[-1] - stamps[0])
        rate = (len(stamps) - 1) / (span_ns * 1e-9) if len(stamps) > 1 and span_ns > 0 else None
        gap = float(np.diff(stamps).max()) * 1e-9 if len(stamps) > 1 else None
        topics.append(TopicSummary(topic=topic, schema_name=schema_names[topic], message_count=len(stamps),
                                   rate_hz=rate, max_gap_s=gap, first_time_ns=int(stamps[0]),
                                   last_time_ns=int(stamps[-1]), payload_bytes=payload_bytes[topic]))
    start = min((t.first_time_ns for t in topics), default=None)
    end = max((t.last_time_ns for t in topics), default=None)
    return LogSummary(files=tuple(files), file_bytes=sum(f.file_bytes for f in files),
                      message_count=sum(f.message_count for f in files), start_time_ns=start, end_time_ns=end,
                      duration_s=(end - start) * 1e-9 if start is not None and end is not None else 0.0,
                      missing_messages=missing, truncated=any(f.truncated for f in files), topics=tuple(topics))


def _mib(size_bytes: int) -> str:
    return f"{size_bytes / (1 << 20):.2f} MiB"


def _time_text(time_ns: int) -> str:
    seconds = f"{time_ns // 1_000_000_000}.{time_ns % 1_000_000_000:09d} s"
    if time_ns >= 946_684_800 * 1_000_000_000:  # after 2000-01-01: a wall-clock time, show the date too
        moment = datetime.fromtimestamp(time_ns // 1_000_000_000, tz=UTC)
        return f"{moment:%Y-%m-%d %H:%M:%S} UTC ({seconds})"
    return seconds


def format_summary(log: LogSummary) -> str:
    """`log` as a text table (ends with a newline)."""
    lines = [f"flight log: {len(log.files)} file(s), {_mib(log.file_bytes)}, {log.message_count} messages, "
             f"{log.duration_s:.3f} s"]
    if log.start_time_ns is not None and log.end_time_ns is not None:
        lines.append(f"  from {_time_text(log.start_time_ns)}")
        lines.append(f"  to   {_time_text(log.end_time_ns)}")
    for file in log.files:
        state = "complete" if not file.truncated else f"TRUNCATED: {file.stop_reason}"
        extra = f", {file.corrupt_chunks} corrupt chunk(s) skipped" if file.corrupt_chunks else ""
        config = "config" if file.config_present else "NO CONFIG"
        lines.append(f"  {os.path.basename(file.path)}  {_mib(file.file_bytes)}  {file.message_count} messages  "
                     f"{config}  {state}{extra}")
    lines.append(f"missing messages (sequence gaps): {log.missing_messages}")
    if log.topics:
        rows = [("topic", "schema", "messages", "rate Hz", "max gap s", "payload MiB")]
        for topic in log.topics:
            rows.append((topic.topic, topic.schema_name, str(topic.message_count),
                         "-" if topic.rate_hz is None else f"{topic.rate_hz:.2f}",
                         "-" if topic.max_gap_s is None else f"{topic.max_gap_s:.4f}",
                         f"{topic.payload_bytes / (1 << 20):.3f}"))
        widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
        for row in rows:
            cells = [row[0].ljust(widths[0]), row[1].ljust(widths[1])]
            cells += [cell.rjust(width) for cell, width in zip(row[2:], widths[2:], strict=True)]
            lines.append("  ".join(cells).rstrip())
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- CSV


def flatten(payload: dict[str, Any]) -> dict[str, Any]:
    """Nested dicts as a.b, lists as a[0], in the payload's order (empty dicts and lists vanish)."""
    flat: dict[str, Any] = {}

    def visit(key: str, value: Any) -> None:
        if isinstance(value, dict):
            for name, item in value.items():
                visit(f"{key}.{name}" if key else str(name), item)
        elif isinstance(value, list):
            for index, item in enumerate(value):
                visit(f"{key}[{index}]", item)
        else:
            flat[key] = value

    visit("", payload)
    return flat


def rows_of(payload: dict[str, Any]) -> list[dict[str, Any]]:
    """The CSV rows of one message, flattened: one per sample of a batch, else the message itself.

    A batch is the recorder's convention for samples written together (/fc/imu, /px4flow/flow): its
    `n` is a list, and every top-level field is a list of the same length, sample i at index i of
    each (a column, or a list of dicts). Row i holds field[i] of each (a dict flattened as
    `samples.field`), so a 500 Hz topic exports as 500 rows a second, not 20 rows of 25 columns each.
    """
    order = payload.get("n")
    if isinstance(order, list) and order and all(
            isinstance(value, list) and len(value) == len(order) for value in payload.values()):
        return [flatten({key: value[i] for key, value in payload.items()}) for i in range(len(order))]
    return [flatten(payload)]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # exact; nan, inf, -inf as pandas reads them
    return str(value)


def _column(name: str) -> str:
    return name if name != _TIME_COLUMN else f"payload.{name}"


def _time_cell(time_ns: int) -> str:
    return f"{time_ns // 1_000_000_000}.{time_ns % 1_000_000_000:09d}"


def _topics_of(paths: list[str]) -> dict[str, str]:
    found: dict[str, str] = {}
    for path in paths:
        with LogReader(path) as reader:
            for header in reader.headers():
                found.setdefault(header.topic, header.schema_name)
    return found


def _columns(paths: list[str], topics: Collection[str]) -> dict[str, dict[str, None]]:
    columns: dict[str, dict[str, None]] = {topic: {} for topic in topics}
    for path in paths:
        with LogReader(path) as reader:
            for message in reader.messages(topics, images=False):
                known = columns[message.topic]
                for row in rows_of(message.payload):
                    for name in row:
                        if name not in known:
                            known[name] = None
    return columns


def _write_rows(paths: list[str], writers: dict[str, tuple[Any, list[str]]]) -> dict[str, int]:
    rows = dict.fromkeys(writers, 0)
    for path in paths:
        with LogReader(path) as reader:
            for message in reader.messages(writers.keys(), images=False):
                writer, names = writers[message.topic]
                time_cell = _time_cell(message.log_time_ns)
                for flat in rows_of(message.payload):
                    writer.writerow([time_cell] + [_cell(flat.get(name)) for name in names])
                    rows[message.topic] += 1
    return rows


def _checked_topics(paths: list[str], topics: Collection[str] | None) -> list[str]:
    present = _topics_of(paths)
    if not topics:
        return sorted(present)
    unknown = [topic for topic in topics if topic not in present]
    if unknown:
        raise ValueError(f"topic(s) not in the log: {', '.join(unknown)} (it has: {', '.join(sorted(present))})")
    return list(dict.fromkeys(topics))


def csv_file_name(topic: str) -> str:
    """The CSV file name of a topic: "/imu/raw" -> "imu_raw.csv"."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")).strip("_.") or "topic"
    return f"{name}.csv"


def write_topic_csv(paths: PathLike | Sequence[PathLike], topic: str, out: TextIO) -> int:
    """One topic as CSV on `out` (log_time_s, then the flattened fields; a batch a row per sample, see
    `rows_of`); returns the number of rows.

    Image topics give their metadata only (timestamp, frame_id, width, height, encoding, step).
    Raises ValueError if the topic is not in the log.
    """
    path_list = [os.fspath(paths)] if isinstance(paths, str | os.PathLike) else [os.fspath(p) for p in paths]
    (topic,) = _checked_topics(path_list, [topic])
    names = list(_columns(path_list, [topic])[topic])
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([_TIME_COLUMN] + [_column(name) for name in names])
    return _write_rows(path_list, {topic: (writer, names)})[topic]


def export_csv(paths: PathLike | Sequence[PathLike], topics: Collection[str] | None,
               out_dir: PathLike) -> dict[str, tuple[str, int]]:
    """One CSV per topic in `out_dir` (created): topic -> (file, rows). `topics` None or empty: all.

    Columns: log_time_s (exact decimal seconds: the message's, so the samples of a batch share it and
    carry their own stamps), then the payload's fields flattened (a.b, a[0]), the union over the
    topic's messages in first-seen order; a missing field is an empty cell. A batch (`rows_of`) is a
    row per sample.
    Floats are written exactly (repr; nan, inf, -inf). Image topics: metadata only, no pixels.
    Two passes over the files (columns, then rows), so memory does not grow with the log.
    Raises ValueError for a topic that is not in the log.
    """
    path_list = [os.fspath(paths)] if isinstance(paths, str | os.PathLike) else [os.fspath(p) for p in paths]
    chosen = _checked_topics(path_list, topics)
    columns = _columns(path_list, chosen)
    directory = os.fspath(out_dir)
    os.makedirs(directory, exist_ok=True)
    used: set[str] = set()
    files: dict[str, str] = {}
    for topic in chosen:
        name = csv_file_name(topic)
        stem, counter = name[:-4], 2
        while name in used:
            name, counter = f"{stem}_{counter}.csv", counter + 1
        used.add(name)
        files[topic] = os.path.join(directory, name)
    handles = {topic: open(path, "w", newline="", encoding="utf-8") for topic, path in files.items()}
    try:
        writers: dict[str, tuple[Any, list[str]]] = {}
        for topic, handle in handles.items():
            writer = csv.writer(handle, lineterminator="\n")
            names = list(columns[topic])
            writer.writerow([_TIME_COLUMN] + [_column(name) for name in names])
            writers[topic] = (writer, names)
        rows = _write_rows(path_list, writers)
    finally:
        for handle in handles.values():
            handle.close()
    return {topic: (files[topic], rows[topic]) for topic in chosen}


# ---------------------------------------------------------------------------------------------- entry points


def _files_of(path: str, run: bool) -> list[str]:
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such file: {path}")
    return run_files(path) if run else [path]


def main_info(path: str, out: TextIO, *, run: bool = False, err: TextIO | None = None) -> int:
    """`companiond log-info PATH [--run]`: the summary of a file (or of its whole run), or the runs of a directory.

    Writes the table to `out` and problems to `err` (default: `out`). Returns 0, or 1 when the path
    is missing, not a flight log, or (with run) not named like one. A truncated file is not an error.
    """
    errors = err or out
    try:
        if os.path.isdir(path):
            runs = list_runs(path)
            out.write(f"{len(runs)} run(s) in {path}\n")
            for entry in runs:
                out.write(f"  {entry.prefix}-{entry.stamp}  {len(entry.paths)} file(s)  {_mib(entry.file_bytes)}\n")
            return 0
        out.write(format_summary(summary(_files_of(path, run))))
        return 0
    except (OSError, FlightLogFormatError, ValueError) as error:
        errors.write(f"log-info: {error}\n")
        return 1


def main_export(path: str, topics: list[str], out_dir_or_file: str, *, run: bool = False,
                stdout: TextIO | None = None, err: TextIO | None = None) -> int:
    """`companiond log-export PATH [--topic T ...] OUT [--run]`: CSV of the topics of a file (or its run).

    OUT is a directory (one CSV per topic, all topics if none is named), a file ending in .csv
    (exactly one topic), or "-" for `stdout` (exactly one topic). What was written is reported on
    `stdout` (on `err` when the CSV itself goes to stdout). Returns 0, or 1 on a missing path, a
    file that is not a flight log, an unknown topic, or a wrong number of topics for a single CSV.
    """
    output = stdout or sys.stdout
    errors = err or sys.stderr
    try:
        paths = _files_of(path, run)
        single = out_dir_or_file == "-" or out_dir_or_file.lower().endswith(".csv")
        if single and len(topics) != 1:
            raise ValueError(f"a single CSV ({out_dir_or_file}) takes exactly one topic, got {len(topics)}")
        if out_dir_or_file == "-":
            rows = write_topic_csv(paths, topics[0], output)
            errors.write(f"log-export: {topics[0]}: {rows} rows\n")
        elif single:
            directory = os.path.dirname(out_dir_or_file)
            if directory:
                os.makedirs(directory, exist_ok=True)
            with open(out_dir_or_file, "w", newline="", encoding="utf-8") as handle:
                rows = write_topic_csv(paths, topics[0], handle)
            output.write(f"{topics[0]}: {rows} rows -> {out_dir_or_file}\n")
        else:
            for topic, (file, rows) in export_csv(paths, topics, out_dir_or_file).items():
                output.write(f"{topic}: {rows} rows -> {file}\n")
        return 0
    except (OSError, FlightLogFormatError, ValueError) as error:
        errors.write(f"log-export: {error}\n")
        return 1


__all__ = ["FileSummary", "LogSummary", "TopicSummary", "csv_file_name", "export_csv", "flatten", "format_summary",
           "main_export", "main_info", "summary", "write_topic_csv"]
