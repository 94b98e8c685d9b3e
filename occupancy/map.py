"""The obstacle state: a bin-occupancy filter over S, updated from depth frames and moved with the
estimated motion (paper section V-A). Checks shapes and dtypes once, then calls the kernels."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from occupancy import _kernels as k
from occupancy.geometry import DepthCamera, Region
from occupancy.openings import OpeningH, OpeningMemory, OpeningSettings
from occupancy.registration import Registration, RegistrationSettings


@dataclass(frozen=True, slots=True)
class BofSettings:
    p_detect: float = 0.9
    """P_D: a bin holding an obstacle produces enough hits."""
    p_false_alarm: float = 0.02
    """P_FA: an empty bin produces enough hits (noise, flying pixels)."""
    eps: float = 1e-6
    """Probabilities are kept in [eps, 1 - eps]."""
    prior: float = 1e-6
    """Bins entering S from outside; small, because (20) multiplies over every bin of S_R."""
    survival_per_s: float = 0.85
    """Fraction of an occupancy kept per second where the camera does not look (memory); not applied
    within the camera's blind range of the vehicle (see blind_margin_m)."""
    birth_per_s: float = 1e-7
    """Kept small enough that the equilibrium of empty bins, birth / (1 - survival), stays below eps."""
    hit_fraction: float = 0.03
    """Detection threshold: this fraction of the pixels a bin's face covers at its range ..."""
    min_hits: int = 4
    """... and never fewer than this."""
    grid_width_px: int = 160
    """Depth frames are min-pooled to this width first (conservative: the nearest depth is kept)."""
    block_px: int = 4
    """Side, in pooled pixels, of the image blocks whose nearest depth decides which bins are seen free."""
    min_valid_fraction: float = 0.5
    """A block with fewer valid pixels observes nothing (invalid pixels are not free space)."""
    free_margin_m: float = 0.1
    """A bin is free only if it lies this far in front of the nearest surface of its block."""
    floor_margin_m: float = 0.15
    """Points within this of the floor (from the estimated ground distance) are not obstacles."""
    ceiling_height_m: float | None = None
    """If set, points this far above the floor (minus the margin) are not obstacles either."""
    min_spread_m: float = 0.005
    """Below this accumulated displacement uncertainty, re-centring skips the spreading stencil."""
    blind_margin_m: float = 0.2
    """Bins closer to the vehicle than the camera's minimum range plus its offset plus this never decay."""
    recentre_m: float = 0.3
    """The grid stays put in the world while the vehicle moves in it (exact, no resampling); once the
    vehicle is this far from the grid's centre, horizontally or vertically, the grid is resampled
    around it. Resampling every frame would smear the memory."""
    recentre_nearest: bool = True
    """Re-centre by nearest bin (moves each value by at most half a bin, never invents intermediate
    values) rather than trilinear interpolation (whose tails, next to a wall the vehicle stopped at,
    land in the blind range where nothing clears them)."""
    known_erosion_mps: float = 0.06
    """Speed at which known free space is eroded from its edges where the camera does not renew it: at
    least the velocity estimate's largest bias, so the map's drift cannot carry the edge of what it
    calls seen free out into space never seen. 0 disables the erosion."""
    known_erosion_min_known: float = 0.3
    """Below this a bin counts as unknown for the erosion (the avoidance's known_min) ..."""
    known_erosion_p_occupied: float = 0.25
    """... unless its occupancy is above this (the avoidance's p_min): an obstacle is not unknown."""
    known_erosion_after_s: float = 3.0
    """Knowledge younger than this is not eroded: its drift is still inside the avoidance's margin."""
    known_survival_per_s: float = 0.9
    """Fraction of the knowledge of free space (`known`) kept per second where the camera does not
    renew it: free space not confirmed for long becomes unknown, never free (0.3 after 11 s)."""
    height_anchor_s: float = 1.0
    """Time constant with which the vehicle's height in the grid follows the floor (ground distance);
    0 integrates the vertical velocity alone."""
    floor_step_m: float = 0.15
    """A disagreement between the floor and the integrated height larger than this is a step of the floor."""
    no_return_free_m: float = 2.0
    """Pixels without a return (open space beyond the sensor's reach, or a surface it cannot see)
    count as knowledge of free space up to this depth, beyond the minimum range; the occupancy they
    change only as p_no_return_occupied says. 0 keeps such space unknown (then the vehicle cannot fly
    where nothing is in range)."""
    p_no_return_occupied: float = 0.3
    """P(a whole image block returns nothing | the bin its ray crosses is occupied), beyond the minimum
    range and within no_return_free_m, where a lower block of the same column returns (the view goes
    on past a visible floor into open space). Weak evidence of an empty bin: an occupancy carried
    into an opening from a coarse far bin (6 degrees are 0.3 m at 3 m) is cleared once the camera
    looks through the opening; 1 makes such rays knowledge only."""
    body_radius_m: float = 0.35
    """The vehicle's body (a vertical cylinder): the space it occupies is marked known free."""
    body_half_height_m: float = 0.15
    registration: RegistrationSettings = RegistrationSettings()
    """Registration of each frame onto a keyframe, taking the velocity estimate's drift out of the map
    (occupancy/registration.py)."""
    openings: OpeningSettings = OpeningSettings()
    """The doors and gaps the registered frames measure (occupancy/openings.py; none without registration)."""


