"""The replay's picture: roll and pitch of the estimator over the log's own attitude, flight shaded.

Drawn with OpenCV (a dependency already; no plotting library on the vehicle's image): `draw` is pure
(arrays in, a BGR image out), `write_png` is the file edge.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from companiond.replay_ulog import ReplayInput, ReplayRun, euler_from_quaternion

WIDTH_PX, HEIGHT_PX = 1200, 720
_LEFT, _RIGHT, _TOP, _BOTTOM, _GAP = 70, 20, 56, 46, 40
_WHITE, _BLACK, _GRID = (255, 255, 255), (0, 0, 0), (225, 225, 225)
_FLIGHT = (200, 240, 255)
"""Light amber (BGR) behind the flight phase."""
_ESTIMATE = (200, 90, 0)
_REFERENCE = (165, 165, 165)
"""Drawn wide under the estimate, so that where they agree the grey shows as a halo around the blue."""
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_MAX_POINTS = 20_000
"""Per line: more than enough for 1,100 columns, and it bounds the drawing time of an hour-long log."""


def nice_step(span: float, ticks: int = 6) -> float:
    """A step of 1, 2 or 5 times a power of ten giving about `ticks` ticks over `span`."""
    raw = max(span, 1e-9) / ticks
    power = 10.0 ** math.floor(math.log10(raw))
    return next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)


def draw(log: ReplayInput, run: ReplayRun, width_px: int = WIDTH_PX, height_px: int = HEIGHT_PX) -> np.ndarray:
    image = np.full((height_px, width_px, 3), _WHITE, dtype=np.uint8)
    ref_roll, ref_pitch, _ = euler_from_quaternion(log.attitude_q)
    t0, t1 = float(log.imu_t_s[0]), float(log.imu_t_s[-1])
    stride = max(1, len(log.imu_t_s) // _MAX_POINTS)
    panel_h = (height_px - _TOP - _BOTTOM - _GAP) // 2
    title = f"{log.name}: estimator (blue) vs the log's vehicle_attitude (grey); flight shaded"
    cv2.putText(image, title, (_LEFT, 22), _FONT, 0.6, _BLACK, 1, cv2.LINE_AA)
    for row, (label, ref, est) in enumerate((("roll", ref_roll, run.roll_rad), ("pitch", ref_pitch, run.pitch_rad))):
        top = _TOP + row * (panel_h + _GAP)
        box = (_LEFT, top, width_px - _RIGHT, top + panel_h)
        _panel(image, box, (t0, t1), label, run.flight,
               [(log.attitude_t_s, np.degrees(ref), _REFERENCE, 4),
                (log.imu_t_s[::stride], np.degrees(est[::stride]), _ESTIMATE, 1)], log.imu_t_s,
               x_labels=row == 1)
    return image


def _panel(image: np.ndarray, box: tuple[int, int, int, int], t_range: tuple[float, float], label: str,
           flight: np.ndarray, lines: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int], int]],
           imu_t_s: np.ndarray, x_labels: bool, unit: str = "deg") -> None:
    x0, y0, x1, y1 = box
    t0, t1 = t_range[0], max(t_range[1], t_range[0] + 1e-6)
    values = np.concatenate([v[(t >= t0) & (t <= t1) & np.isfinite(v)] for t, v, _, _ in lines])
    lo, hi = (float(values.min()), float(values.max())) if values.size else (-1.0, 1.0)
    middle, half = (lo + hi) / 2, max((hi - lo) / 2 * 1.1, 1.0)
    lo, hi = middle - half, middle + half

    def x_of(t: np.ndarray) -> np.ndarray:
        return x0 + (t - t0) / (t1 - t0) * (x1 - x0)

    def y_of(v: np.ndarray) -> np.ndarray:
        return y1 - (v - lo) / (hi - lo) * (y1 - y0)

    changes = np.flatnonzero(np.diff(flight.astype(np.int8))) + 1
    for start, stop in zip(np.r_[0, changes], np.r_[changes, len(flight)], strict=True):
        if flight[start]:
            cv2.rectangle(image, (int(x_of(imu_t_s[start])), y0), (int(x_of(imu_t_s[stop - 1])), y1), _FLIGHT, -1)
    step = nice_step(hi - lo)
    for tick in np.arange(math.ceil(lo / step) * step, hi, step):
        y = int(round(float(y_of(tick))))
        cv2.line(image, (x0, y), (x1, y), _GRID, 1)
        cv2.putText(image, f"{tick:g}", (8, y + 5), _FONT, 0.45, _BLACK, 1, cv2.LINE_AA)
    t_step = nice_step(t1 - t0, ticks=10)
    for tick in np.arange(math.ceil(t0 / t_step) * t_step, t1, t_step):
        x = int(round(float(x_of(tick))))
        cv2.line(image, (x, y0), (x, y1), _GRID, 1)
        if x_labels:
            cv2.putText(image, f"{tick:g}", (x - 12, y1 + 18), _FONT, 0.45, _BLACK, 1, cv2.LINE_AA)
    for t, v, colour, thickness in lines:
        keep = (t >= t0) & (t <= t1) & np.isfinite(v)
        points = np.column_stack([x_of(t[keep]), y_of(v[keep])]).round().astype(np.int32)
        cv2.polylines(image, [points], False, colour, thickness, cv2.LINE_AA)
    cv2.rectangle(image, (x0, y0), (x1, y1), _BLACK, 1)
    cv2.putText(image, f"{label} ({unit})", (x0, y0 - 8), _FONT, 0.55, _BLACK, 1, cv2.LINE_AA)
    if x_labels:
        cv2.putText(image, "time since the log's start (s)", ((x0 + x1) // 2 - 120, y1 + 38), _FONT, 0.5,
                    _BLACK, 1, cv2.LINE_AA)


def write_png(path: str, image: np.ndarray) -> None:
    """OSError when the file cannot be written (cv2.imwrite only answers False)."""
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    with open(path, "wb") as handle:
        handle.write(encoded.tobytes())
