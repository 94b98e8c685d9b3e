"""A pinhole depth renderer of worlds made of boxes and a floor, for tests and benchmarks.

The world is NED (x north, y east, z down); boxes are axis-aligned, given by their min and max
corners; the floor is the plane z = floor_z. Depth is the camera-frame z of the nearest hit, in
millimetres (uint16), 0 where nothing is hit within the sensor's range; optional noise grows with
the square of the distance (structured light), and a fraction of pixels can be dropped to 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from filters.frames import rot_z
from occupancy.geometry import DepthCamera


@dataclass(frozen=True, slots=True)
class Box:
    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]


@dataclass(frozen=True)
class World:
    boxes: tuple[Box, ...] = ()
    floor_z_m: float | None = 0.0
    """Height of the floor plane (NED z), or None for none."""


@dataclass
class DepthRenderer:
    camera: DepthCamera
    world: World
    noise_m_per_m2: float = 0.0
    """1-sigma depth noise at 1 m (scales with d^2)."""
    invalid_fraction: float = 0.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._rays = self.camera.rays_c().reshape(-1, 3).astype(np.float64)

    def render(self, position_ned_m: np.ndarray, yaw_rad: float, roll_rad: float = 0.0, pitch_rad: float = 0.0) -> np.ndarray:
        """Depth image (uint16 mm) seen from the vehicle at `position_ned_m` with the given attitude."""
        c = self.camera
        R_h_c, p_h_c = c.pose_h(roll_rad, pitch_rad)
        R_w_h = rot_z(yaw_rad)
        origin = np.asarray(position_ned_m, dtype=float) + R_w_h @ p_h_c
        directions = self._rays @ (R_w_h @ R_h_c).T  # per pixel: world direction of the unit-depth ray
        t = np.full(len(directions), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for box in self.world.boxes:
                lo = (np.asarray(box.min_ned_m) - origin) / directions
                hi = (np.asarray(box.max_ned_m) - origin) / directions
                near = np.nanmax(np.minimum(lo, hi), axis=1)
                far = np.nanmin(np.maximum(lo, hi), axis=1)
                hit = (far >= np.maximum(near, 0.0)) & (near > 0.0)
                t = np.where(hit & (near < t), near, t)
            if self.world.floor_z_m is not None:
                floor_t = (self.world.floor_z_m - origin[2]) / directions[:, 2]
                t = np.where((floor_t > 0.0) & (floor_t < t), floor_t, t)
        depth = t  # the ray has unit camera z, so t is the camera-frame depth
        if self.noise_m_per_m2:
            depth = depth + self._rng.normal(0.0, 1.0, len(depth)) * self.noise_m_per_m2 * np.where(np.isfinite(depth), depth, 0) ** 2
        valid = np.isfinite(depth) & (depth >= c.range_min_m) & (depth <= c.range_max_m)
        if self.invalid_fraction:
            valid &= self._rng.random(len(depth)) >= self.invalid_fraction
        out = np.where(valid, np.round(np.where(valid, depth, 0.0) * 1000.0), 0.0)
        return out.astype(np.uint16).reshape(c.height, c.width)


def wall_ahead(distance_m: float, height_range_m: tuple[float, float] = (-3.0, 0.0), width_m: float = 10.0,
               yaw_rad: float = 0.0, thickness_m: float = 0.2) -> Box:
    """An axis-aligned wall `distance_m` ahead of the origin along X (yaw only 0 supported for boxes)."""
    if yaw_rad:
        raise ValueError("boxes are axis-aligned: build rotated walls from several boxes")
    return Box((distance_m, -width_m / 2, height_range_m[0]), (distance_m + thickness_m, width_m / 2, height_range_m[1]))


def staircase_wall(start_ned_m: tuple[float, float], angle_rad: float, length_m: float, step_m: float = 0.1,
                   z_range_m: tuple[float, float] = (-3.0, 0.0)) -> tuple[Box, ...]:
    """A wall at an angle, approximated by axis-aligned boxes of side `step_m` along a line."""
    count = max(1, math.ceil(length_m / step_m))
    boxes = []
    for i in range(count):
        x = start_ned_m[0] + math.cos(angle_rad) * i * step_m
        y = start_ned_m[1] + math.sin(angle_rad) * i * step_m
        boxes.append(Box((x, y, z_range_m[0]), (x + step_m, y + step_m, z_range_m[1])))
    return tuple(boxes)
