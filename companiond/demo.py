"""`make demo`: the daemon against the emulated flight controller for a while, then its link statistics.

    python -m companiond.demo --config config.toml --duration-s 10

The daemon runs unmodified (the config's fc.backend = "emulated" starts the emulator on a pty);
when the duration is up it stops as on SIGTERM, commanding the FC to its safe state first.
"""

from __future__ import annotations

import argparse
import sys

from companiond.cli import load_or_report, run_daemon
from companiond.config import EX_CONFIG
from companiond.daemon import RunReport


def format_report(report: RunReport) -> str:
    lines = [f"companiond demo: exit {report.exit_code} ({report.reason})",
             f"flight controller armed at exit: {report.fc_armed_at_exit}"]
    for group, counters in report.fc_stats.items():
        lines.append(f"  [{group}]")
        for key, value in counters.items():
            shown = f"{value:.2f}" if isinstance(value, float) else str(value)
            lines.append(f"    {key:<20} {shown:>12}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="config.toml")
    parser.add_argument("--duration-s", type=float, default=10.0)
    args = parser.parse_args(argv)
    config = load_or_report(args.config)
    if config is None:
        return EX_CONFIG
    report = run_daemon(config, args.duration_s)
    sys.stdout.write(format_report(report) + "\n")
    return report.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
