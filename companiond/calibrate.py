"""`companiond calibrate accel`: collect still orientations over the FC link, fit, write the config.

    companiond calibrate accel --config config.toml --out samples.csv [--write config.toml]
    companiond calibrate accel --fit samples.csv [--write config.toml]

Collection opens the flight controller as the daemon would (the emulated backend too) and
captures the mean reading of each still, new orientation (filters/calibration.py), printing what to
do next. The raw readings are used: the calibration being fitted must not be applied to them.
"""

from __future__ import annotations

import asyncio
import csv
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from companiond.config import EX_CONFIG, Config, ConfigError, load_config
from drivers.fc.messages import STANDARD_GRAVITY_MPS2
from filters.calibration import AccelCalibration, CalibrationError, StillnessCollector, fit_accel_ellipsoid

EXIT_FIT_REFUSED = 65  # EX_DATAERR
FACES = ["level", "upside down", "nose up", "nose down", "on its right side", "on its left side"]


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


async def collect(config: Config, orientations: int, timeout_s: float, out=sys.stdout) -> list[tuple[float, float, float]]:
    """Capture `orientations` still, distinct orientations from the live IMU stream."""
    from companiond.daemon import link_settings
    from companiond.emulated import EmulatedDevices
    from drivers.fc.link import FcLink

    collector = StillnessCollector(window=round(config.fc.imu_rate_hz))
    g = STANDARD_GRAVITY_MPS2
    if config.px4flow.backend == "emulated":
        config = config.model_copy(update={"px4flow": config.px4flow.model_copy(update={"backend": "disabled"})})
    async with EmulatedDevices(config) as devices:
        port = devices.ports.get("fc", config.fc.port)
        async with FcLink(link_settings(config, port), time.monotonic) as link:
            await link.handshake()
            subscription = link.subscribe_imu(maxlen=4096)
            print(f"Hold the vehicle still {FACES[0]}; then turn it onto each face and hold it still "
                  f"({orientations} orientations).", file=out)
            deadline = asyncio.get_running_loop().time() + timeout_s
            async with asyncio.timeout_at(deadline):
                async for sample in subscription:
                    event = collector.add(tuple(a / g for a in sample.accel_q_mps2), sample.gyro_q_radps)
                    if event is None:
                        continue
                    if event.kind == "captured":
                        mean = ", ".join(f"{v:+.4f}" for v in event.mean_g)
                        print(f"  captured {event.captured}/{orientations}: ({mean}) g", file=out)
                        if event.captured >= orientations:
                            break
                        hint = FACES[event.captured] if event.captured < len(FACES) else "an oblique orientation"
                        print(f"  next: {hint}, then hold still", file=out)
                    elif event.kind == "repeated":
                        print("  this orientation is captured already: turn the vehicle to a new one", file=out)
    return collector.captured


def main(args) -> int:
    try:
        if args.fit:
            samples = read_samples(args.fit)
        else:
            try:
                config = load_config(args.config)
            except ConfigError as exc:
                for problem in exc.problems:
                    print(f"companiond: config error: {problem}", file=sys.stderr)
                return EX_CONFIG
            try:
                captured = asyncio.run(collect(config, args.orientations, args.timeout_s))
            except TimeoutError:
                print(f"companiond calibrate: not all orientations captured within {args.timeout_s:g} s",
                      file=sys.stderr)
                return 1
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
        print(f"written to [estimator.calibration] of {args.write}")
    else:
        print(calibration.toml(), end="")
    return 0
