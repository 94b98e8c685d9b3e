"""`companiond replay-ulog LOG.ulg`: the estimator over a real PX4 log, scored against the log's attitude.

    companiond replay-ulog flight.ulg [--config FILE.toml] [--json] [--plot FILE.png | --no-plot]

Reads the log (companiond/ulog_read.py), replays and scores it (companiond/replay_ulog.py), prints a
table or one JSON object and draws the PNG (companiond/ulog_plot.py). Exit codes (sysexits.h): 65 the
log cannot be replayed or compared, 66 it cannot be opened, 69 pyulog is missing, 73 the plot cannot be
written (the figures are printed first), 78 a bad --config (cli.py). See docs/replay-ulog.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from typing import Any

from companiond.config import Config
from companiond.replay_ulog import AttitudeErrors, ErrorStats, ReplayReport, compare, imu_rate_hz, replay
from companiond.ulog_read import EX_DATAERR, LogError, read_ulog

EX_CANTCREAT = 73
PROG = "companiond replay-ulog"
SOURCES = (("estimator", "estimator"), ("accel_tilt", "accel tilt"), ("gyro_integration", "gyro integration"))


def default_plot_path(log_path: str) -> str:
    """`<log stem>-attitude.png` in the current directory."""
    return f"{os.path.splitext(os.path.basename(log_path))[0]}-attitude.png"


def main(log_path: str, config: Config, as_json: bool = False, plot_path: str | None = None) -> int:
    try:
        log = read_ulog(log_path)
    except LogError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return exc.exit_code
    for warning in log.warnings:
        print(f"{PROG}: warning: {log.name}: {warning}", file=sys.stderr)
    run = replay(log, config.estimator.to_settings(imu_rate_hz(log.imu_t_s)))
    try:
        report = compare(log, run)
    except ValueError as exc:  # the reader checks what can be checked up front; this is the remainder
        print(f"{PROG}: {log.name}: {exc}", file=sys.stderr)
        return EX_DATAERR
    plot_error = None
    if plot_path is not None:
        from companiond.ulog_plot import draw, write_png

        try:
            write_png(plot_path, draw(log, run))
        except OSError as exc:
            plot_error, plot_path = f"{PROG}: cannot write the plot: {exc}", None
    sys.stdout.write(json.dumps(to_json(report, plot_path), allow_nan=False) + "\n" if as_json
                     else format_table(report, plot_path))
    if plot_error is not None:
        print(plot_error, file=sys.stderr)
        return EX_CANTCREAT
    return 0


def to_json(report: ReplayReport, plot_path: str | None) -> dict[str, Any]:
    """The report as plain JSON values; phases keyed by name; non-finite numbers (ages never seen) as null."""
    value = _plain(dataclasses.asdict(report))
    phases = value.pop("phases")
    value["phases"] = {phase.pop("phase"): phase for phase in phases}
    for phase in value["phases"].values():
        velocity = phase["velocity_h_mps"]
        phase["velocity_h_mps"] = None if velocity is None else dict(zip("xyz", velocity, strict=True))
    value["plot"] = plot_path
    return value


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if hasattr(value, "item"):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _cells(stats: ErrorStats | None) -> str:
    if stats is None:
        return f"{'-':>8} {'-':>7} {'-':>7}"
    return f"{stats.rms:8.2f} {stats.max_abs:7.2f} {stats.mean:7.2f}"


def format_table(report: ReplayReport, plot_path: str | None) -> str:
    r, h = report, report.health
    lines = [f"{r.log_name}: {r.duration_s:.1f} s; IMU {r.imu_samples} samples at {r.imu_rate_hz:.1f} Hz (median "
             f"step), {r.imu_gaps} gaps over 1.5 steps (largest step {r.largest_imu_step_s * 1e3:.1f} ms)",
             f"arming: the log starts {'armed' if r.starts_armed else 'disarmed'}, {r.armings} arming(s)"]
    lines += ["", "roll and pitch minus the log's vehicle_attitude, deg (RMS, max |error|, mean)",
              f"{'phase':<7} {'samples':>7}  {'source':<17}{'roll rms':>8} {'max':>7} {'mean':>7}   "
              f"{'pitch rms':>9} {'max':>7} {'mean':>7}"]
    for phase in r.phases:
        if phase.samples == 0:
            lines.append(f"{phase.phase:<7} {0:>7}  (no samples)")
            continue
        for k, (key, label) in enumerate(SOURCES):
            errors: AttitudeErrors = getattr(phase, key)
            head = f"{phase.phase:<7} {phase.samples:>7}" if k == 0 else " " * 15
            lines.append(f"{head}  {label:<17}{_cells(errors.roll_deg)}   {_cells(errors.pitch_deg):>25}")
    lines.append("")
    if r.attitude_delay_s > 0.0:
        lines.append(f"vehicle_attitude has no timestamp_sample: its time stamps (publication) are compared "
                     f"{r.attitude_delay_s * 1e3:.0f} ms earlier (the best fit)")
    if r.velocity_note is not None:
        lines.append(f"velocity: {r.velocity_note}")
    else:
        lines += ["velocity minus vehicle_local_position's, in H, m/s (RMS, max |error|, mean)",
                  f"{'phase':<7} {'samples':>7}  {'x rms':>8} {'max':>7} {'mean':>7}   {'y rms':>8} {'max':>7} "
                  f"{'mean':>7}   {'z rms':>8} {'max':>7} {'mean':>7}"]
        for phase in r.phases:
            if phase.velocity_h_mps is None or phase.velocity_h_mps[0] is None:
                lines.append(f"{phase.phase:<7} {0:>7}  (no samples)")
                continue
            cells = "   ".join(_cells(axis) for axis in phase.velocity_h_mps)
            lines.append(f"{phase.phase:<7} {phase.velocity_h_mps[0].samples:>7}  {cells}")
        lines.append(f"flow accepted {h.flow_accepted}, rejected {h.flow_rejected}, invalid {h.flow_invalid}; "
                     f"range accepted {h.range_accepted}, rejected {h.range_rejected}, invalid {h.range_invalid}")
    lines.append(f"estimator at the end: {h.mode} form, gyro calibrated {_yes(h.gyro_calibrated)}, accel offsets "
                 f"learned {_yes(h.accel_offsets_learned)}, IMU gaps {h.imu_gaps}, gap resets {h.gap_resets}, "
                 f"gyro window restarts {h.gyro_window_restarts}, diverged "
                 f"{_yes(h.diverged)}{f' ({h.divergence_reason})' if h.diverged else ''}")
    lines += [f"note: {note}" for note in r.notes] + [f"warning: {warning}" for warning in r.warnings]
    if plot_path is not None:
        lines.append(f"plot: {plot_path}")
    return "\n".join(lines) + "\n"


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"
