"""`companiond`: run the daemon, check a configuration, measure.

    companiond run --config /etc/companiond/config.toml
    companiond check-config [PATH]
    companiond bench [--json] [--only GROUP]
    companiond calibrate accel (--config PATH [--out CSV] | --fit CSV) [--write CONFIG]
    companiond replay-ulog LOG.ulg [--config PATH] [--json] [--plot PNG | --no-plot]
    companiond replay LOG.mcap [--config PATH] [--set KEY=VALUE ...] [--plot PNG]
    companiond log info LOG.mcap|DIR [--run]
    companiond log export LOG.mcap [--topic T ...] OUT [--run]
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from companiond.bench import GROUPS as BENCH_GROUPS  # a dict of names only: the groups load on demand
from companiond.config import EX_CONFIG, Config
from companiond.config_files import (
    ConfigError,
    check_runtime_dir,
    flight_log_directory_problems,
    flight_log_replay_problems,
    load_config,
    to_toml,
)

if TYPE_CHECKING:
    from companiond.daemon import RunReport


def _new_event_loop() -> asyncio.AbstractEventLoop:
    """uvloop when installed (about 3x the callback throughput), asyncio's own loop otherwise."""
    try:
        import uvloop
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


def load_or_report(path: str) -> Config | None:
    """The validated configuration, or None after printing one line per problem to stderr."""
    try:
        return load_config(path)
    except ConfigError as exc:
        for problem in exc.problems:
            print(f"companiond: config error: {problem}", file=sys.stderr)
        return None


def _cmd_check_config(args: argparse.Namespace) -> int:
    """Validate the file, then this machine's side of it (daemon.runtime_dir), as `run` would."""
    config = load_or_report(args.path)
    if config is None:
        return EX_CONFIG
    problems = check_runtime_dir(config)
    for problem in problems:
        print(f"companiond: config error: {problem}", file=sys.stderr)
    if problems:
        return EX_CONFIG
    for problem in flight_log_directory_problems(config):
        print(f"companiond: config warning: {problem} (the daemon would fly without a flight log)", file=sys.stderr)
    for problem in flight_log_replay_problems(config):
        print(f"companiond: config warning: {problem}", file=sys.stderr)
    sys.stdout.write(f"# {args.path}: valid; effective configuration:\n")
    sys.stdout.write(to_toml(config))
    return 0


def run_daemon(config: Config, duration_s: float | None) -> RunReport:
    """Set up logging and run the daemon on a fresh event loop until it stops."""
    from companiond.daemon import Daemon
    from companiond.logs import setup_logging

    setup_logging(config.daemon.log_level)
    with asyncio.Runner(loop_factory=_new_event_loop) as runner:
        return runner.run(Daemon(config).run(duration_s=duration_s))


def _cmd_run(args: argparse.Namespace) -> int:
    config = load_or_report(args.config)
    if config is None:
        return EX_CONFIG
    problems = check_runtime_dir(config)
    for problem in problems:
        print(f"companiond: config error: {problem}", file=sys.stderr)
    if problems:
        return EX_CONFIG
    return run_daemon(config, args.duration_s).exit_code


class _StopBeforeTheLoop(SystemExit):
    """SIGTERM/SIGINT while the daemon's modules load (before the event loop owns the signals)."""


def _stop_before_the_loop(signum: int, _frame: object) -> None:
    # Nothing is open yet: leaving at once is the whole staged shutdown. Exit 0, as a stop is not a failure.
    raise _StopBeforeTheLoop(0)


def _cmd_bench(args: argparse.Namespace) -> int:
    from companiond.bench import main as bench_main

    return bench_main(only=args.only, as_json=args.json)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from companiond.calibrate import main as calibrate_main

    if args.orientations < 6:
        print("companiond calibrate: --orientations must be at least 6", file=sys.stderr)
        return 2
    return calibrate_main(args)


def _cmd_replay_ulog(args: argparse.Namespace) -> int:
    config = Config() if args.config is None else load_or_report(args.config)
    if config is None:
        return EX_CONFIG
    from companiond.ulog_command import default_plot_path
    from companiond.ulog_command import main as replay_main

    plot = None if args.no_plot else (args.plot or default_plot_path(args.log))
    return replay_main(args.log, config, as_json=args.json, plot_path=plot)


def _cmd_replay(args: argparse.Namespace) -> int:
    from companiond.flightlog import read_config, run_files
    from companiond.replay import main as replay_main
    from companiond.replay import with_overrides

    config, source = None, "log"
    if args.config is not None:
        config, source = load_or_report(args.config), args.config
        if config is None:
            return EX_CONFIG
    if args.set:
        try:
            text = (Path(args.config).read_text() if args.config else
                    read_config((run_files(args.log) or [args.log])[0]) or "")
            source = f"{args.config or 'the recorded configuration'} with {', '.join(args.set)}"
            config = with_overrides(text, args.set, source)
        except ConfigError as exc:
            for problem in exc.problems:
                print(f"companiond: config error: {problem}", file=sys.stderr)
            return EX_CONFIG
        except (OSError, ValueError) as exc:
            print(f"companiond replay: {exc}", file=sys.stderr)
            return EX_CONFIG
    return replay_main(args.log, config, source, plot_path=args.plot)


