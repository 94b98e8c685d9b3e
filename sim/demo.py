"""`make demo`: the daemon, unmodified, on emulated devices replaying a teleoperated flight, then
an obstacle-avoidance flight; a report and plots.

    python -m sim.demo --config config.toml --motion teleoperated --duration-s 34

1. The emulator (started by the daemon, fc and px4flow backends "emulated") replays the paper's
   Fig. 7-like profile: 3 s on the ground, lift-off, a zig-zag at up to 0.5 m/s, a u-turn, landing.
   The daemon's command loop keeps the FC's command timeout fed throughout (the emulated FC would
   otherwise land the vehicle, as the real one does). The demo prints the live estimate next to the
   ground truth of the replayed trajectory, then the estimation errors, the estimator's health and
   the link statistics.
2. A closed-loop flight through rendered depth frames (sim/avoidance_run.py): the operator pushes
   straight ahead past a pillar and into a wall at 45 degrees; the obstacle filter and the avoidance
   bend the command. The minimum clearance to S_R is reported.
Plots (SVG) go to demo-output/: estimated vs true velocity, and a top view of the avoidance flight.
Every phase prints a line at least every few seconds, so a cold start (kernels compiling) is visible.

The demo lives in sim/: it is simulator code that drives the product, never loaded by the daemon.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from pathlib import Path

import numpy as np

from companiond.cli import _new_event_loop, load_or_report
from companiond.config import EX_CONFIG, Config
from companiond.daemon import Daemon, RunReport
from companiond.logs import setup_logging
from sim import trajectory
from sim.imu_model import TABLE_I_ACCEL_OFFSET_G, TABLE_I_ACCEL_SCALE

PROGRESS_PERIOD_S = 2.0


def progress(text: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {text}", flush=True)


def _with_motion(config: Config, motion: str) -> Config:
    emulator = config.emulator.model_copy(update={"motion": motion})
    return config.model_copy(update={"emulator": emulator})


def _with_the_emulated_boards_calibration(config: Config) -> Config:
    """The emulated FC's accelerometer carries the paper's Table I error (docs/fc-protocol.md); a file
    without a calibration (the shipped one) gets Table I, what `companiond calibrate accel` finds for
    that board, so the demo shows a calibrated vehicle. Said on the terminal; the file is unchanged."""
    if config.estimator.to_settings(config.fc.imu_rate_hz).accel_calibrated:
        return config
    calibration = config.estimator.calibration
    progress("the configuration has no accelerometer calibration: using the emulated board's (paper Table I), "
             "as `companiond calibrate accel` would write it")
    calibration = calibration.model_copy(update={"accel_scale": TABLE_I_ACCEL_SCALE,
                                                 "accel_offset_g": TABLE_I_ACCEL_OFFSET_G})
    estimator = config.estimator.model_copy(update={"calibration": calibration})
    return config.model_copy(update={"estimator": estimator})


class Observer:
    """Samples the daemon's estimate and the replayed truth at a fixed period."""

    def __init__(self, daemon: Daemon, truth: trajectory.Truth | None, period_s: float):
        self.daemon = daemon
        self.truth = truth
        self.period_s = period_s
        self.rows: list[tuple[float, np.ndarray, np.ndarray | None, bool]] = []

    async def _wait_for_the_daemon(self) -> None:
        started = time.monotonic()
        while self.daemon.link is None or not self.daemon.link.connected:
            await asyncio.sleep(PROGRESS_PERIOD_S)
            waited = time.monotonic() - started
            phase = "compiling or loading the numba kernels" if self.daemon.emulator is None else "connecting"
            progress(f"phase 1/3, daemon start-up: {phase} ({waited:.0f} s)")

    async def run(self) -> None:
        await self._wait_for_the_daemon()
        progress("phase 2/3, teleoperated flight on emulated devices (estimate vs replayed truth)")
        printed_header = False
        while True:
            await asyncio.sleep(self.period_s)
            emulator = self.daemon.emulator
            if emulator is None or emulator.t0_monotonic_s is None or self.daemon.link is None:
                continue
            t = time.monotonic() - emulator.t0_monotonic_s
            state = self.daemon.estimation.state()
            estimate = np.array([*state.velocity_h_mps, state.ground_distance_m,
                                 math.degrees(state.roll_rad), math.degrees(state.pitch_rad)])
            truth = None
            if self.truth is not None and t <= self.truth.t_s[-1]:
                i = self.truth.index_at(t)
                tr = self.truth
                truth = np.array([*tr.velocity_h_mps[i], tr.height_m[i], math.degrees(tr.roll_rad[i]),
                                  math.degrees(tr.pitch_rad[i])])
            self.rows.append((t, estimate, truth, not state.on_ground))
            if not printed_header:
                print("   t s | mode   |  vx est / true |  vy est / true |  vz est / true |  d est / true")
                printed_header = True
            shown = truth if truth is not None else np.full(6, math.nan)
            print(f"{t:6.1f} | {'flight' if not state.on_ground else 'ground'} | "
                  + " | ".join(f"{estimate[k]:+6.2f} / {shown[k]:+5.2f}" for k in range(4)), flush=True)

    def report(self) -> str:
        airborne = [(e, tr) for t, e, tr, flying in self.rows if tr is not None and flying and tr[3] > 0.3]
        if not airborne:
            return "no airborne samples with ground truth (motion at-rest, or the flight did not start)"
        error = np.array([e - tr for e, tr in airborne])
        lines = [f"estimate vs truth over {len(airborne)} airborne samples (printed at {1 / self.period_s:g} Hz):"]
        for k, name in enumerate(("vx m/s", "vy m/s", "vz m/s", "d m", "roll deg", "pitch deg")):
            lines.append(f"  {name:<9} mean {error[:, k].mean():+.4f}  std {error[:, k].std():.4f}")
        return "\n".join(lines)


