"""The IMU offsets learned on the ground, kept across restarts under the state directory.

A daemon restarted in flight (exit 1 -> systemd restarts it) or an FC that boots armed never has a
ground phase: without these the gyro offset is never learned and the estimate drifts with it.
The file is small JSON written atomically (write, fsync, rename), so a power cut leaves the old one
or the new one, never half of either. Whatever is wrong with a file (missing, unreadable, not JSON,
non-finite or implausible values) makes `load` return None with the reason, never raise.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

FILE_NAME = "imu-offsets.json"
VERSION = 1
MAX_GYRO_OFFSET_RADPS = 0.5
"""A learned gyro offset above this (28 deg/s) is not an offset but a broken sensor or a moved vehicle."""
MAX_ACCEL_OFFSET_MPS2 = 2.0


@dataclass(frozen=True, slots=True)
class SavedOffsets:
    gyro_offset_q_radps: tuple[float, float, float]
    accel_offset_q_mps2: tuple[float, float, float]
    saved_at_unix_s: float
    """Wall-clock time of the save (for the log line: how old the restored offsets are)."""


def state_file(state_dir: str) -> Path | None:
    """The offsets file under `state_dir`, or under $STATE_DIRECTORY (systemd's StateDirectory=) when
    `state_dir` is empty; None when neither is set (persistence off)."""
    directory = state_dir or os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(directory) / FILE_NAME if directory else None


def _vector(value: object, bound: float, name: str) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value)):
        raise ValueError(f"{name} is not a list of 3 numbers")
    out = (float(value[0]), float(value[1]), float(value[2]))
    if not all(math.isfinite(v) and abs(v) <= bound for v in out):
        raise ValueError(f"{name} {out} is not finite or above {bound:g}")
    return out


def load(path: Path) -> tuple[SavedOffsets | None, str]:
    """(the saved offsets, "") or (None, why not)."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, f"no saved offsets at {path}"
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"cannot read {path}: {exc}"
    try:
        if not isinstance(raw, dict) or raw.get("version") != VERSION:
            raise ValueError(f"not a version {VERSION} offsets file")
        saved_at = raw.get("saved_at_unix_s")
        if not isinstance(saved_at, (int, float)) or not math.isfinite(saved_at):
            raise ValueError("saved_at_unix_s is not a finite number")
        return SavedOffsets(_vector(raw.get("gyro_offset_q_radps"), MAX_GYRO_OFFSET_RADPS, "gyro_offset_q_radps"),
                            _vector(raw.get("accel_offset_q_mps2"), MAX_ACCEL_OFFSET_MPS2, "accel_offset_q_mps2"),
                            float(saved_at)), ""
    except ValueError as exc:
        return None, f"ignoring {path}: {exc}"


def save(path: Path, offsets: SavedOffsets) -> None:
    """Write atomically; raises OSError (the caller logs it and flies on: persistence is a convenience)."""
    _vector(list(offsets.gyro_offset_q_radps), MAX_GYRO_OFFSET_RADPS, "gyro_offset_q_radps")
    _vector(list(offsets.accel_offset_q_mps2), MAX_ACCEL_OFFSET_MPS2, "accel_offset_q_mps2")
    text = json.dumps({"version": VERSION, "gyro_offset_q_radps": list(offsets.gyro_offset_q_radps),
                       "accel_offset_q_mps2": list(offsets.accel_offset_q_mps2),
                       "saved_at_unix_s": offsets.saved_at_unix_s}, indent=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