def _cmd_log(args: argparse.Namespace) -> int:
    from companiond.flightlog import main_export, main_info

    if args.action == "info":
        return main_info(args.log, sys.stdout, run=args.run, err=sys.stderr)
    return main_export(args.log, args.topic or [], args.out, run=args.run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond", description="On-board daemon of a teleoperated quadrotor.")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the daemon")
    run.add_argument("--config", required=True, help="TOML configuration file")
    run.add_argument("--duration-s", type=float, help="stop (as on SIGTERM) after this many seconds")
    run.set_defaults(func=_cmd_run)

    check = sub.add_parser(
        "check-config", help="validate a configuration file and print it",
        description="Validate a configuration file and print the effective configuration (defaults filled "
                    "in). Exit 78 with one line per problem, naming the dotted key. daemon.runtime_dir is also "
                    "checked on this machine, as the user running the check.")
    check.add_argument("path", nargs="?", default="config.toml",
                       help="TOML configuration file to check (default: config.toml in the current directory)")
    check.set_defaults(func=_cmd_check_config)

    bench = sub.add_parser("bench", help="measure speed against baselines in the same run")
    bench.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    bench.add_argument("--only", action="append", choices=list(BENCH_GROUPS), metavar="GROUP",
                       help=f"run only this group (repeatable); groups: {', '.join(BENCH_GROUPS)}")
    bench.set_defaults(func=_cmd_bench)

    calibrate = sub.add_parser("calibrate", help="IMU calibration")
    calibrate_sub = calibrate.add_subparsers(dest="sensor", required=True)
    accel = calibrate_sub.add_parser("accel", help="accelerometer: collect >= 6 still orientations and fit (3)")
    source = accel.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="collect live over the FC link of this configuration (with an "
                        'emulated FC, the emulator turns the vehicle: motion "tumble")')
    source.add_argument("--fit", metavar="CSV", help="fit samples saved earlier (columns ax_g, ay_g, az_g)")
    accel.add_argument("--out", metavar="CSV", help="save the collected samples here")
    accel.add_argument("--write", metavar="CONFIG", help="update [estimator.calibration] of this existing "
                       "config file in place (comments kept; only if the result validates)")
    accel.add_argument("--orientations", type=int, default=7, help="how many to collect (>= 6; default 7)")
    accel.add_argument("--timeout-s", type=float, default=300.0,
                       help="give up collecting after this many seconds (default 300)")
    accel.set_defaults(func=_cmd_calibrate)

    replay_ulog = sub.add_parser(
        "replay-ulog", help="run the estimator over a PX4 flight log and compare it with the log's attitude",
        description="Replay a PX4 ULog's sensor_combined through the estimator at the log's rate and report "
                    "roll/pitch error against the log's vehicle_attitude, per phase, beside accelerometer-tilt "
                    "and gyro-integration baselines. Needs pyulog: pip install 'companiond[ulog]'. "
                    "See docs/replay-ulog.md.")
    replay_ulog.add_argument("log", help="PX4 .ulg file")
    replay_ulog.add_argument("--config", help="TOML configuration whose [estimator] is used (default: the "
                             "code's defaults)")
    replay_ulog.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    plot = replay_ulog.add_mutually_exclusive_group()
    plot.add_argument("--plot", metavar="PNG", help="where to draw roll and pitch over time (default: "
                      "<log stem>-attitude.png in the current directory)")
    plot.add_argument("--no-plot", action="store_true", help="draw no plot")
    replay_ulog.set_defaults(func=_cmd_replay_ulog)

    replay = sub.add_parser(
        "replay", help="feed a flight log's raw inputs through the estimator, map and avoidance again",
        description="Replay a companiond flight log (MCAP; all files of its run) with the recorded timestamps "
                    "through the same estimator, map and avoidance, and say whether every output matches the "
                    "recorded one bit for bit (exit 0) or where it first diverges (exit 1). With --config, run "
                    "the inputs through that configuration instead and report how the outputs change. Exit 2: "
                    "the log cannot be replayed. See docs/flight-log.md.")
    replay.add_argument("log", help="a .mcap file of the run (the others of its run are found beside it)")
    replay.add_argument("--config", help="a changed configuration to replay through (default: the recorded one)")
    replay.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="change one setting of the recorded configuration (or of --config), e.g. "
                        "avoidance.max_speed_xy_mps=0.4 (repeatable; TOML values)")
    replay.add_argument("--plot", metavar="PNG", help="with --config or --set: draw the recorded and the replayed "
                        "reference velocity")
    replay.set_defaults(func=_cmd_replay)

    log_command = sub.add_parser("log", help="a flight log's summary, or its topics as CSV")
    log_sub = log_command.add_subparsers(dest="action", required=True)
    info = log_sub.add_parser("info", help="duration, topics, rates, gaps (a directory: its runs)")
    info.add_argument("log", help=".mcap file or a directory of them")
    info.add_argument("--run", action="store_true", help="all files of the file's run")
    export = log_sub.add_parser("export", help="CSV of chosen topics (one file per topic)")
    export.add_argument("log", help=".mcap file")
    export.add_argument("out", help="a directory (one CSV per topic), a .csv file (one topic) or - (stdout)")
    export.add_argument("--topic", action="append", help="a topic to export (repeatable; default: all)")
    export.add_argument("--run", action="store_true", help="all files of the file's run")
    log_command.set_defaults(func=_cmd_log)

    args = parser.parse_args(argv)
    if args.command == "run":
        # From here until Daemon.run installs its handlers on the loop, a stop request must not be a
        # traceback (SIGINT's KeyboardInterrupt) or an exit by signal.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, _stop_before_the_loop)
    code: int = args.func(args)
    return code
