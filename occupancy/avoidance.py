"""Passive avoidance by optimising the operator's command (21), active repulsion (22), output shaping.

The operator's command is a velocity in H (plus a yaw rate, passed through). In the cylindrical
terms of (21) it is a speed u_rho, a direction u_psi and a vertical speed u_z. The candidate set
varies each around the command: the direction by the offsets in `direction_offsets_deg` (both
sides), the speed by the factors in `speed_scales` (never faster than the operator), the vertical
speed by `climb_offsets_mps`. For every candidate the obstacle state is shifted by the displacement
the vehicle would make after each of `steps` steps over `horizon_s` (equivalently: the vehicle is
moved through the map) and the collision probability (20) of S_R summed with weight w_t. The costs
of changing the operator's input follow: w_psi |d psi| (rad) + w_z |d u_z| (m/s), as in (21), plus
two terms the paper leaves implicit: w_rho (1 - scale), so that slowing down is not free, and
w_switch |d psi - previous d psi| when d psi is on the other side than last time, so that the choice
does not ping-pong between two equally good sides (a wall straight ahead, a corner). Why these
numbers: the horizon (1.25 s, 5 steps) covers the stopping distance at the 1 m/s speed limit plus
the 0.5 m of S_R; 11 directions x 4 speeds x 5 climbs + 5 stops = 225 candidates keep one
optimisation within a millisecond; w_rho = 5 makes stopping dearer than turning up to 95 degrees,
so the vehicle slides along a wall at an angle instead of stopping at it, and dearer than slowing
down while climbing 0.5 m/s, so that it goes over or under a beam instead of waiting in front of it.

Evaluating (21) only needs the bins that can reach S_R within the horizon and that are not
negligible (p > p_min): they are gathered once per step, and each candidate sums their log(1 - p)
over the bins that its displacement brings into S_R (occupancy/_kernels.py: candidate_costs). The
buffer they are gathered into has a row for every bin of S, so none can be left out, however dense
the map and however fast the command (an obstacle left out would be flown into as free space).

The active term (22) pushes away from occupied bins of S_Rb; the sum is then limited in speed and
acceleration. With no operator command and nothing in S_Rb the output is zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occupancy import _kernels as k
from occupancy.map import ObstacleMap

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class AvoidanceSettings:
    w_t: float = 10.0
    w_psi: float = 3.0
    w_z: float = 3.0
    w_rho: float = 5.0
    w_switch: float = 0.5
    horizon_s: float = 1.25
    steps: int = 5
    direction_offsets_deg: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0, 90.0)
    speed_scales: tuple[float, ...] = (1.0, 0.7, 0.4, 0.15)
    climb_offsets_mps: tuple[float, ...] = (0.0, -0.25, 0.25, -0.5, 0.5)
    """Added to the operator's vertical speed (H z-down: negative climbs)."""
    p_min: float = 0.25
    """Bins below this occupancy are ignored by (21): the tails that interpolating the state at a
    re-centring leaves around surfaces (and single false alarms) would otherwise add up over S_R
    and forbid every motion next to a wall. An obstacle seen a few times is near 1."""
    active_gain_mps: float = 0.3
    """a of (22)."""
    active_p_min: float = 0.1
    """S_O: bins of S_Rb above this occupancy."""
    active_max_mps: float = 0.5
    max_speed_xy_mps: float = 1.0
    max_speed_z_mps: float = 0.5
    max_accel_mps2: float = 3.0
    min_command_mps: float = 1e-4
    """Below this speed the command counts as none (TeleKyb: |v_xy|^2 > 1e-8)."""


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    velocity_h_mps: Vector3
    """Desired velocity in H (z down)."""
    yaw_rate_radps: float


@dataclass(frozen=True, slots=True)
class AvoidanceResult:
    velocity_h_mps: Vector3
    """The reference velocity for the controller."""
    yaw_rate_radps: float
    passive_h_mps: Vector3
    active_h_mps: tuple[float, float]
    direction_offset_rad: float
    speed_scale: float
    climb_offset_mps: float
    collision_cost: float
    """The collision part of (21) for the chosen candidate."""
    candidates: int


