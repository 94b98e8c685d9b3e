"""A pinhole depth renderer of worlds made of boxes and a floor, for tests, benchmarks and the simulator.

The world is NED (x north, y east, z down). A box is given by its min and max corners and may be
turned about the vertical (NED z) axis through its centre by `yaw_rad`; the floor is the plane
z = floor_z. Depth is the camera-frame z of the nearest hit, in millimetres (uint16), 0 where
nothing is hit within the sensor's range; optional noise grows with the square of the distance
(structured light), and a fraction of pixels can be dropped to 0.

Two implementations of the ray casting: `ray_depth_reference` in plain NumPy (one box at a time
over every pixel) and the numba kernels of sim/_render_kernels.py (the default: one row of pixels
at a time, each box only over the pixels its projection can cover). Both read the same per-pixel
ray directions and reciprocals computed here, so for axis-aligned boxes their frames are
bit-identical; for rotated boxes they agree to about 1 ulp of the depth (at most 1 mm after
rounding, in practice equal). Noise and dropped pixels are drawn from the renderer's one generator
in the same order as always, so seeded flights reproduce, and applied in NumPy (reference) or by
two small kernels (default) that do the same arithmetic.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from filters.frames import rot_z
from occupancy.geometry import DepthCamera
from sim import _render_kernels as rk

_NEAR_M = 1e-3
"""The plane z_c = _NEAR_M the pixel cull clips boxes against (see rk.pixel_bounds)."""


@dataclass(frozen=True, slots=True)
class Box:
    """A box in NED; axis-aligned unless `yaw_rad` turns it about the vertical through its centre."""

    min_ned_m: tuple[float, float, float]
    """The min corner of the box before it is turned (with yaw_rad = 0, simply its min corner)."""
    max_ned_m: tuple[float, float, float]
    """The max corner before it is turned."""
    yaw_rad: float = 0.0
    """Turn about NED z through the centre, positive from north towards east (as rot_z): a point p
    of the unturned box is at centre + R_z(yaw_rad) (p - centre). 0 keeps the exact axis-aligned
    path (bit-identical kernel and reference)."""

    def __post_init__(self) -> None:
        values = (*self.min_ned_m, *self.max_ned_m, self.yaw_rad)
        if len(self.min_ned_m) != 3 or len(self.max_ned_m) != 3 or not all(math.isfinite(x) for x in values):
            raise ValueError(f"a box needs finite 3-D corners and yaw, got {self}")
        if any(lo > hi for lo, hi in zip(self.min_ned_m, self.max_ned_m, strict=True)):
            raise ValueError(f"a box's min corner must not exceed its max corner on any axis, got {self}")

    @property
    def centre_ned_m(self) -> np.ndarray:
        return (np.asarray(self.min_ned_m, dtype=float) + np.asarray(self.max_ned_m, dtype=float)) / 2.0

    @property
    def half_extents_m(self) -> np.ndarray:
        """Half the box's size along its own axes (x and y turned by yaw_rad, z vertical)."""
        return (np.asarray(self.max_ned_m, dtype=float) - np.asarray(self.min_ned_m, dtype=float)) / 2.0

    def corners_ned_m(self) -> np.ndarray:
        """(8, 3) corners in NED; corner i is on the box's +x side if bit 0 of i is set, +y bit 1, +z bit 2."""
        signs = np.array([[1.0 if i & bit else -1.0 for bit in (1, 2, 4)] for i in range(8)])
        if self.yaw_rad == 0.0:
            return np.where(signs > 0, np.asarray(self.max_ned_m, dtype=float), np.asarray(self.min_ned_m, dtype=float))
        return self.centre_ned_m + (signs * self.half_extents_m) @ rot_z(self.yaw_rad).T

    def horizontal_distance_m(self, x_ned_m: float, y_ned_m: float) -> float:
        """Distance in the horizontal plane from (x, y) to the box's footprint (0 inside); exact when turned."""
        centre, half = self.centre_ned_m, self.half_extents_m
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        dx, dy = x_ned_m - centre[0], y_ned_m - centre[1]
        bx, by = c * dx + s * dy, c * dy - s * dx
        return math.hypot(max(abs(bx) - half[0], 0.0), max(abs(by) - half[1], 0.0))


@dataclass(frozen=True)
class World:
    boxes: tuple[Box, ...] = ()
    floor_z_m: float | None = 0.0
    """Height of the floor plane (NED z), or None for none."""


