"""The flight log: MCAP files of JSON messages and raw images (protobuf), written off the event loop, read back safely.

Why a package of its own: the daemon writes the log (writer.py), the replay and the field tools
read it (reader.py, info.py), and both sides must agree on one format (schemas.py). The daemon
imports only the writer; nothing here imports the daemon. See docs/flight-log.md.
"""

from companiond.flightlog.info import (
    FileSummary,
    LogSummary,
    TopicSummary,
    export_csv,
    format_summary,
    main_export,
    main_info,
    summary,
    write_topic_csv,
)
from companiond.flightlog.reader import (
    FlightLogFormatError,
    LogMessage,
    LogReader,
    LogRun,
    LogScan,
    MessageHeader,
    list_runs,
    read_config,
    read_messages,
    run_files,
    scan,
)
from companiond.flightlog.schemas import decode_json, encode_json, parse_file_name
from companiond.flightlog.writer import FlightLogError, FlightLogSettings, FlightLogStats, FlightLogWriter

__all__ = [
    "FileSummary", "FlightLogError", "FlightLogFormatError", "FlightLogSettings", "FlightLogStats", "FlightLogWriter",
    "LogMessage", "LogReader", "LogRun", "LogScan", "LogSummary", "MessageHeader", "TopicSummary", "decode_json",
    "encode_json", "export_csv", "format_summary", "list_runs", "main_export", "main_info", "parse_file_name",
    "read_config", "read_messages", "run_files", "scan", "summary", "write_topic_csv",
]