class Avoidance:
    """Chooses the reference velocity from the operator's command and the obstacle map, one step at a time."""

    def __init__(self, obstacle_map: ObstacleMap, settings: AvoidanceSettings = AvoidanceSettings()) -> None:
        self.map = obstacle_map
        self.settings = s = settings
        offsets = sorted({0.0, *(math.radians(d) for d in s.direction_offsets_deg),
                          *(-math.radians(d) for d in s.direction_offsets_deg)})
        grid = [(d, sc, c) for d in offsets for sc in s.speed_scales for c in s.climb_offsets_mps]
        grid += [(0.0, 0.0, c) for c in s.climb_offsets_mps]  # stop (and only change height)
        self._candidates = np.array(grid, dtype=np.float64)
        n = len(grid)
        self._displacements = np.empty((n, s.steps, 3))
        self._costs = np.empty(n)
        # One row per bin of S: near_obstacles writes at most one row per bin, so this bound holds for
        # every pose, command and map (a bound from the reach would depend on the command's speed,
        # which is not limited before (21)). Default S: 54,000 bins x 4 float64 = 1.7 MB, touched
        # only up to the count found. The map's shape never changes (re-centring swaps equal buffers).
        self._obstacles = np.empty((obstacle_map.prob.size, 4))
        self._previous_offset = 0.0
        self._previous_output = np.zeros(3)

    def reset(self) -> None:
        self._previous_offset = 0.0
        self._previous_output[:] = 0.0

    def _passive(self, command: np.ndarray) -> tuple[np.ndarray, float, float, float, float]:
        s, region = self.settings, self.map.region
        speed = math.hypot(command[0], command[1])
        heading = math.atan2(command[1], command[0]) if speed > 0.0 else 0.0
        offsets, scales, climbs = self._candidates[:, 0], self._candidates[:, 1], self._candidates[:, 2]
        vx = scales * speed * np.cos(heading + offsets)
        vy = scales * speed * np.sin(heading + offsets)
        vz = np.clip(scales * command[2] + climbs, -s.max_speed_z_mps, s.max_speed_z_mps)
        times = (np.arange(1, s.steps + 1) * (s.horizon_s / s.steps))[None, :]
        self._displacements[:, :, 0] = vx[:, None] * times
        self._displacements[:, :, 1] = vy[:, None] * times
        self._displacements[:, :, 2] = vz[:, None] * times
        m = self.map
        # Only bins that some candidate can bring into S_R within the horizon matter.
        reach = region.restricted_rho_m + speed * s.horizon_s + region.d_rho_m
        z_reach = float(np.max(np.abs(vz))) * s.horizon_s + region.d_z_m
        count = k.near_obstacles(m.prob, m.pose, s.p_min, reach, region.restricted_z_min_m - z_reach,
                                 region.restricted_z_max_m + z_reach, m.ring_rho, m.sector_cos, m.sector_sin,
                                 m.layer_z, self._obstacles)
        if count > len(self._obstacles):  # cannot happen with the buffer above; never fly past it silently
            raise RuntimeError(f"avoidance bug: {count} obstacle bins within reach, buffer holds "
                               f"{len(self._obstacles)}")
        # Hysteresis against ping-pong: only turning to the other side than last time costs extra.
        other_side = offsets * self._previous_offset < 0.0
        self._costs[:] = (s.w_psi * np.abs(offsets) + s.w_z * np.abs(climbs) + s.w_rho * (1.0 - scales)
                          + s.w_switch * np.abs(offsets - self._previous_offset) * other_side)
        collision = np.zeros(len(self._costs))
        k.candidate_costs(self._obstacles, count, self._displacements, region.restricted_rho_m,
                          region.restricted_z_min_m, region.restricted_z_max_m, s.w_t, collision)
        self._costs += collision
        best = int(np.argmin(self._costs))
        self._previous_offset = float(offsets[best])
        return (np.array([vx[best], vy[best], vz[best]]), float(offsets[best]), float(scales[best]),
                float(climbs[best]), float(collision[best]))

    def step(self, command: OperatorCommand, dt_s: float) -> AvoidanceResult:
        """One avoidance step for the operator's command; dt_s since the previous step (rate limit)."""
        s, m = self.settings, self.map
        wanted = np.asarray(command.velocity_h_mps, dtype=np.float64)
        if not np.all(np.isfinite(wanted)) or not math.isfinite(command.yaw_rate_radps):
            raise ValueError(f"operator command must be finite: {command}")
        if math.hypot(wanted[0], wanted[1]) > s.min_command_mps or abs(wanted[2]) > s.min_command_mps:
            passive, offset, scale, climb, collision = self._passive(wanted)
        else:
            passive, offset, scale, climb, collision = np.zeros(3), 0.0, 0.0, 0.0, 0.0
            self._previous_offset = 0.0
        region = m.region
        ax, ay = k.repulsion(m.prob, m.pose, region.restricted_rho_m, region.boundary_width_m,
                             region.restricted_z_min_m, region.restricted_z_max_m, s.active_p_min, s.active_gain_mps,
                             m.ring_rho, m.sector_cos, m.sector_sin, m.layer_z)
        active = np.array([ax, ay])
        norm = math.hypot(ax, ay)
        if norm > s.active_max_mps:
            active *= s.active_max_mps / norm
        out = passive.copy()
        out[:2] += active
        horizontal = math.hypot(out[0], out[1])
        if horizontal > s.max_speed_xy_mps:
            out[:2] *= s.max_speed_xy_mps / horizontal
        out[2] = min(max(out[2], -s.max_speed_z_mps), s.max_speed_z_mps)
        step = out - self._previous_output
        limit = s.max_accel_mps2 * max(dt_s, 0.0)
        step_norm = float(np.linalg.norm(step))
        if step_norm > limit > 0.0:
            out = self._previous_output + step * (limit / step_norm)
        self._previous_output = out
        return AvoidanceResult((float(out[0]), float(out[1]), float(out[2])), command.yaw_rate_radps,
                               (float(passive[0]), float(passive[1]), float(passive[2])),
                               (float(active[0]), float(active[1])), offset, scale, climb, collision,
                               len(self._costs))


def warm_up() -> None:
    """Compile (or load from numba's cache) the avoidance kernels before the daemon reports ready: one
    step with a command (passive (21) and active (22)) over a map with an obstacle ahead."""
    obstacle_map = ObstacleMap()
    obstacle_map.prob[obstacle_map.region.index_of(np.array([0.8, 0.0, 0.0]))] = 0.9
    Avoidance(obstacle_map).step(OperatorCommand((0.3, 0.0, 0.0), 0.0), 0.033)