def ray_depth_reference(origin_ned_m: np.ndarray, directions: np.ndarray, world: World) -> np.ndarray:
    """The plain-NumPy ray caster the kernels are tested against: (n,) depth of the nearest hit, inf for none.

    `directions` (3, n) are the world directions of rays at unit camera depth, so the ray parameter
    is the camera depth. Slab method per box: the ray is inside the box for t in [near, far], near
    the largest entry over the axes and far the smallest exit; a hit needs far >= near > 0 (a camera
    inside a box does not see it). An axis whose interval is NaN (the ray parallel to its faces from
    a point on one of their planes) is ignored. Every division is a multiplication by the ray's
    reciprocal, the same numbers the kernel multiplies by, which keeps the two bit-identical.
    """
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: no usable axis, no hit
        inv = 1.0 / directions.T  # (n, 3), so that a box's (3,) corner broadcasts over the pixels
        t = np.full(directions.shape[1], np.inf)
        for box in world.boxes:
            if box.yaw_rad == 0.0:
                lo = (np.asarray(box.min_ned_m) - origin_ned_m) * inv
                hi = (np.asarray(box.max_ned_m) - origin_ned_m) * inv
            else:
                c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
                half = box.half_extents_m
                r = origin_ned_m - box.centre_ned_m
                origin_b = np.array([c * r[0] + s * r[1], c * r[1] - s * r[0], r[2]])
                dx, dy = directions[0], directions[1]
                inv_b = np.stack([1.0 / (c * dx + s * dy), 1.0 / (c * dy - s * dx), inv[:, 2]], axis=1)
                lo = (-half - origin_b) * inv_b
                hi = (half - origin_b) * inv_b
            near = np.nanmax(np.minimum(lo, hi), axis=1)
            far = np.nanmin(np.maximum(lo, hi), axis=1)
            hit = (far >= np.maximum(near, 0.0)) & (near > 0.0)
            t = np.where(hit & (near < t), near, t)
        if world.floor_z_m is not None:
            floor_t = (world.floor_z_m - origin_ned_m[2]) * inv[:, 2]
            t = np.where((floor_t > 0.0) & (floor_t < t), floor_t, t)
    return t


