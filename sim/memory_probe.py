"""Where the map remembers a point of the scene, next to where it is: the probe that explains contacts.

A scenario flight that touches an edge nearly always does so on memory: the edge was last seen some
seconds before, inside the camera's blind range or outside its view, and the velocity estimate's
error has moved the remembered edge off the real one since (docs/occupancy.md, What remains). This
probe flies one scene and, every `every_s` between `from_s` and `to_s`, prints for a point of the
scene (an edge's corner, say): the vehicle's true place, the point's distance and bearing from the
camera axis (is it in view? is it nearer than the blind range?), where the map's nearest occupied
bin at the body's height lies in the scene frame (placed by the true pose, so its offset from the
point is the memory's error as the avoidance sees it), and the estimate's position error since the
start (odometry against truth).

    python -m sim.scenarios memory scenarios/zigzag_1_2.toml --seed 201 --point 4.425 0.4 --from 50 --to 63
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companiond.config import Config
from occupancy.avoidance import Avoidance
from occupancy.look import wrap
from sim.flight import FlightResult, Realism, Vehicle, fly_scene, scene_from_ned
from sim.scene import Scene

DEFAULT_REALISM = Realism()
BAND_M = 0.25
"""Bins within this of the body's height count (the body's half-height plus the avoidance's margin)."""


@dataclass(frozen=True, slots=True)
class MemorySample:
    t_s: float
    position_m: tuple[float, float]
    """The vehicle's true place (scene frame)."""
    yaw_rad: float
    distance_m: float
    """From the vehicle to the point, horizontally."""
    bearing_rad: float
    """Of the point from the camera's axis (the vehicle's heading); within +-29 degrees it is in view."""
    remembered_m: tuple[float, float] | None
    """The nearest occupied bin (p > p_min, at the body's height) to the point, in the scene frame by
    the true pose; None if the map holds none within 1 m of it."""
    estimate_error_m: tuple[float, float]
    """Truth minus the map's odometry, since the start (scene frame)."""
    look: str

    def memory_offset_m(self, point_m: tuple[float, float]) -> tuple[float, float] | None:
        """Remembered minus the point: (0, 0) for a memory that sits where the surface is."""
        if self.remembered_m is None:
            return None
        return self.remembered_m[0] - point_m[0], self.remembered_m[1] - point_m[1]


def remembered_near(avoidance: Avoidance, position_m: np.ndarray, yaw_rad: float, point_m: tuple[float, float],
                    within_m: float = 1.0) -> tuple[float, float] | None:
    """The occupied bin of the map nearest `point_m`, at the body's height, placed in the scene frame by
    the vehicle's true position and yaw (the avoidance sees the map relative to the vehicle)."""
    m = avoidance.map
    p_min = avoidance.settings.p_min
    layers = np.abs(m.layer_z - m.pose[2]) <= BAND_M
    occupied = (m.prob[:, :, layers] > p_min).any(axis=2)  # (n_rho, n_psi)
    i, j = np.nonzero(occupied)
    if i.size == 0:
        return None
    gx = m.ring_rho[i] * m.sector_cos[j] - m.pose[0]
    gy = m.ring_rho[i] * m.sector_sin[j] - m.pose[1]
    hx, hy = m.pose[3] * gx + m.pose[4] * gy, -m.pose[4] * gx + m.pose[3] * gy
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    wx = position_m[0] + c * hx + s * hy  # H's y is to the right, the scene's to the left
    wy = position_m[1] + s * hx - c * hy
    d = np.hypot(wx - point_m[0], wy - point_m[1])
    k = int(np.argmin(d))
    return (float(wx[k]), float(wy[k])) if d[k] <= within_m else None


def trace_memory(scene: Scene, seed: int, point_m: tuple[float, float], from_s: float, to_s: float,
                 every_s: float = 0.25, realism: Realism = DEFAULT_REALISM, config: Config | None = None,
                 on_sample: Callable[[MemorySample], None] | None = None) -> tuple[list[MemorySample], FlightResult]:
    """Fly `scene` with `seed` and sample the memory of `point_m` (scene frame, x, y) over [from_s, to_s]."""
    samples: list[MemorySample] = []
    # The map and its odometry are where the vehicle was when a frame was taken, before the motion that
    # followed it (on_frame runs after it): where the previous call left it.
    held_p, held_yaw = np.array(scene.start.position_m, dtype=float), scene.start.yaw_rad
    start_p: np.ndarray | None = None
    start_yaw = 0.0
    last = -math.inf

    def on_frame(t: float, vehicle: Vehicle, avoidance: Avoidance) -> None:
        nonlocal held_p, held_yaw, start_p, start_yaw, last
        p, yaw = held_p, held_yaw
        held_p, held_yaw = scene_from_ned(np.array(vehicle.p)), -vehicle.yaw
        odometry = avoidance.map.odometry
        if start_p is None:
            start_p, start_yaw = p.copy(), yaw - float(odometry[2])
        if not from_s <= t <= to_s or t - last < every_s - 1e-9:
            return
        last = t
        c, s = math.cos(start_yaw), math.sin(start_yaw)
        estimated = (c * odometry[0] + s * odometry[1], s * odometry[0] - c * odometry[1])  # odometry y right
        moved = p[:2] - start_p[:2]
        dx, dy = point_m[0] - p[0], point_m[1] - p[1]
        bearing = wrap(math.atan2(dy, dx) - yaw)
        sample = MemorySample(t, (float(p[0]), float(p[1])), yaw, math.hypot(dx, dy), bearing,
                              remembered_near(avoidance, p, yaw, point_m),
                              (float(moved[0] - estimated[0]), float(moved[1] - estimated[1])), avoidance.look.kind)
        samples.append(sample)
        if on_sample is not None:
            on_sample(sample)

    result = fly_scene(scene, seed, realism=realism, config=config, on_frame=on_frame)
    return samples, result


def format_sample(sample: MemorySample, point_m: tuple[float, float]) -> str:
    offset = sample.memory_offset_m(point_m)
    if sample.remembered_m is None or offset is None:
        memory = "no occupied bin within 1 m"
    else:
        ox, oy = offset
        rx, ry = sample.remembered_m
        memory = f"remembered at ({rx:.2f}, {ry:.2f}), off ({ox:+.2f}, {oy:+.2f})"
    ex, ey = sample.estimate_error_m
    return (f"t={sample.t_s:6.2f} s  at ({sample.position_m[0]:.2f}, {sample.position_m[1]:.2f}) "
            f"yaw {math.degrees(sample.yaw_rad):6.1f}  point {sample.distance_m:.2f} m at "
            f"{math.degrees(sample.bearing_rad):+6.1f} deg  {memory}  estimate error ({ex:+.2f}, {ey:+.2f}) m"
            f"{'  look ' + sample.look if sample.look else ''}")
