"""Registration of the map against what the camera sees: the velocity estimate's drift, taken out.

The map moves with the estimated velocity, and the estimate's correlated error (a few cm/s, for
seconds) carries the memory of what the camera no longer sees against the world: 0.1-0.4 m in 5-10 s,
the cause of every contact the scenario suite has found beyond its seeds (docs/occupancy.md). What
the camera sees now and saw a moment ago are the same walls: registering each depth frame onto a
keyframe (point to plane, over the vertical surfaces, a horizontal shift) measures that drift, and
moving the vehicle's pose in the grid by it moves every remembered obstacle back with the world.

Against a keyframe, not the previous frame: the keyframe is fixed, so the shift's error does not
accumulate frame by frame; it is replaced only when the view has moved on (too few of its surfaces
still in view) or shows many more surfaces' ends, and then by the current, corrected frame. Planes
pair point to plane; the ends of vertical surfaces (a wall's end) point to point, which fixes the
shift along a wall that its plane cannot. Only directions the surfaces fix are corrected (a flat wall
says nothing about motion along it), each frame's correction is bounded, and a frame that sees no
surface (closer than the minimum range, open space) keeps the keyframe for when the camera sees it
again. What nothing in view fixes drifts as before: docs/occupancy.md, "Registration".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from occupancy import _register_kernels as rk
from occupancy.geometry import DepthCamera


@dataclass(frozen=True, slots=True)
class RegistrationSettings:
    enabled: bool = True
    range_max_m: float = 3.0
    """Points beyond this are not registered (the depth's noise grows with the square of the range)."""
    stride_px: int = 2
    """Every stride-th pooled pixel of the current frame, in both directions, is paired."""
    gates_m: tuple[float, ...] = (0.12, 0.06, 0.04)
    """Pairs further apart than this are not the same surface; one iteration per gate."""
    min_information: float = 40.0
    """A direction is corrected only where at least this many pairs' normals (in sum n n^T) fix it ..."""
    min_ratio: float = 0.03
    """... and the weaker direction only where it has this fraction of the stronger's information."""
    max_step_m: float = 0.03
    """Largest correction per frame: the drift moves the map by millimetres per frame. (Applying only a
    fraction of each frame's shift, to smooth the pixel-wide jitter of the ends, cost the 1.0 m door
    contacts: session 12.)"""
    keep_fraction: float = 0.5
    """The keyframe is kept while this fraction of its own surface points is still in view (current points
    landing on them in its image, paired or not: a view drifted a little is still the same view) ..."""
    aligned_fraction: float = 0.25
    """... and while at least this fraction of those pair with it: drifted beyond the gates (after a blind
    spell longer than the gates allow), it would correct nothing for as long as it stayed in view."""
    baseline_px: int = 6
    """Normals from the neighbours this many pooled pixels away, each side."""
    edge_m: float = 0.2
    """A neighbour further than this is across a depth edge: no normal there."""
    edge_jump_m: float = 0.2
    """A surface ends (an edge point) where the pixels beyond it return nothing or lie this much farther."""
    edge_range_max_m: float = 2.5
    """Edge points only this near (a pooled pixel is 1.7 cm wide at 2.5 m)."""
    min_edges: int = 12
    """This many edge pairs fix the weaker direction (a wall's end: the shift along the wall)."""
    edge_search_px: int = 4
    """An edge point pairs with the keyframe's nearest edge of its side within this many pixels of its row."""
    opening_range_step_m: float = 0.5
    """An opening's two sides lie at horizontal ranges from the camera within this of each
    other: one wall's gap (0.28 m apart for a 1.1 m door seen 15 degrees off its axis), not a near
    pillar's side and the end of a wall far behind it."""
    opening_min_rows: int = 3
    """An opening is measured from at least this many image rows ..."""
    opening_cluster_m: float = 0.2
    """... whose centres lie within this of each other (the same opening)."""


@dataclass(frozen=True, slots=True)
class Registered:
    shift_m: tuple[float, float]
    """The correction applied to the vehicle's pose in the grid this frame (grid frame)."""
    pairs: int
    """Plane pairs of the last iteration (edge pairs are not counted here)."""
    overlap: int
    """Sampled points that landed on a keyframe point with a normal: how much of its view is in view."""
    new_keyframe: bool


def needs_keyframe(settings: RegistrationSettings, key_surface: int, key_edges: int, overlap: int, pairs: int,
                   edges: int) -> bool:
    """A new keyframe (key_surface 0: there is none yet) once the view has moved on, once the frame no
    longer pairs with the view it overlaps (drifted beyond the gates: kept, it would correct nothing for
    as long as it is in view), or once it shows much more of the surfaces' ends (a wall's end come into
    view fixes what the wall alone cannot). Shared with the benchmark's NumPy pipeline."""
    s = settings
    return (not key_surface or overlap < s.keep_fraction * key_surface or pairs < s.aligned_fraction * overlap
            or edges >= 2 * key_edges + s.min_edges)


MAX_OPENINGS = 8
"""At most this many openings are measured in one frame."""


class MeasuredOpening(NamedTuple):
    x_m: float
    y_m: float
    """Centre (grid frame)."""
    width_m: float
    axis_x: float
    axis_y: float
    """Unit vector along the wall across the opening (from its left side in the image to its right)."""


class Registration:
    """Registers pooled depth frames onto a keyframe; the map applies the shifts it returns."""

    def __init__(self, grid_camera: DepthCamera, settings: RegistrationSettings = RegistrationSettings()):
        if settings.stride_px < 1 or settings.baseline_px < 1 or not settings.gates_m:
            raise ValueError("registration needs stride_px >= 1, baseline_px >= 1 and at least one gate")
        self.settings = settings
        n = grid_camera.width * grid_camera.height
        self._current = np.zeros((7, n), dtype=np.float32)
        self._keyframe = np.zeros((7, n), dtype=np.float32)
        self._key_R_T = np.eye(3)
        self._key_t = np.zeros(3)
        self._key_surface = 0
        self._key_edges = 0
        self._gates = np.asarray(settings.gates_m, dtype=np.float64)
        self._reg = np.array([grid_camera.fx, grid_camera.fy, grid_camera.cx, grid_camera.cy, settings.stride_px,
                              settings.min_information, settings.min_ratio, settings.min_edges,
                              settings.edge_search_px], dtype=np.float64)
        assert len(self._reg) == rk.REGISTER_SIZE
        self._result = np.zeros(rk.RESULT_SIZE)
        self._latest = self._current
        """The frame last registered (its buffer: the keyframe once it became one): openings() reads it."""
        self._latest_camera = np.zeros(3)
        self._shape = (grid_camera.height, grid_camera.width)
        self._has_latest = False
        self._opening_rows = np.zeros((4 * grid_camera.height // settings.stride_px + 4, 5))
        """frame_openings' rows: up to four openings per image row searched (a door, gaps between pillars)."""
        self._openings_found = np.zeros((MAX_OPENINGS, 5))
        self.keyframes = 0
        self.corrected_m = 0.0
        """Sum of the corrections' lengths since the start (how much drift registration took out)."""

    def reset(self) -> None:
        self._key_surface = 0
        self._key_edges = 0

    def step(self, depth_mm: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray, R_gc: np.ndarray, t_g: np.ndarray,
             floor_z: float, ceiling_z: float, range_min_m: float, range_max_m: float) -> Registered:
        """Register one pooled frame (points by R_gc, t_g: the pose before correction); the shift to apply."""
        s = self.settings
        surf = np.array([range_min_m, min(range_max_m, s.range_max_m), min(floor_z, 1e30), max(ceiling_z, -1e30),
                         s.baseline_px, s.edge_m, s.edge_jump_m, s.edge_range_max_m])
        assert len(surf) == rk.SURFACE_SIZE
        rk.surface_points(depth_mm, ray_x, ray_y, R_gc, t_g, surf, self._current)
        # Ends are searched along image rows: only while the rows lie level enough in the world (a camera
        # mounted rolled would find a box's top edge there, whose points slide along it).
        level_rows = abs(float(R_gc[2][0])) < 0.5
        edges = int(rk.surface_edges(depth_mm, surf, self._current)) if level_rows else 0
        height, width = depth_mm.shape
        shift, pairs, overlap = (0.0, 0.0), 0, 0
        if self._key_surface:
            rk.register(self._current, self._keyframe, self._key_R_T, self._key_t, width, height, self._reg,
                        self._gates, self._result)
            tx, ty, pairs = float(self._result[0]), float(self._result[1]), int(self._result[2])
            overlap = int(self._result[7])
            length = math.hypot(tx, ty)
            if length > 0.0 and math.isfinite(length):
                scale = min(1.0, s.max_step_m / length)
                shift = (tx * scale, ty * scale)
                rk.shift_frame(self._current, shift[0], shift[1])
                self.corrected_m += length * scale
        new_keyframe = False
        self._latest, self._shape, self._has_latest = self._current, (height, width), level_rows
        self._latest_camera = np.asarray(t_g, dtype=np.float64) + (shift[0], shift[1], 0.0)
        if needs_keyframe(s, self._key_surface, self._key_edges, overlap, pairs, edges):
            rk.surface_normals(height, width, surf, self._current)
            surface = self._surface_points(width, height)
            if surface >= s.min_information:
                self._keyframe, self._current = self._current, self._keyframe
                self._latest = self._keyframe
                self._key_R_T = np.ascontiguousarray(np.asarray(R_gc, dtype=np.float64).T)
                self._key_t = np.asarray(t_g, dtype=np.float64) + (shift[0], shift[1], 0.0)
                self._key_surface = surface
                self._key_edges = edges
                self.keyframes += 1
                new_keyframe = True
        return Registered(shift, pairs, overlap, new_keyframe)

    def openings(self, z_lo: float, z_hi: float) -> list[MeasuredOpening]:
        """The openings the last registered frame shows between z_lo and z_hi (grid frame, H z-down),
        each measured along its image rows between the ends of the surfaces either side
        (rk.frame_openings: 1-2 cm at 2.5 m, where the map's bins blur a door's edges by a bin), the
        median over the rows of one opening. None where the rows did not lie level (no ends were
        searched) or before the first frame."""
        if not self._has_latest:
            return []
        s = self.settings
        height, width = self._shape
        cam = self._latest_camera
        n = rk.frame_openings(self._latest, height, width, s.stride_px, float(cam[0]), float(cam[1]), z_lo, z_hi,
                              s.opening_range_step_m, self._opening_rows)
        found = rk.cluster_openings(self._opening_rows, n, s.opening_cluster_m, s.opening_min_rows,
                                    self._openings_found)
        openings = []
        for x, y, width_m, ax, ay in self._openings_found[:found]:
            norm = math.hypot(ax, ay)
            if norm > 0.0:
                openings.append(MeasuredOpening(float(x), float(y), float(width_m), float(ax / norm),
                                                float(ay / norm)))
        return openings

    def _surface_points(self, width: int, height: int) -> int:
        """Sampled points of the current frame with a normal: what a keyframe made of it pairs with itself."""
        stride = self.settings.stride_px
        normals = self._current[3:5].reshape(2, height, width)[:, ::stride, ::stride]
        return int(np.count_nonzero((normals[0] != 0.0) | (normals[1] != 0.0)))

    def recentre(self, heading_rad: float, offset: np.ndarray) -> None:
        """The grid was resampled around the vehicle (offset, heading): re-express the keyframe in it."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        rk.transform_frame(self._keyframe, c, s, float(offset[0]), float(offset[1]), float(offset[2]))
        R_new_old = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        self._key_R_T = np.ascontiguousarray(self._key_R_T @ R_new_old.T)
        self._key_t = R_new_old @ (self._key_t - np.asarray(offset, dtype=np.float64))