@dataclass
class DepthRenderer:
    """Renders depth frames of `world` through `camera`; `render` runs the kernels, `render_reference` NumPy.

    Holds scratch buffers and the noise generator: one renderer per thread.
    """

    camera: DepthCamera
    world: World
    noise_m_per_m2: float = 0.0
    """1-sigma depth noise at 1 m (scales with d^2)."""
    invalid_fraction: float = 0.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _rays: np.ndarray = field(init=False, repr=False)
    _ray_x_u: np.ndarray = field(init=False, repr=False)
    _ray_y_v: np.ndarray = field(init=False, repr=False)
    _directions: np.ndarray = field(init=False, repr=False)
    _aligned: np.ndarray = field(init=False, repr=False)
    _rotated: np.ndarray = field(init=False, repr=False)
    _corners: np.ndarray = field(init=False, repr=False)
    _frames: np.ndarray = field(init=False, repr=False)
    _bounds: np.ndarray = field(init=False, repr=False)
    _inv: np.ndarray = field(init=False, repr=False)
    _depth_m: np.ndarray = field(init=False, repr=False)
    _guard_m: float = field(init=False, repr=False)
    _no_draws: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        c = self.camera
        if c.width <= 0 or c.height <= 0 or not 0.0 <= c.range_min_m <= c.range_max_m <= 65.535:
            raise ValueError(f"camera needs a positive size and 0 <= range_min_m <= range_max_m <= 65.535 "
                             f"(uint16 mm), got {c}")
        if not (self.noise_m_per_m2 >= 0.0 and 0.0 <= self.invalid_fraction <= 1.0):
            raise ValueError("noise_m_per_m2 must be >= 0 and invalid_fraction in [0, 1]")
        self._rng = np.random.default_rng(self.seed)
        rays = c.rays_c().astype(np.float64)
        self._rays = rays.reshape(-1, 3)
        # A pinhole's ray x depends on the column only and y on the row only (z = 1), so the
        # directions take one broadcast addition per axis (_pose). A ray model with distortion
        # would break that: refuse it here rather than render it wrong.
        if not (np.all(rays[..., 2] == 1.0) and np.all(rays[..., 0] == rays[:1, :, 0])
                and np.all(rays[..., 1] == rays[:, :1, 1])):
            raise ValueError("the renderer needs pinhole rays: x by column, y by row, z = 1")
        self._ray_x_u = rays[0, :, 0].copy()
        self._ray_y_v = rays[:, 0, 1].copy()
        self._directions = np.empty((3, len(self._rays)))
        aligned = [b for b in self.world.boxes if b.yaw_rad == 0.0]
        rotated = [b for b in self.world.boxes if b.yaw_rad != 0.0]
        self._aligned = np.array([(*b.min_ned_m, *b.max_ned_m) for b in aligned], dtype=np.float64).reshape(-1, 6)
        self._rotated = np.array([(*b.centre_ned_m, *b.half_extents_m, math.cos(b.yaw_rad), math.sin(b.yaw_rad))
                                  for b in rotated], dtype=np.float64).reshape(-1, 8)
        ordered = aligned + rotated  # the kernels index boxes aligned first
        self._corners = np.array([b.corners_ned_m() for b in ordered], dtype=np.float64).reshape(-1, 8, 3)
        self._frames = np.array([(*b.centre_ned_m, *b.half_extents_m, math.cos(b.yaw_rad), math.sin(b.yaw_rad))
                                 for b in ordered], dtype=np.float64).reshape(-1, 8)
        self._bounds = np.zeros((len(ordered), rk.BOUNDS_SIZE), dtype=np.int64)
        self._inv = np.empty((3, len(self._rays)))
        self._depth_m = np.empty(len(self._rays))
        self._no_draws = np.empty(0)
        self._guard_m = 2.0 * _NEAR_M * float(np.linalg.norm(self._rays, axis=1).max())

    def _pose(self, position_ned_m: np.ndarray, yaw_rad: float, roll_rad: float,
              pitch_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin, R_w_c, directions): the camera's position, its rotation into NED and its pixels' rays.

        directions (3, n_pixels), a scratch buffer overwritten by the next call, is R_w_c applied
        to each pixel's unit-depth ray, by broadcasting (row term + column term) rather than a BLAS
        matmul: the same numbers for both paths, a third of the work, and no BLAS worker threads,
        which were seen to stall a (76800, 3) @ (3, 3) product for 20 ms on the busy 2-core machine.
        """
        attitude = (yaw_rad, roll_rad, pitch_rad)
        origin = np.asarray(position_ned_m, dtype=float).reshape(-1)
        if origin.shape != (3,) or not (np.all(np.isfinite(origin)) and all(math.isfinite(a) for a in attitude)):
            raise ValueError(f"need a finite 3-D position and attitude, got {position_ned_m!r}, {attitude!r}")
        R_h_c, p_h_c = self.camera.pose_h(roll_rad, pitch_rad)
        R_w_h = rot_z(yaw_rad)
        origin = origin + R_w_h @ p_h_c
        R_w_c = R_w_h @ R_h_c
        d, c = self._directions, self.camera
        for k in range(3):
            np.add((self._ray_y_v * R_w_c[k, 1] + R_w_c[k, 2])[:, None], self._ray_x_u * R_w_c[k, 0],
                   out=d[k].reshape(c.height, c.width))
        return origin, R_w_c, d

    def render(self, position_ned_m: np.ndarray, yaw_rad: float, roll_rad: float = 0.0,
               pitch_rad: float = 0.0) -> np.ndarray:
        """Depth image (uint16 mm) seen from the vehicle at `position_ned_m` with the given attitude (kernels)."""
        c = self.camera
        origin, R_w_c, directions = self._pose(position_ned_m, yaw_rad, roll_rad, pitch_rad)
        with np.errstate(divide="ignore"):
            np.divide(1.0, directions, out=self._inv)
        if len(self._bounds):
            rk.pixel_bounds(self._corners, self._frames, origin, np.ascontiguousarray(R_w_c.T), float(c.fx),
                            float(c.fy), float(c.cx), float(c.cy), int(c.width), int(c.height), _NEAR_M,
                            self._guard_m, self._bounds)
        floor = self.world.floor_z_m
        rk.ray_depth(origin, directions, self._inv, self._aligned, self._rotated, self._bounds, floor is not None,
                     0.0 if floor is None else float(floor), int(c.width), self._depth_m)
        # the draws of _finish, in its order, so that a seed gives the same frames on either path
        noise, uniform = self._no_draws, self._no_draws
        if self.noise_m_per_m2:
            noise = self._rng.normal(0.0, 1.0, len(self._depth_m))
            rk.scale_noise(self._depth_m, noise, float(self.noise_m_per_m2))
        if self.invalid_fraction:
            uniform = self._rng.random(len(self._depth_m))
        out = np.empty(len(self._depth_m), dtype=np.uint16)
        rk.finish_mm(self._depth_m, noise, uniform, float(self.invalid_fraction), float(c.range_min_m),
                     float(c.range_max_m), out)
        return out.reshape(c.height, c.width)

    def render_reference(self, position_ned_m: np.ndarray, yaw_rad: float, roll_rad: float = 0.0,
                         pitch_rad: float = 0.0) -> np.ndarray:
        """`render` in plain NumPy (ray_depth_reference): the kernels' reference, 50-150x slower."""
        origin, _, directions = self._pose(position_ned_m, yaw_rad, roll_rad, pitch_rad)
        return self._finish(ray_depth_reference(origin, directions, self.world))

    def _finish(self, depth: np.ndarray) -> np.ndarray:
        """The reference's noise, range gate, dropped pixels and rounding to mm (rk.scale_noise and
        rk.finish_mm do the same on the kernel path, with the same draws in the same order)."""
        c = self.camera
        if self.noise_m_per_m2:
            depth = depth + (self._rng.normal(0.0, 1.0, len(depth)) * self.noise_m_per_m2
                             * np.where(np.isfinite(depth), depth, 0) ** 2)
        valid = np.isfinite(depth) & (depth >= c.range_min_m) & (depth <= c.range_max_m)
        if self.invalid_fraction:
            valid &= self._rng.random(len(depth)) >= self.invalid_fraction
        out = np.where(valid, np.round(np.where(valid, depth, 0.0) * 1000.0), 0.0)
        return out.astype(np.uint16).reshape(c.height, c.width)


