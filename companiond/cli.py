"""`companiond`: run the daemon, check a configuration, measure.

    companiond run --config /etc/companiond/config.toml
    companiond check-config [PATH]
    companiond bench [--json] [--only GROUP]
    companiond calibrate accel (--config PATH [--out CSV] | --fit CSV) [--write CONFIG]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from companiond.config import EX_CONFIG, Config, ConfigError, load_config, to_toml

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
    config = load_or_report(args.path)
    if config is None:
        return EX_CONFIG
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
    return run_daemon(config, args.duration_s).exit_code


def _cmd_bench(args: argparse.Namespace) -> int:
    from companiond.bench import main as bench_main

    return bench_main(only=args.only, as_json=args.json)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from companiond.calibrate import main as calibrate_main

    if args.orientations < 6:
        print("companiond calibrate: --orientations must be at least 6", file=sys.stderr)
        return 2
    return calibrate_main(args)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond", description="On-board daemon of a teleoperated quadrotor.")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the daemon")
    run.add_argument("--config", required=True, help="TOML configuration file")
    run.add_argument("--duration-s", type=float, help="stop (as on SIGTERM) after this many seconds")
    run.set_defaults(func=_cmd_run)

    check = sub.add_parser("check-config", help="validate a configuration file and print it")
    check.add_argument("path", nargs="?", default="config.toml")
    check.set_defaults(func=_cmd_check_config)

    bench = sub.add_parser("bench", help="measure speed against baselines in the same run")
    bench.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    bench.add_argument("--only", action="append", help="run only this group (repeatable)")
    bench.set_defaults(func=_cmd_bench)

    calibrate = sub.add_parser("calibrate", help="IMU calibration")
    calibrate_sub = calibrate.add_subparsers(dest="sensor", required=True)
    accel = calibrate_sub.add_parser("accel", help="accelerometer: collect >= 6 still orientations and fit (3)")
    source = accel.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="collect live over the FC link of this configuration")
    source.add_argument("--fit", metavar="CSV", help="fit samples saved earlier (columns ax_g, ay_g, az_g)")
    accel.add_argument("--out", metavar="CSV", help="save the collected samples here")
    accel.add_argument("--write", metavar="CONFIG", help="write the result into this config file")
    accel.add_argument("--orientations", type=int, default=7, help="how many to collect (>= 6)")
    accel.add_argument("--timeout-s", type=float, default=300.0)
    accel.set_defaults(func=_cmd_calibrate)

    args = parser.parse_args(argv)
    return args.func(args)