def format_report(report: RunReport, daemon: Daemon) -> str:
    health = daemon.estimation.health(time.monotonic())
    sent = 0 if daemon.commands is None else daemon.commands.stats.sent
    lines = [f"companiond demo: exit {report.exit_code} ({report.reason})",
             f"flight controller armed at exit: {report.fc_armed_at_exit}; attitude commands sent: {sent}",
             f"estimator: mode {health.mode}, gyro calibrated {health.gyro_calibrated}, flow "
             f"{health.flow_accepted} accepted / {health.flow_rejected} gated / {health.flow_invalid} invalid, sonar "
             f"{health.range_accepted} / {health.range_rejected} / {health.range_invalid}, diverged {health.diverged}"]
    if daemon.px4flow is not None:
        lines.append("px4flow: " + ", ".join(f"{k} {v}" for k, v in daemon.px4flow.stats().items() if v))
    lines.append(f"perception: {daemon.perception.summary()}")
    for group, counters in report.fc_stats.items():
        shown = ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in counters.items())
        lines.append(f"fc {group}: {shown}")
    return "\n".join(lines)


async def _main(config: Config, duration_s: float, motion: str) -> tuple[RunReport, Daemon, Observer]:
    daemon = Daemon(config)
    truth = getattr(trajectory, motion)() if motion in ("hover", "teleoperated") else None
    observer = Observer(daemon, truth, 0.5)
    watcher = asyncio.create_task(observer.run(), name="demo-observer")
    try:
        report = await daemon.run(duration_s=duration_s)
    finally:
        watcher.cancel()
    return report, daemon, observer


def replay_log(path: str) -> None:
    """The flight log the daemon just wrote, replayed through the same estimator, map and avoidance."""
    from companiond.replay import Replay

    progress(f"phase 2/3, done; replaying its flight log {path}")
    started = time.monotonic()
    report = Replay(path).run()
    verdict = ("IDENTICAL, bit for bit" if report.identical else
               f"diverged: {report.first_divergence}" if report.first_divergence else "map not replayed")
    print(f"flight log replay: {report.steps} perception steps ({report.steps_with_frames} with a depth frame), "
          f"{report.imu_samples} IMU samples: {verdict} ({time.monotonic() - started:.1f} s)")


