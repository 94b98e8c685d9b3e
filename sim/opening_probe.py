"""How wide the map remembers a door: the bins' own error at an opening, with the drift and the rules taken out.

A door 1.1 m wide leaves the body 0.2 m on each side, and the avoidance reads it through the map's
columns, each inflated by its bin's half-diagonal (the obstacle is somewhere in the bin). How much of
that play the representation itself eats decides whether the door is judged passable at all, before
any drift: under `--realism drift-free` the suite's 1.1 m head-on door was passed in only 50 of 100
flights with 60 sectors (docs/occupancy.md, What remains, "Door widths"). This probe flies the map
alone (no avoidance, no operator, a perfect velocity, the default depth noise and invalid pixels, but
neither the harness's edge dropouts nor its tilt) straight at a door,
over several wall positions (the grid re-centres every `recentre_m`, so where the re-centrings fall
against the wall matters) and lateral offsets, and reports at a few distances before the wall how far
inside the true edge the remembered one lies: per side, the nearest occupied column at the body's
height within 0.25 m of the wall's plane, its lateral distance less its half-diagonal, against the
true edge. Positive is inside the opening (conservative), negative outside (the map would let the body
nearer than it is).

    python -m sim.scenarios opening --width 1.1 [--config FILE.toml]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from companiond.config import Config
from companiond.perception import build_avoidance
from sim.flight import Realism, depth_renderer
from sim.scene import Obstacle, ned_from_scene, world_epochs

WALL_THICKNESS_M = 0.15
WALL_LENGTH_M = 5.5
HEIGHT_M = 1.0
SPEED_MPS = 0.5
RATE_HZ = 30.0
NEAR_PLANE_M = 0.25
"""Columns this close to the wall's plane (along the approach) count as the door's edges."""
DEFAULT_DISTANCES_M = (1.2, 0.8, 0.5, 0.2, 0.0)
"""Distances of the body's centre before the wall's near face at which the memory is read."""
DEFAULT_WALLS_M = tuple(round(2.8 + 0.05 * k, 2) for k in range(13))
DEFAULT_OFFSETS_M = (-0.05, 0.0, 0.05)


@dataclass(frozen=True, slots=True)
class OpeningReading:
    distance_m: float
    """The body's centre this far before the wall's near face."""
    inside_left_m: float
    """How far inside the true left edge the remembered one lies (NaN: none remembered there)."""
    inside_right_m: float


def door_obstacles(width_m: float, wall_x_m: float) -> tuple[Obstacle, ...]:
    """A wall across the x axis at wall_x_m (its centre plane) with a door of width_m centred on y = 0,
    2 m high under a lintel, in the scene frame."""
    half, side = 0.5 * width_m, 0.5 * WALL_LENGTH_M
    return (Obstacle(center_m=(wall_x_m, -(half + side), 1.3), size_m=(WALL_THICKNESS_M, WALL_LENGTH_M, 2.6)),
            Obstacle(center_m=(wall_x_m, half + side, 1.3), size_m=(WALL_THICKNESS_M, WALL_LENGTH_M, 2.6)),
            Obstacle(center_m=(wall_x_m, 0.0, 2.3), size_m=(WALL_THICKNESS_M, width_m, 0.6)))


def read_opening(width_m: float, wall_x_m: float, offset_m: float, seed: int, config: Config | None = None,
                 distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M) -> list[OpeningReading]:
    """Fly the map from x = 0 along y = offset_m toward the door at SPEED_MPS (the map told the true
    velocity) and read the remembered edges at each of `distances_m` (decreasing)."""
    if not all(a > b for a, b in pairwise(distances_m)):
        raise ValueError(f"distances must decrease: {distances_m}")
    config = config if config is not None else Config()
    avoidance = build_avoidance(config)
    obstacle_map = avoidance.map
    world = world_epochs(door_obstacles(width_m, wall_x_m))[0][1]
    renderer = depth_renderer(config.camera.to_camera(), Realism(), world, seed)
    near_face = wall_x_m - 0.5 * WALL_THICKNESS_M
    dt, x, half = 1.0 / RATE_HZ, 0.0, 0.5 * width_m
    pending, readings = list(distances_m), []
    while pending:
        depth = renderer.render(ned_from_scene((x, offset_m, HEIGHT_M)), 0.0, 0.0, 0.0)
        if x > 0.0:
            obstacle_map.predict((SPEED_MPS, 0.0, 0.0), 0.0, dt)
        obstacle_map.update(depth, 0.0, 0.0, HEIGHT_M)
        if x >= near_face - pending[0]:
            # The avoidance's own columns at the body's height: what it keeps the body from.
            count = avoidance._summarise(np.zeros(1), HEIGHT_M)
            ahead, right, radius = avoidance._occupied_here(count)
            left = -right  # H is y-right; the scene's y is left
            at_wall = np.abs(ahead - (wall_x_m - x)) < NEAR_PLANE_M
            on_left, on_right = at_wall & (left > 0.0), at_wall & (left < 0.0)
            left_edge = float(np.min(left[on_left] - radius[on_left])) if on_left.any() else math.nan
            right_edge = float(np.max(left[on_right] + radius[on_right])) if on_right.any() else math.nan
            readings.append(OpeningReading(pending.pop(0), (half - offset_m) - left_edge,
                                           right_edge - (-half - offset_m)))
        x += SPEED_MPS * dt
    return readings


def survey(width_m: float, config: Config | None = None, walls_m: tuple[float, ...] = DEFAULT_WALLS_M,
           offsets_m: tuple[float, ...] = DEFAULT_OFFSETS_M,
           distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M) -> np.ndarray:
    """Readings over every wall position and offset: (flights, distances, 2 sides) of the inside error, m."""
    rows = [read_opening(width_m, wall, offset, 100 + k, config, distances_m)
            for k, wall in enumerate(walls_m) for offset in offsets_m]
    return np.array([[[r.inside_left_m, r.inside_right_m] for r in row] for row in rows])


def format_survey(width_m: float, inside: np.ndarray, distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M) -> str:
    lines = [f"door {width_m:.2f} m, {inside.shape[0]} straight drift-free approaches: remembered edge inside "
             "the true one (column less its half-diagonal; + is into the opening), both sides"]
    for i, d in enumerate(distances_m):
        v = inside[:, i, :]
        lines.append(f"  {d:4.2f} m before the wall: mean {np.nanmean(v):+.3f}  min {np.nanmin(v):+.3f}  "
                     f"max {np.nanmax(v):+.3f} m; opening read {width_m - np.nanmean(v.sum(axis=1)):.2f} m")
    return "\n".join(lines)
