"""The replay's picture with a changed configuration: the reference velocity the recorded flight
flew (grey) and the one the changed configuration gives on the same inputs (blue), x and y of H.
Drawn with OpenCV like the ULog replay's (companiond/ulog_plot.py, whose panel it reuses)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from companiond.ulog_plot import _ESTIMATE, _REFERENCE, _panel, write_png

WIDTH_PX, HEIGHT_PX = 1200, 640


def draw(t_s: Sequence[float], recorded_h_mps: Sequence[Sequence[float]],
         replayed_h_mps: Sequence[Sequence[float]]) -> np.ndarray:
    """Per step: its time, the recorded and the replayed reference velocity (x, y, z of H)."""
    image = np.full((HEIGHT_PX, WIDTH_PX, 3), 255, dtype=np.uint8)
    t = np.asarray(t_s, dtype=float)
    t = t - t[0]
    recorded, replayed = np.asarray(recorded_h_mps), np.asarray(replayed_h_mps)
    no_flight = np.zeros(len(t), dtype=bool)
    top, gap, bottom = 56, 40, 46
    height = (HEIGHT_PX - top - gap - bottom) // 2
    for row, (axis, label) in enumerate(((0, "reference x_H"), (1, "reference y_H"))):
        y0 = top + row * (height + gap)
        _panel(image, (70, y0, WIDTH_PX - 20, y0 + height), (0.0, float(t[-1])), label, no_flight,
               [(t, recorded[:, axis], _REFERENCE, 5), (t, replayed[:, axis], _ESTIMATE, 2)], t, row == 1,
               unit="m/s")
    return image


def write_reference_plot(path: str, t_s: Sequence[float], recorded_h_mps: Sequence[Sequence[float]],
                         replayed_h_mps: Sequence[Sequence[float]]) -> None:
    write_png(path, draw(t_s, recorded_h_mps, replayed_h_mps))