def warm_up() -> None:
    """Compile (or load from the cache) every renderer kernel, so that the first frame is not slow."""
    world = World((Box((2.0, -1.0, -2.0), (2.5, 1.0, 0.0)), Box((3.0, -1.0, -2.0), (3.5, 1.0, 0.0), yaw_rad=0.5)))
    camera = DepthCamera(width=8, height=6, cx=3.5, cy=2.5)
    for noise_m_per_m2, invalid_fraction in ((0.0, 0.0), (0.002, 0.01)):
        DepthRenderer(camera, world, noise_m_per_m2, invalid_fraction).render(np.array([0.0, 0.0, -1.0]), 0.0)


def wall_ahead(distance_m: float, height_range_m: tuple[float, float] = (-3.0, 0.0), width_m: float = 10.0,
               yaw_rad: float = 0.0, thickness_m: float = 0.2) -> Box:
    """A wall whose near face is `distance_m` ahead of the origin in the direction `yaw_rad` (0: north).

    With yaw_rad = 0 it is the axis-aligned box it always was; otherwise the same wall turned about
    the vertical through the origin (one rotated box, facing the origin).
    """
    if yaw_rad == 0.0:
        return Box((distance_m, -width_m / 2, height_range_m[0]),
                   (distance_m + thickness_m, width_m / 2, height_range_m[1]))
    r = distance_m + thickness_m / 2
    cx, cy = r * math.cos(yaw_rad), r * math.sin(yaw_rad)
    half = (thickness_m / 2, width_m / 2)
    return Box((cx - half[0], cy - half[1], height_range_m[0]), (cx + half[0], cy + half[1], height_range_m[1]),
               yaw_rad=yaw_rad)


def rotated_wall(start_ned_m: tuple[float, float], angle_rad: float, length_m: float, thickness_m: float = 0.2,
                 z_range_m: tuple[float, float] = (-3.0, 0.0)) -> Box:
    """A straight wall at an angle as ONE rotated box: exact faces instead of staircase_wall's steps.

    Its mid-plane starts at `start_ned_m` (x, y) and runs `length_m` in the direction `angle_rad`
    (from north towards east); it is `thickness_m` thick across that line and spans `z_range_m`.
    """
    if not (length_m > 0.0 and thickness_m > 0.0):
        raise ValueError("a wall needs a positive length and thickness")
    cx = start_ned_m[0] + math.cos(angle_rad) * length_m / 2
    cy = start_ned_m[1] + math.sin(angle_rad) * length_m / 2
    hx, hy = length_m / 2, thickness_m / 2
    return Box((cx - hx, cy - hy, z_range_m[0]), (cx + hx, cy + hy, z_range_m[1]), yaw_rad=angle_rad)


def staircase_wall(start_ned_m: tuple[float, float], angle_rad: float, length_m: float, step_m: float = 0.1,
                   z_range_m: tuple[float, float] = (-3.0, 0.0)) -> tuple[Box, ...]:
    """A wall at an angle, approximated by axis-aligned boxes of side `step_m` along a line.

    Kept for the scenes built with it; rotated_wall builds the exact wall from one box.
    """
    count = max(1, math.ceil(length_m / step_m))
    boxes = []
    for i in range(count):
        x = start_ned_m[0] + math.cos(angle_rad) * i * step_m
        y = start_ned_m[1] + math.sin(angle_rad) * i * step_m
        boxes.append(Box((x, y, z_range_m[0]), (x + step_m, y + step_m, z_range_m[1])))
    return tuple(boxes)