def estimation_plot(observer: Observer) -> str:
    from sim.plots import time_series

    rows = [(t, e, tr) for t, e, tr, _ in observer.rows if tr is not None]
    t = np.array([r[0] for r in rows])
    est = np.array([r[1] for r in rows])
    truth = np.array([r[2] for r in rows])
    return time_series("Teleoperated flight: velocity in H, estimate vs truth", "m/s",
                       [("vx estimate", t, est[:, 0]), ("vx truth", t, truth[:, 0]),
                        ("vy estimate", t, est[:, 1]), ("vy truth", t, truth[:, 1])])


def avoidance_flight() -> tuple[str, str]:
    """(summary, top-view SVG) of a closed-loop flight past a pillar into a wall at 45 degrees."""
    from sim.avoidance_run import constant, fly
    from sim.depth_camera import Box, World, rotated_wall
    from sim.plots import top_view

    world = World((Box((1.8, 0.6, -3.0), (2.2, 1.0, 0.0)), rotated_wall((3.5, -2.0), math.radians(45), 7.0)))
    last_report = [time.monotonic()]

    def report_progress(t_s: float) -> None:
        if time.monotonic() - last_report[0] >= PROGRESS_PERIOD_S:
            last_report[0] = time.monotonic()
            progress(f"phase 3/3, avoidance flight: {t_s:.1f} of 16 s simulated")

    flight = fly(world, constant((0.5, 0.0, 0.0)), 16.0, on_frame=report_progress)
    path = flight.position_ned_m[:, :2]
    travelled = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    summary = (f"avoidance flight: operator pushes 0.5 m/s straight ahead for 16 s; travelled {travelled:.1f} m, "
               f"ended at ({path[-1][0]:.2f}, {path[-1][1]:.2f}) m; minimum clearance {flight.clearance_m.min():.2f} m "
               f"(S_R radius 0.50 m); {flight.obstacle_map.recentres} grid re-centrings")
    footprints = [box.corners_ned_m()[:4, :2][[0, 1, 3, 2]] for box in world.boxes]  # the 4 bottom corners, in order
    return summary, top_view("Avoidance: top view, S_R every second", footprints, path, 0.5)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond-demo", description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--config", default="config.toml")
    parser.add_argument("--motion", default="teleoperated", choices=("at-rest", "hover", "teleoperated"))
    parser.add_argument("--duration-s", type=float, default=34.0)
    parser.add_argument("--output", default="demo-output", help="folder for the SVG plots")
    args = parser.parse_args(argv)
    config = load_or_report(args.config)
    if config is None:
        return EX_CONFIG
    if config.fc.backend != "emulated":
        print("companiond demo: the demo needs fc.backend = \"emulated\"", file=sys.stderr)
        return EX_CONFIG
    config = _with_the_emulated_boards_calibration(_with_motion(config, args.motion))
    setup_logging("warning")
    progress(f"phase 1/3, daemon start-up: {args.config}, motion {args.motion}, {args.duration_s:g} s of flight")
    with asyncio.Runner(loop_factory=_new_event_loop) as runner:
        report, daemon, observer = runner.run(_main(config, args.duration_s, args.motion))
    print()
    print(observer.report())
    print(format_report(report, daemon))
    if daemon.recorder is not None and daemon.recorder.writer.paths():
        replay_log(daemon.recorder.writer.paths()[0])
    output = Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    if any(tr is not None for _, _, tr, _ in observer.rows):
        (output / "estimation.svg").write_text(estimation_plot(observer))
    print()
    progress("phase 3/3, closed-loop avoidance flight through rendered depth frames (16 s simulated)")
    summary, svg = avoidance_flight()
    (output / "avoidance.svg").write_text(svg)
    print(summary)
    print(f"plots: {output}/estimation.svg, {output}/avoidance.svg")
    progress(f"done: exit {report.exit_code}")
    return report.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