@dataclass(frozen=True, slots=True)
class UpdateStats:
    detections: int
    free: int
    valid_pixels: int
    shift_m: tuple[float, float] = (0.0, 0.0)
    """The registration's correction of the vehicle's pose in the grid this frame."""


def pooled_camera(camera: DepthCamera, factor: int) -> DepthCamera:
    """The pinhole model of a factor x factor pooled image (pixel centres move with the cells)."""
    if factor == 1:
        return camera
    return replace(camera, width=camera.width // factor, height=camera.height // factor, fx=camera.fx / factor,
                   fy=camera.fy / factor, cx=(camera.cx + 0.5) / factor - 0.5, cy=(camera.cy + 0.5) / factor - 0.5)


class ObstacleMap:
    def __init__(self, region: Region = Region(), camera: DepthCamera = DepthCamera(),
                 settings: BofSettings = BofSettings()):
        self.region, self.camera, self.settings = region, camera, settings
        self._factor = max(1, camera.width // settings.grid_width_px)
        grid = pooled_camera(camera, self._factor)
        self.grid_camera = grid
        if camera.width % self._factor or camera.height % self._factor or grid.width % settings.block_px \
                or grid.height % settings.block_px:
            raise ValueError(f"image {camera.width}x{camera.height} does not divide into pooling {self._factor} "
                             f"and blocks of {settings.block_px}")
        self._pooled = np.empty((grid.height, grid.width), dtype=np.uint16)
        self.prob = np.full(region.shape, settings.prior, dtype=np.float32)
        self.known = np.zeros(region.shape, dtype=np.float32)
        """Knowledge of free space per bin: 1 = seen free just now (or swept by the body), decaying
        out of view toward 0 = unknown (never seen, seen occupied, or not confirmed for long)."""
        self._next = np.empty_like(self.prob)
        self.hits = np.zeros(region.shape, dtype=np.int16)  # pooled frames have at most 160 x 120 points
        self.observed = np.zeros(region.shape, dtype=np.int8)
        self._block_min = np.empty((grid.height // settings.block_px, grid.width // settings.block_px), np.float32)
        self._block_valid = np.empty(self._block_min.shape, dtype=np.int32)
        self._bin_of_pixel = np.empty(grid.height * grid.width, dtype=np.int32)
        self._scratch = np.empty((3, grid.height * grid.width), dtype=np.float32)
        rays = grid.rays_c()
        self._ray_x = np.ascontiguousarray(rays[..., 0]).reshape(-1)
        self._ray_y = np.ascontiguousarray(rays[..., 1]).reshape(-1)
        self._geo = np.array([region.rho_max_m, region.d_rho_m, region.n_rho, region.n_psi, region.d_psi_rad,
                              region.z_min_m, region.d_z_m, region.n_z], dtype=np.float64)
        self.ring_rho = region.rho_centres()
        psi = region.psi_centres()
        self.sector_cos, self.sector_sin = np.cos(psi), np.sin(psi)
        self.layer_z = region.z_centres()
        expected_px = region.d_psi_rad * grid.fx * region.d_z_m * grid.fy / self.ring_rho
        self._ring_threshold = np.maximum(settings.min_hits, settings.hit_fraction * expected_px)
        self._upd = np.array([settings.p_detect, settings.p_false_alarm, settings.eps, settings.min_valid_fraction,
                              settings.free_margin_m, settings.no_return_free_m, settings.p_no_return_occupied],
                             dtype=np.float64)
        assert len(self._upd) == k.UPD_SIZE
        self.pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        self._blind_rho = camera.range_min_m + float(np.linalg.norm(camera.p_q_c_m)) + settings.blind_margin_m
        self._heading = 0.0
        self._spread_var = 0.0
        self.recentres = 0
        self.openings = OpeningMemory(settings.openings)
        """Doors and gaps the depth frames measured (grid frame; occupancy/openings.py)."""
        self._ground_origin_m: float | None = None
        self._frame_dt_s = 1.0 / 30.0
        self._erosion_s = 0.0
        self.odometry = np.zeros(3)
        """(x, y, yaw) of the vehicle in the map's own world frame (H when the map was created), from
        the same estimated motion as the map: where a consumer stores a place it wants to remember."""
        self.registration = Registration(grid, settings.registration) if settings.registration.enabled else None

    def reset(self) -> None:
        self._ground_origin_m = None
        self.prob.fill(self.settings.prior)
        self.known.fill(0.0)
        self.odometry[:] = 0.0
        self.pose[:] = (0.0, 0.0, 0.0, 1.0, 0.0)
        self._heading = 0.0
        self._spread_var = 0.0
        self.openings.clear()
        if self.registration is not None:
            self.registration.reset()

    # The vehicle's pose in the grid: position `pose[0:3]` and heading (cos, sin) in `pose[3:5]`.
    def _grid_from_h(self) -> np.ndarray:
        c, s = self.pose[3], self.pose[4]
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _meas(self, ground_distance_m: float) -> np.ndarray:
        s, c = self.settings, self.grid_camera
        dz = self.pose[2]
        floor_z = ground_distance_m - s.floor_margin_m + dz if math.isfinite(ground_distance_m) else math.inf
        ceiling_z = -math.inf
        if s.ceiling_height_m is not None and math.isfinite(ground_distance_m):
            ceiling_z = ground_distance_m - s.ceiling_height_m + s.floor_margin_m + dz
        return np.array([c.fx, c.fy, c.cx, c.cy, c.range_min_m, c.range_max_m, floor_z, ceiling_z, s.block_px])

    def _check_frame(self, depth_mm: np.ndarray) -> bool:
        """Whether `depth_mm` is at the camera's resolution (True) or already at the grid's (False);
        ValueError for anything else."""
        c, g = self.camera, self.grid_camera
        if depth_mm.dtype == np.uint16 and depth_mm.ndim == 2:
            if depth_mm.shape == (c.height, c.width):
                return True
            if depth_mm.shape == (g.height, g.width):
                return False
        raise ValueError(f"depth frame must be uint16 {c.height}x{c.width} (or {g.height}x{g.width}, pooled), got "
                         f"{depth_mm.dtype} {depth_mm.shape}")

    def pooled(self, depth_mm: np.ndarray) -> np.ndarray:
        """The frame as the map reads it: each pooling block's nearest return (min over the block's
        valid pixels), at the grid's resolution (`grid_camera`), as a new array; a frame already at
        that resolution is returned as it is. `update` of this array and `update` of the frame are
        the same update: what the flight log records so that a replay needs only this (a quarter of
        a QVGA frame at the default pooling). The kernels are compiled for writeable arrays: mark it
        read-only only after the update (a read-only one is a new numba specialisation)."""
        if not self._check_frame(depth_mm):
            return depth_mm
        if self._factor == 1:  # no pooling: a writeable copy all the same (the kernels' one specialisation)
            return np.array(depth_mm)
        out = np.empty((self.grid_camera.height, self.grid_camera.width), dtype=np.uint16)
        k.pool_min(depth_mm, self._factor, out)
        return out

    def update(self, depth_mm: np.ndarray, roll_rad: float, pitch_rad: float, ground_distance_m: float) -> UpdateStats:
        """Measurement update from one depth frame (uint16 millimetres, 0 = no data), at the camera's
        resolution or already pooled to the grid's (`pooled`)."""
        c = self.camera
        full_resolution = self._check_frame(depth_mm)
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            raise ValueError("roll and pitch must be finite")
        self._anchor_height(ground_distance_m)
        R_hc, t_h = c.pose_h(roll_rad, pitch_rad)
        R_gh = self._grid_from_h()
        R_gc, t_g = R_gh @ R_hc, R_gh @ t_h + self.pose[:3]
        meas = self._meas(ground_distance_m)
        if full_resolution and self._factor > 1:
            k.pool_min(depth_mm, self._factor, self._pooled)
            depth_mm = self._pooled
        shift = (0.0, 0.0)
        if self.registration is not None:
            shift = self.registration.step(depth_mm, self._ray_x, self._ray_y, R_gc, t_g, meas[k.M_FLOOR_Z],
                                           meas[k.M_CEILING_Z], c.range_min_m, c.range_max_m).shift_m
            if shift != (0.0, 0.0):
                self._move_in_grid(shift)
                t_g = t_g + (shift[0], shift[1], 0.0)
            band = self.settings.openings.band_m
            self.openings.renew(self.registration.openings(self.pose[2] - band, self.pose[2] + band))
        k.measure(depth_mm, self._ray_x, self._ray_y, R_gc, t_g, self._geo, meas, self.hits, self._block_min,
                  self._block_valid, self._scratch, self._bin_of_pixel)
        detections, free = k.bof_update(self.prob, self.known, self.hits, self._block_min, self._block_valid,
                                        np.ascontiguousarray(R_gc.T), t_g, self._geo, meas, self._upd, self.ring_rho,
                                        self._ring_threshold, self.sector_cos, self.sector_sin, self.layer_z,
                                        self.observed)
        self.mark_footprint_free()
        return UpdateStats(int(detections), int(free), int(self._block_valid.sum()), shift)

    def _move_in_grid(self, shift_grid_m: tuple[float, float]) -> None:
        """Correct the vehicle's horizontal position in the grid (and its odometry, with it)."""
        self.pose[0] += shift_grid_m[0]
        self.pose[1] += shift_grid_m[1]
        turn = self.odometry[2] - self._heading  # the grid's axes, seen from the odometry's frame
        c, s = math.cos(turn), math.sin(turn)
        self.odometry[0] += c * shift_grid_m[0] - s * shift_grid_m[1]
        self.odometry[1] += s * shift_grid_m[0] + c * shift_grid_m[1]

    def _anchor_height(self, ground_distance_m: float) -> None:
        """Pull the vehicle's height in the grid toward what the floor says, so the vertical velocity
        estimate's bias does not drift the map up or down (a beam remembered at the wrong height).

        The floor is a reference integration is not: height in the grid = the ground distance at the
        grid's origin minus the ground distance now. A jump larger than `floor_step_m` between what the
        two say is a step of the floor (a table below), not drift: the reference moves with it.
        """
        s = self.settings
        if not (math.isfinite(ground_distance_m) and ground_distance_m > 0.0) or s.height_anchor_s <= 0.0:
            return
        if self._ground_origin_m is None:
            self._ground_origin_m = ground_distance_m + self.pose[2]
        error = (self._ground_origin_m - ground_distance_m) - self.pose[2]
        if abs(error) > s.floor_step_m:
            self._ground_origin_m -= error
        else:
            self.pose[2] += error * min(1.0, self._frame_dt_s / s.height_anchor_s)

    def mark_footprint_free(self) -> None:
        """The bins the vehicle's body occupies now are known free (it is there)."""
        s = self.settings
        # Every layer the body reaches into, whole: the avoidance asks for knowledge over the body's height.
        reach = s.body_half_height_m + 0.5 * self.region.d_z_m
        k.mark_footprint_free(self.known, self.pose, s.body_radius_m, -reach, reach, self.ring_rho, self.sector_cos,
                              self.sector_sin, self.layer_z)

    def predict(self, velocity_h_mps: tuple[float, float, float], yaw_rate_radps: float, dt_s: float,
                velocity_sigma_mps: float = 0.0) -> None:
        """Move the vehicle through the grid over dt_s (velocity in H, yaw rate about Z_H), apply the
        BOF's survival and birth, and re-centre the grid on the vehicle when it has moved far enough."""
        if (not (dt_s >= 0.0 and math.isfinite(dt_s))
                or not all(math.isfinite(v) for v in (*velocity_h_mps, yaw_rate_radps))):
            raise ValueError("predict needs finite velocity, yaw rate and dt >= 0")
        s = self.settings
        self._frame_dt_s = dt_s
        step_h = np.asarray(velocity_h_mps, dtype=float) * dt_s
        self.pose[:3] += self._grid_from_h() @ step_h
        c, sn = math.cos(self.odometry[2]), math.sin(self.odometry[2])
        self.odometry[0] += c * step_h[0] - sn * step_h[1]
        self.odometry[1] += sn * step_h[0] + c * step_h[1]
        self.odometry[2] += yaw_rate_radps * dt_s
        self._heading += yaw_rate_radps * dt_s
        self.pose[3], self.pose[4] = math.cos(self._heading), math.sin(self._heading)
        self._spread_var += (velocity_sigma_mps * dt_s) ** 2
        self.openings.age(dt_s, float(self.pose[0]), float(self.pose[1]))
        survival = s.survival_per_s ** dt_s
        birth = 1.0 - (1.0 - s.birth_per_s) ** dt_s
        k.decay(self.prob, survival, birth, s.eps, self.pose, self._blind_rho, self.ring_rho,
                self.sector_cos, self.sector_sin)
        # Knowledge ages everywhere, next to the vehicle too: there the camera renews what it can see
        # every frame, and what it cannot see drifts with the estimate like the rest.
        k.decay(self.known, s.known_survival_per_s ** dt_s, 0.0, 0.0, self.pose, 0.0, self.ring_rho,
                self.sector_cos, self.sector_sin)
        if s.known_erosion_mps > 0.0:
            self._erosion_s += dt_s
            if self._erosion_s >= self.region.d_rho_m / s.known_erosion_mps:
                self._erosion_s = 0.0
                fresh = s.known_survival_per_s ** s.known_erosion_after_s
                k.erode_known(self.known, self.prob, s.known_erosion_min_known, s.known_erosion_p_occupied, fresh,
                              self._next)
        if math.hypot(self.pose[0], self.pose[1]) > s.recentre_m or abs(self.pose[2]) > s.recentre_m:
            self.recentre()

    def recentre(self) -> None:
        """Resample the grid around the vehicle, aligned with H (nearest bin, or trilinear), moving it
        vertically by whole layers (the rest of the vehicle's height stays in pose[2])."""
        s = self.settings
        spread = math.sqrt(self._spread_var)
        dx, dy, height = self.pose[:3]
        # Vertically the grid moves by whole layers only, the rest stays in the pose: a layer is then
        # copied exactly, never to its nearest neighbour up to half a layer off. (Nearest-bin resampling
        # in z moved a beam's underside 0.05 m down onto the height band of a vehicle flying under it,
        # which stopped and turned back: beam_low_ceiling, seeds 615 and 626.)
        dz = round(height / self.region.d_z_m) * self.region.d_z_m
        if self.registration is not None:
            self.registration.recentre(self._heading, np.array([dx, dy, dz]))
        self.openings.recentre(float(dx), float(dy), self._heading)
        k.predict(self.prob, self._next, self._geo, dx, dy, dz, self._heading,
                  spread if spread >= s.min_spread_m else 0.0, 1.0, 0.0, s.prior, s.eps, self.ring_rho,
                  self.sector_cos, self.sector_sin, self.layer_z, s.recentre_nearest)
        self.prob, self._next = self._next, self.prob
        # Knowledge moves by nearest bin, without spreading (an average would carry it past its edges);
        # what enters S is unknown. The drift this leaves uncorrected is what the erosion is for.
        k.predict(self.known, self._next, self._geo, dx, dy, dz, self._heading, 0.0, 1.0, 0.0, 0.0, 0.0,
                  self.ring_rho, self.sector_cos, self.sector_sin, self.layer_z, True)
        self.known, self._next = self._next, self.known
        if self._ground_origin_m is not None:  # the new origin is dz lower (or higher) than the old
            self._ground_origin_m -= dz
        self.pose[:] = (0.0, 0.0, height - dz, 1.0, 0.0)
        self._heading = 0.0
        self._spread_var = 0.0
        self.recentres += 1

    def openings_h(self) -> list[OpeningH]:
        """The remembered openings around the vehicle, in H."""
        c, sn = float(self.pose[3]), float(self.pose[4])  # H's axes in the grid
        out = []
        for o in self.openings:
            dx, dy = o.x_m - float(self.pose[0]), o.y_m - float(self.pose[1])
            out.append(OpeningH(c * dx + sn * dy, -sn * dx + c * dy, o.width_m, c * o.axis_x + sn * o.axis_y,
                                -sn * o.axis_x + c * o.axis_y, o.age_s))
        return out

    def collision_probability(self) -> float:
        """Paper (20) over S_R (around the vehicle, wherever it is in the grid)."""
        r = self.region
        return float(k.collision_probability(self.prob, self.pose, r.restricted_rho_m, r.restricted_z_min_m,
                                             r.restricted_z_max_m, self.ring_rho, self.sector_cos, self.sector_sin,
                                             self.layer_z))

    def occupancy_h(self, p_min: float) -> np.ndarray:
        """(N, 4) rows (x, y, z in H, p) of every bin above p_min: for views and tests."""
        idx = np.argwhere(self.prob > p_min)
        c = self.region.centres_h()[idx[:, 0], idx[:, 1], idx[:, 2]]
        h = (c - self.pose[:3]) @ self._grid_from_h()  # R^T (c - offset), row-wise
        return np.column_stack([h, self.prob[idx[:, 0], idx[:, 1], idx[:, 2]]])

    @property
    def nbytes(self) -> int:
        """The state and its double buffer, with the per-bin scratch (hits, observed)."""
        return self.prob.nbytes + self.known.nbytes + self._next.nbytes + self.hits.nbytes + self.observed.nbytes

    @property
    def frame_scratch_nbytes(self) -> int:
        """Per-pixel scratch of the measurement (pooled frame, coordinates, bin of each pixel)."""
        return self._pooled.nbytes + self._scratch.nbytes + self._bin_of_pixel.nbytes + self._block_min.nbytes


def warm_up() -> None:
    """Compile (or load from numba's cache) the map's kernels, at QVGA and VGA, before the daemon reports
    ready. The avoidance kernels are warmed up by occupancy.avoidance.warm_up: the map does not know the
    avoidance (which imports the map), so that neither module needs the other to import."""
    obstacle_map = ObstacleMap()
    frame = np.full((240, 320), 2000, dtype=np.uint16)
    frame.flags.writeable = False  # the drivers' frames are read-only: pool_min's own numba specialisation
    obstacle_map.update(obstacle_map.pooled(frame), 0.0, 0.0, 1.0)  # as perception_step: pooled, then update
    obstacle_map.update(np.full((240, 320), 2000, dtype=np.uint16), 0.0, 0.0, 1.0)
    obstacle_map.predict((0.1, 0.0, 0.0), 0.1, 0.033, 0.5)
    obstacle_map.recentre()
    obstacle_map.update(np.full((240, 320), 2030, dtype=np.uint16), 0.0, 0.0, 1.0)  # registered: a shift
    obstacle_map.collision_probability()
    ObstacleMap(camera=DepthCamera.xtion(640)).update(np.zeros((480, 640), dtype=np.uint16), 0.0, 0.0, 1.0)
