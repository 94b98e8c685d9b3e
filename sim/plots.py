"""Dependency-free SVG plots for the demo report: time series, and a top view of a flight."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
WIDTH, HEIGHT, MARGIN = 720, 300, 50


def _scale(values: np.ndarray, lo: float, hi: float, a: float, b: float) -> np.ndarray:
    span = hi - lo if hi > lo else 1.0
    return a + (values - lo) / span * (b - a)


def _frame(title: str, x_label: str, y_label: str, x_range: tuple[float, float],
           y_range: tuple[float, float]) -> list[str]:
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" font-family="sans-serif" '
           f'font-size="11"><rect width="100%" height="100%" fill="white"/>',
           f'<text x="{WIDTH / 2}" y="16" text-anchor="middle" font-size="13">{title}</text>',
           f'<rect x="{MARGIN}" y="{MARGIN / 2 + 4}" width="{WIDTH - 2 * MARGIN}" height="{HEIGHT - 1.5 * MARGIN - 4}" '
           'fill="none" stroke="#888"/>',
           f'<text x="{WIDTH / 2}" y="{HEIGHT - 8}" text-anchor="middle">{x_label}</text>',
           f'<text x="12" y="{HEIGHT / 2}" transform="rotate(-90 12 {HEIGHT / 2})" '
           f'text-anchor="middle">{y_label}</text>']
    for frac in (0.0, 0.5, 1.0):
        x = x_range[0] + frac * (x_range[1] - x_range[0])
        y = y_range[0] + frac * (y_range[1] - y_range[0])
        px = MARGIN + frac * (WIDTH - 2 * MARGIN)
        py = HEIGHT - MARGIN - frac * (HEIGHT - 1.5 * MARGIN - 4)
        out.append(f'<text x="{px:.0f}" y="{HEIGHT - MARGIN + 14}" text-anchor="middle">{x:.3g}</text>')
        out.append(f'<text x="{MARGIN - 4}" y="{py + 4:.0f}" text-anchor="end">{y:.3g}</text>')
    return out


def time_series(title: str, y_label: str, series: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> str:
    """One chart; series are (label, t, y)."""
    t_all = np.concatenate([s[1] for s in series])
    y_all = np.concatenate([s[2] for s in series])
    finite = np.isfinite(y_all)
    x_range = (float(t_all.min()), float(t_all.max()))
    y_range = (float(y_all[finite].min()), float(y_all[finite].max())) if finite.any() else (0.0, 1.0)
    out = _frame(title, "t (s)", y_label, x_range, y_range)
    for n, (label, t, y) in enumerate(series):
        ok = np.isfinite(y)
        px = _scale(t[ok], *x_range, MARGIN, WIDTH - MARGIN)
        py = _scale(y[ok], *y_range, HEIGHT - MARGIN, MARGIN / 2 + 4)
        points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py, strict=True))
        colour = COLOURS[n % len(COLOURS)]
        out.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{points}"/>')
        out.append(f'<text x="{MARGIN + 8 + 150 * n}" y="{MARGIN / 2 + 18}" fill="{colour}">{label}</text>')
    return "\n".join(out + ["</svg>"])


def top_view(title: str, footprints: Sequence[np.ndarray], path_xy: np.ndarray, radius_m: float,
             every: int = 30) -> str:
    """Obstacle footprints ((k, 2) polygons of (x, y)) and a path, NED (x up the page, y to the right);
    circles of radius_m along the path."""
    xs = np.concatenate([path_xy[:, 0]] + [np.asarray(f)[:, 0] for f in footprints])
    ys = np.concatenate([path_xy[:, 1]] + [np.asarray(f)[:, 1] for f in footprints])
    x_range = (float(xs.min()) - 0.5, float(xs.max()) + 0.5)
    y_range = (float(ys.min()) - 0.5, float(ys.max()) + 0.5)
    plot_w, plot_h = WIDTH - 2 * MARGIN, HEIGHT - 1.5 * MARGIN - 4
    scale = min(plot_w / (y_range[1] - y_range[0]), plot_h / (x_range[1] - x_range[0]))
    # equal scales on both axes: the labelled ranges are what the plot area shows at that scale
    y_range = (y_range[0], y_range[0] + plot_w / scale)
    x_range = (x_range[0], x_range[0] + plot_h / scale)

    def to_px(x: float, y: float) -> tuple[float, float]:
        return MARGIN + (y - y_range[0]) * scale, HEIGHT - MARGIN - (x - x_range[0]) * scale

    out = _frame(title, "y east (m)", "x north (m)", y_range, x_range)
    for footprint in footprints:
        corners = " ".join("{:.1f},{:.1f}".format(*to_px(float(x), float(y))) for x, y in np.asarray(footprint))
        out.append(f'<polygon points="{corners}" fill="#999"/>')
    points = " ".join("{:.1f},{:.1f}".format(*to_px(x, y)) for x, y in path_xy)
    out.append(f'<polyline fill="none" stroke="{COLOURS[0]}" stroke-width="1.5" points="{points}"/>')
    for x, y in path_xy[::every]:
        cx, cy = to_px(x, y)
        out.append(f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="{radius_m * scale:.1f}" fill="none" stroke="#d62728" '
                   'stroke-width="0.7"/>')
    return "\n".join(out + ["</svg>"])
