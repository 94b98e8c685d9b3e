"""`companiond calibrate accel`: collect still orientations over the FC link, fit, write the config.

    companiond calibrate accel --config config.toml --out samples.csv [--write my-config.toml]
    companiond calibrate accel --fit samples.csv [--write my-config.toml]

Collection opens the flight controller as the daemon would (the emulated backend too) and
captures the mean reading of each still, new orientation (filters/calibration.py), printing what to
do next. The raw readings are used: the calibration being fitted must not be applied to them.

Nobody can turn an emulated vehicle by hand, so with `fc.backend = "emulated"` the emulator runs
the tumble motion for the collection (whatever `emulator.motion` says; the file is not changed):
it turns the vehicle onto each face in turn and the collection finishes in about 30 s. A collection
that stops advancing says why after STALL_S instead of waiting out the timeout in silence.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import os
import re
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from companiond.config import EX_CONFIG, Config
from companiond.config_files import ConfigError, check_runtime_dir, load_config
from drivers.fc.messages import STANDARD_GRAVITY_MPS2
from filters.calibration import AccelCalibration, CalibrationError, StillnessCollector, fit_accel_ellipsoid

EXIT_FIT_REFUSED = 65  # EX_DATAERR
FACES = ["level", "upside down", "nose up", "nose down", "on its right side", "on its left side"]
STALL_S = 15.0
"""No new orientation for this long: say why. Long enough for a person to turn the vehicle and hold it
(the emulated tumble takes 4.5 s per face), short enough that nobody waits the 300 s timeout for nothing."""


class CollectionStalled(Exception):
    """The collection cannot finish: the emulated vehicle shows no further orientation (local, final)."""


def read_samples(path: str | Path) -> np.ndarray:
    with open(path, newline="", encoding="utf-8") as handle:
        rows = [row for row in csv.DictReader(handle)]
    try:
        return np.array([[float(r["ax_g"]), float(r["ay_g"]), float(r["az_g"])] for r in rows])
    except (KeyError, ValueError) as exc:
        raise CalibrationError(f"{path}: expected columns ax_g, ay_g, az_g with numbers ({exc})") from None


def write_samples(path: str | Path, samples: list[tuple[float, float, float]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["ax_g", "ay_g", "az_g"])
        writer.writerows([[f"{v:.6f}" for v in sample] for sample in samples])


def write_calibration(config_path: str | Path, calibration: AccelCalibration) -> None:
    """Put the result into [estimator.calibration] of the file, keeping everything else; validate first."""
    path = Path(config_path)
    text = path.read_text(encoding="utf-8")
    values = {"accel_scale": f"[{', '.join(f'{v:.5f}' for v in calibration.scale)}]",
              "accel_offset_g": f"[{', '.join(f'{v:.5f}' for v in calibration.offset_g)}]"}
    section = re.search(r"^\[estimator\.calibration\][^\n]*\n(.*?)(?=^\[|\Z)", text, re.MULTILINE | re.DOTALL)
    if section is None:
        text = text.rstrip("\n") + "\n\n[estimator.calibration]\n" + "".join(f"{k} = {v}\n" for k, v in values.items())
    else:
        body = section.group(1)
        for key, value in values.items():
            pattern = re.compile(rf"^{key}\s*=.*$", re.MULTILINE)
            body = pattern.sub(f"{key} = {value}", body) if pattern.search(body) else f"{key} = {value}\n" + body
        text = text[:section.start(1)] + body + text[section.end(1):]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        load_config(tmp)
    except ConfigError:
        tmp.unlink()
        raise
    os.replace(tmp, path)


def collection_config(config: Config, out: TextIO) -> Config:
    """The configuration to collect with: an emulated FC runs the tumble motion (one line says so).

    An emulated vehicle at rest (the shipped config) or flying a script never shows six faces, and
    nobody can pick it up; the tumble is the emulator's calibration routine. Only this run changes:
    the file keeps its motion. The emulated PX4Flow is not needed and not started.
    """
    if config.px4flow.backend == "emulated":
        config = config.model_copy(update={"px4flow": config.px4flow.model_copy(update={"backend": "disabled"})})
    if config.fc.backend != "emulated" or config.emulator.motion == "tumble":
        return config
    print(f'fc.backend is "emulated": the emulator runs motion "tumble" for this calibration (instead of '
          f'"{config.emulator.motion}"), turning the vehicle onto each face by itself', file=out)
    return config.model_copy(update={"emulator": config.emulator.model_copy(update={"motion": "tumble"})})


class CollectionGuide:
    """Feeds the StillnessCollector and tells the operator what to do, including why nothing advances.

    Sans-IO: samples with their receive time in, lines to `out`. Without a new capture for `stall_s`
    (and again every `stall_s`) it says why: the vehicle keeps moving, or it is held still where it
    was captured already. With an emulated FC nobody can turn the vehicle, so a stall is final there
    (`final_on_stall`): CollectionStalled instead of waiting out the timeout.
    """

    def __init__(self, collector: StillnessCollector, orientations: int, out: TextIO, start_s: float,
                 still_s: float, stall_s: float = STALL_S, final_on_stall: bool = False):
        self.collector = collector
        self.orientations = orientations
        self.out = out
        self.still_s = still_s
        self.stall_s = stall_s
        self.final_on_stall = final_on_stall
        self._progress_s = start_s
        self._last_kind: str | None = None

    def _next_hint(self) -> str:
        captured = len(self.collector.captured)
        return FACES[captured] if captured < len(FACES) else "an oblique orientation"

    def start(self) -> None:
        print(f"Hold the vehicle still {FACES[0]}; then turn it onto each face and hold it still "
              f"({self.orientations} orientations, {self.still_s:g} s still each).", file=self.out)

    def add(self, accel_g: tuple[float, float, float], gyro_radps: tuple[float, float, float], now_s: float) -> bool:
        """Feed one sample; True once every orientation is captured."""
        event = self.collector.add(accel_g, gyro_radps)
        if event is not None:
            self._last_kind = event.kind
            if event.kind == "captured":
                self._progress_s = now_s
                mean = ", ".join(f"{v:+.4f}" for v in event.mean_g or ())
                print(f"  captured {event.captured}/{self.orientations}: ({mean}) g", file=self.out)
                if event.captured >= self.orientations:
                    return True
                print(f"  next: {self._next_hint()}, then hold still", file=self.out)
            elif event.kind == "repeated":
                print("  this orientation is captured already: turn the vehicle to a new one", file=self.out)
        if now_s - self._progress_s >= self.stall_s:
            self._stalled(now_s)
        return False

    def _stalled(self, now_s: float) -> None:
        captured = len(self.collector.captured)
        if self.final_on_stall:
            raise CollectionStalled(
                f"the emulated vehicle showed no new orientation for {self.stall_s:g} s after {captured} of "
                f"{self.orientations} (its tumble has ended): ask for at most {captured} with --orientations")
        self._progress_s = now_s  # say it again after another stall_s, not on every sample
        if self._last_kind == "moving":
            why = (f"the vehicle is not still: put it down {self._next_hint()} and let go for {self.still_s:g} s "
                   f"(every gyro axis within {self.collector.gyro_spread_radps:g} rad/s and every accelerometer "
                   f"axis within {self.collector.accel_spread_g:g} g)")
        else:
            why = (f"the vehicle is held still in an orientation captured already: turn it {self._next_hint()} "
                   f"(well away from every captured one) and hold it still for {self.still_s:g} s")
        print(f"  no new orientation for {self.stall_s:g} s ({captured}/{self.orientations} captured): {why}",
              file=self.out)


async def collect(config: Config, orientations: int, timeout_s: float, out: TextIO | None = None,
                  stall_s: float = STALL_S) -> list[tuple[float, float, float]]:
    """Capture `orientations` still, distinct orientations from the live IMU stream.

    TimeoutError after `timeout_s`; CollectionStalled when an emulated vehicle stops offering new ones.
    """
    from companiond.clock import SystemClock
    from companiond.daemon import link_settings
    from companiond.emulated import EmulatedDevices
    from drivers.fc.link import FcLink

    out = out if out is not None else sys.stdout
    clock = SystemClock()
    config = collection_config(config, out)
    rate_hz = config.fc.imu_rate_hz
    collector = StillnessCollector(window=round(rate_hz))
    g = STANDARD_GRAVITY_MPS2
    async with EmulatedDevices(config) as devices:
        port = devices.ports.get("fc", config.fc.port)
        async with FcLink(link_settings(config, port), clock) as link:
            await link.handshake()
            subscription = link.subscribe_imu(maxlen=4096)
            guide = CollectionGuide(collector, orientations, out, clock.monotonic_s(), collector.window / rate_hz,
                                    stall_s, final_on_stall=config.fc.backend == "emulated")
            guide.start()
            deadline = asyncio.get_running_loop().time() + timeout_s
            async with asyncio.timeout_at(deadline):
                async for sample in subscription:
                    accel_g = (sample.accel_q_mps2[0] / g, sample.accel_q_mps2[1] / g, sample.accel_q_mps2[2] / g)
                    if guide.add(accel_g, sample.gyro_q_radps, sample.t_rx_s):
                        break
    return collector.captured


def _report_config_error(exc: ConfigError) -> None:
    for problem in exc.problems:
        print(f"companiond: config error: {problem}", file=sys.stderr)


def _collect_live(args: argparse.Namespace) -> list[tuple[float, float, float]] | int:
    """The captured samples, or the exit code after saying in one line why there are none."""
    from companiond.emulated import EmulatorError
    from drivers.fc.link import FcLinkError

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        _report_config_error(exc)
        return EX_CONFIG
    if config.fc.backend == "emulated":  # the emulator puts its ptys there
        problems = check_runtime_dir(config)
        for problem in problems:
            print(f"companiond: config error: {problem}", file=sys.stderr)
        if problems:
            return EX_CONFIG
    try:
        return asyncio.run(collect(config, args.orientations, args.timeout_s))
    except TimeoutError:
        print(f"companiond calibrate: not all orientations captured within {args.timeout_s:g} s", file=sys.stderr)
    except CollectionStalled as exc:
        print(f"companiond calibrate: cannot finish: {exc}", file=sys.stderr)
    except (FcLinkError, EmulatorError) as exc:
        print(f"companiond calibrate: flight controller: {exc}", file=sys.stderr)
    return 1


def main(args: argparse.Namespace) -> int:
    """Collect (or read) samples, fit, print or write.

    Exit codes: 0 done, 2 --write names no file, 65 fit refused, 78 configuration error, 1 otherwise.
    """
    if args.write and not Path(args.write).is_file():  # say so before a collection, not after it
        print(f"companiond calibrate: --write {args.write}: no such file; it must be an existing configuration "
              "to update (e.g. cp config.toml my-config.toml)", file=sys.stderr)
        return 2
    try:
        if args.fit:
            samples = read_samples(args.fit)
        else:
            captured = _collect_live(args)
            if isinstance(captured, int):
                return captured
            samples = np.array(captured)
            if args.out:
                write_samples(args.out, captured)
                print(f"samples saved to {args.out}")
        calibration = fit_accel_ellipsoid(samples)
    except CalibrationError as exc:
        print(f"companiond calibrate: refused: {exc}", file=sys.stderr)
        return EXIT_FIT_REFUSED
    except OSError as exc:
        print(f"companiond calibrate: {exc}", file=sys.stderr)
        return 1
    print(f"fit over {len(samples)} samples, {calibration.orientations} orientations: residual RMS "
          f"{calibration.residual_rms_g * 1000:.2f} mg, condition {calibration.condition:.3g}")
    if args.write:
        try:
            write_calibration(args.write, calibration)
        except ConfigError as exc:
            print(f"companiond calibrate: not written, the result would make {args.write} invalid: {exc}",
                  file=sys.stderr)
            return EX_CONFIG
        except OSError as exc:
            print(f"companiond calibrate: not written: {exc}", file=sys.stderr)
            return 1
        print(f"written to [estimator.calibration] of {args.write}")
    else:
        print(calibration.toml(), end="")
    return 0
