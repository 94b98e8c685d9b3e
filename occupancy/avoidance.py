"""Passive avoidance by choosing among variations of the operator's command (21), active repulsion
(22), output shaping. Design and measurements: docs/occupancy.md.

The operator's command is a velocity (plus a yaw rate): a speed u_rho, a
direction u_psi and a vertical speed u_z in the terms of (21). The candidates vary the direction (72
directions, every 5 degrees, at most `max_deflection_deg` from the command), the speed (the scales
in `speed_scales`, never faster than the operator) and the vertical speed (`climb_offsets_mps`),
plus stopping. Each candidate is judged on the map's columns around the vehicle:

- **Collision** (the w_t term of (21), made a hard constraint): the body (a vertical cylinder of
  `body_radius_m`, `body_half_height_m`) plus `clearance_margin_m` may not reach a bin with
  p > p_min, each bin inflated by its own half-diagonal (the obstacle is somewhere in it). In the
  camera's view it may not come closer than the camera's blind range either (`standoff`), so that
  what it stopped in front of stays seen. A finite w_t traded collision probability against the
  deviation costs, and the bin-centre test of S_R made every slide along a wall "collide" (a stall).
- **Unknown is not free**: the speed toward a direction is at most what lets the vehicle stop,
  with `latency_s` and `brake_mps2`, inside space the map has seen free along that direction
  (`known` >= known_min on the body's centre line): never-seen or long-unconfirmed space is slow or
  refused, seen-free space is not slowed.
- **No stall in front of an open way**: a path search on the occupied columns (occupancy/_avoid_kernels.py:
  plan) toward a goal `goal_distance_m` along the command finds the passage and the direction to
  it; the candidates' deviation cost w_psi is measured from that direction, so the vehicle slides
  toward the passage and through. The target is kept while it stays nearly as good: no ping-pong.
  With `viewpoints` on (the default), where no way is seen free the way leads where the camera can see
  past what blocks it (occupancy/_avoid_kernels.py: viewpoint). A vehicle inside a passage when the
  way is lost goes on through it, centred, rather than stop beside edges it cannot see (_on_through).
- The costs of changing the operator's input follow (21): w_psi |d psi| + w_z |d u_z|, plus
  w_cmd |d psi from the command| (the least deviation among equal ways), w_rho (1 - scale) (slowing
  is not free) and w_switch when the side changes.

The active term (22) pushes away from occupied bins of S_Rb; the sum is then limited in speed and
acceleration. With no operator command and nothing in S_Rb the output is zero.

The command arrives in the operator's frame; the look (occupancy/look.py) turns the camera toward
what must be seen (a strafe into unseen space, the sides of a blocked way) and adds that turn to the
operator's yaw rate; the command is read in H through the look's offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occupancy import _avoid_kernels as ak
from occupancy import _kernels as k
from occupancy.look import Look, LookSettings, wrap
from occupancy.map import ObstacleMap
from occupancy.openings import OpeningH

Vector3 = tuple[float, float, float]
_LOOK = LookSettings()


@dataclass(frozen=True, slots=True)
class AvoidanceSettings:
    w_psi: float = 3.0
    """Cost per radian of direction away from the planned way (paper's w_psi)."""
    w_z: float = 3.0
    """Cost per m/s of vertical speed changed (paper's w_z)."""
    w_rho: float = 5.0
    """Cost of stopping (scaled by 1 - speed scale): stopping is dearer than a 90 degree slide."""
    w_rho_blocked: float = 3.0
    """Cost of stopping where no way toward the operator's goal exists: cheaper than a slide to nowhere."""
    start_run_m: float = 0.4
    """From rest, a direction must be clear and known free at least this far: a start into barely
    known space stops again a few frames later, and a string of such starts creeps the vehicle toward
    what the camera cannot see (and where the map drifts with the velocity estimate)."""
    start_speed_mps: float = 0.05
    """Below this horizontal output the vehicle counts as at rest for start_run_m."""
    climb_unseen_m: float = 0.5
    """A climb's end height is not asked to be seen free closer than the standoff plus this (the
    camera cannot see that steep); its occupancy is, and the motion up there is checked when up."""
    climb_gain_m: float = 0.5
    """A climb in place is considered only where the way at its end height is this much longer."""
    climb_in_place_factor: float = 0.3
    """Climbing (or descending) in place costs this fraction of w_rho_blocked (plus w_z |d u_z|) where
    the operator's direction is open at the height it leads to."""
    w_cmd: float = 0.5
    """Cost per radian away from the operator's own direction."""
    w_switch: float = 0.5
    """Cost per radian of changing side from the last choice."""
    speed_scales: tuple[float, ...] = (1.0, 0.7, 0.4, 0.15)
    climb_offsets_mps: tuple[float, ...] = (0.0, -0.25, 0.25, -0.5, 0.5)
    """Added to the operator's vertical speed (H z-down: negative climbs)."""
    n_directions: int = 72
    max_deflection_deg: float = 120.0
    """Never more than this from the operator's direction: the operator keeps authority."""
    horizon_s: float = 1.25
    """The vertical extent a climb candidate sweeps is its speed times this."""
    p_min: float = 0.25
    """Bins above this occupancy are obstacles."""
    known_min: float = 0.3
    """Bins whose knowledge of free space is below this are unknown."""
    body_radius_m: float = 0.35
    body_half_height_m: float = 0.15
    clearance_margin_m: float = 0.15
    """Kept between the body and the (inflated) obstacles when planning."""
    hard_margin_m: float = 0.06
    """A vehicle already closer than the margin may still move as long as it keeps this."""
    squeeze_mps: float = 0.5
    """Speed through a passage narrower than the planning clearance (body + clearance_margin_m)."""
    squeeze_margin_m: float = 0.1
    """A passage is flown (at squeeze_mps) only where the body keeps this on both sides; narrower, the
    vehicle waits `standoff` in front of its entrance (ak.sweep). Inside a 1.0 m door (0.06 m to spare
    beyond the hard margin, less than the map's bins resolve) vehicles stopped, "no way", and the
    estimate's drift carried the edges beside them onto the body; stopped at the door's planning
    margin, the body stood half inside it, beside edges the camera no longer saw."""
    opening_gate: bool = True
    """The width of the opening ahead, as the depth frame measures it (ObstacleMap.openings, 1-2 cm),
    decides whether it is flown through; the map's bins (a door's edges blurred by up to a bin each)
    only keep the body off its sides. Without registration no opening is measured: the bins alone decide."""
    opening_pass_m: float = 1.05
    """An opening at least this wide is flown through (and the rule that goes on through a passage
    applies from opening_mouth_m before it); a narrower one is refused: no squeezing toward it, and the
    vehicle is held where the camera still sees both its sides (opening_hold_extra_m). 1.05: the 1.1 m
    doors are flown, the 1.0 m ones (0.15 m each side, what the map's drift takes in a blind second
    or two) refused."""
    opening_mouth_m: float = 0.5
    """In front of a passable opening, columns this far ahead of the body count as beside it (_on_through):
    in the door's mouth the vehicle goes on through rather than stop where it no longer sees the edges."""
    opening_hold_extra_m: float = 0.3
    """A refused opening is approached no nearer than where the camera's view spans it, plus this."""
    opening_edges_measured: bool = True
    """In front of and inside a passable opening measured within opening_fresh_s, occupancy at the current
    height that the map's bins blurred into it (within opening_blur_m inside each side, opening_depth_m
    of its wall) is taken out and its measured sides put in: the door is flown as wide as it is, not
    the 0.83-0.89 m the bins remember of a 1.1 m one (at which the body did not fit at its hard margin
    and stopped in the mouth)."""
    opening_blur_m: float = 0.2
    opening_depth_m: float = 0.25
    opening_fresh_s: float = 3.0
    opening_ahead_m: float = 3.0
    """Openings this near and within opening_cone_deg of the command are the one ahead ..."""
    opening_cone_deg: float = 60.0
    opening_near_m: float = 1.0
    """... and one this near in any direction (the vehicle in its mouth, turned by the look)."""
    flank_from_deg: float = 120.0
    """Moving this far or further from the heading (backward), the whole body's width must be known
    free, not only the centre line: the flanks then sweep space behind the camera."""
    vertical_margin_m: float = 0.1
    centre_line_m: float = 0.1
    """Half-width of the path whose space must be known free (a forward camera never sees the space
    right beside the body; the body sweeps it and the map marks it free)."""
    latency_s: float = 0.3
    """From a depth frame to the vehicle decelerating: frame, map, controller lag."""
    brake_mps2: float = 2.0
    """Deceleration counted on to stop (the output's rate limit and the controller allow more)."""
    standoff_extra_m: float = 0.05
    """Stop this much beyond the camera's blind range from an obstacle in view."""
    floor_margin_m: float = 0.15
    """Bins within this of the floor (from the estimated ground distance) are the floor, not obstacles."""
    goal_distance_m: float = 3.5
    """The way planner's goal, along the operator's direction (beyond the plan's 3 m raster: the target
    is the reachable cell nearest it). 2.5 until session 16: with the finer sectors the plan's target
    lay straight on at a cross wall as often as through the gap beside it (the 1.5 m zig-zag 1.53x)."""
    open_run_m: float = 2.0
    """The operator's direction is followed as it is while it is free of obstacles this far; closer,
    the way planner decides (toward a passage seen early, not at the wall)."""
    plan_cell_m: float = 0.1
    plan_half_cells: int = 30
    soft_cost: float = 6.0
    """A cell at the hard radius of an obstacle costs this many times its length, less further out
    (quadratically, to 1 at the planning clearance plus plan_soft_m): the way keeps its distance, and
    takes a passage's middle."""
    plan_soft_m: float = 0.15
    """The way keeps this much more than the planning clearance where it can; it never goes where the
    motion's clearance would not let it."""
    unknown_cost: float = 2.0
    """The plan through unknown space too (where to look) counts an unknown cell this many times its
    length: it prefers passing where the map has seen free, e.g. past a wall's seen end."""
    hope_behind_m: float = 0.5
    """The plan through unknown space (where to look, where to go to see) does not pass never-seen
    space more than this behind the vehicle (along the operator's direction): the search does not look there."""
    kappa: float = 0.15
    keep_m: float = 0.3
    min_gain_m: float = 0.3
    soft_gain_m: float = 1.0
    """A target inside an obstacle's soft zone is a way only where it comes this much closer to the
    goal (along a corridor, through a door): a short step toward a wall is not a way."""
    lookahead_m: float = 0.6
    viewpoints: bool = True
    """Where no way is seen free, go where the camera can see the next unknown space of the plan
    through unknown space too (_way; docs/occupancy.md, Viewpoints), and first out of an obstacle's
    planning clearance. On by default since session 10: with the rule that goes on through a passage
    rather than stop in it (_on_through) the 1.2 m zig-zag is completed without contact (10 of 10
    seeds); off, it is never completed (a gap behind a wall's end is not found)."""
    view_extra_m: float = 0.3
    """A viewpoint (where the vehicle goes to see past what blocks it) lies at least the standoff plus
    this from the space it is to see: inside the camera's range, not at its edge."""
    view_range_m: float = 2.0
    """...and at most this far from it (the depth is coarse and sparse further off)."""
    view_arrived_m: float = 0.25
    """A viewpoint nearer than this is reached: the vehicle searches there."""
    retreat_after_s: float = 1.0
    """(With the viewpoints.) Got no further (`progress_m`) for this long, no way known, and an obstacle
    inside the planning clearance: the vehicle goes where it has room around it (outside every soft
    zone of the plan) before it searches."""
    stuck_after_s: float = 5.0
    """A way followed this long without the vehicle getting `progress_m` further (by its odometry) is
    no way for as long again: the vehicle holds and searches (and, with the viewpoints, first goes where
    it has room), then tries it again (never refused for good: the search may have made it flyable)."""
    progress_m: float = 0.2
    # The look (occupancy/look.py; its LookSettings hold the defaults and their meaning).
    look_rate_radps: float = _LOOK.rate_radps
    """0 turns the look off: the operator's commands are then in H, the paper's frame."""
    look_gain_per_s: float = _LOOK.gain_per_s
    look_max_deg: float = _LOOK.max_deg
    look_deadband_deg: float = _LOOK.deadband_deg
    look_release_deg: float = _LOOK.release_deg
    look_search_max_deg: float = _LOOK.search_max_deg
    look_dwell_s: float = _LOOK.dwell_s
    look_lead_overshoot_deg: float = _LOOK.lead_overshoot_deg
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
    """Desired velocity (z down) in the operator's frame: yaw-aligned with the operator's heading,
    which is H while the look (occupancy/look.py) has not turned the camera away from it."""
    yaw_rate_radps: float
    """The operator's yaw rate: it turns the operator's heading (and the vehicle with it)."""


@dataclass(frozen=True, slots=True)
class AvoidanceResult:
    velocity_h_mps: Vector3
    """The reference velocity for the controller."""
    yaw_rate_radps: float
    passive_h_mps: Vector3
    active_h_mps: tuple[float, float]
    direction_offset_rad: float
    """Chosen direction minus the operator's."""
    speed_scale: float
    climb_offset_mps: float
    way_offset_rad: float
    """The planned way's direction minus the operator's (0 when the command is open)."""
    blocked: bool
    """No way toward the operator's goal was found: the vehicle holds (or only climbs)."""
    free_run_m: float
    """How far the chosen direction is free of obstacles."""
    known_run_m: float
    """How far the chosen direction has been seen free."""
    candidates: int
    heading_offset_rad: float = 0.0
    """The vehicle's yaw minus the operator's heading (the look, occupancy/look.py); 0 with it off."""
    look: str = ""
    """Why the camera is turned: "lead" (toward the direction of motion, not seen free), "search" (side
    to side, for a way), "found" (where a search saw the way) or "" (the operator's heading). See
    occupancy/look.py."""
    opening_m: float = math.nan
    """The width of the opening in the way as the depth frames measured it (nan: none; _opening_gate)."""
    opening_refused: bool = False
    """That opening is narrower than opening_pass_m: the vehicle is held off it."""


def stop_distance(speed_mps: float, latency_s: float, brake_mps2: float) -> float:
    """How far the vehicle travels before it stops from speed_mps: v latency + v^2 / (2 a)."""
    return speed_mps * latency_s + speed_mps * speed_mps / (2.0 * brake_mps2)


def stopping_speed(distance_m: np.ndarray, latency_s: float, brake_mps2: float) -> np.ndarray:
    """The speed from which the vehicle stops within distance_m: v latency + v^2 / (2 a) = d."""
    d = np.maximum(distance_m, 0.0)
    return brake_mps2 * (np.sqrt(latency_s * latency_s + 2.0 * d / brake_mps2) - latency_s)


def check_opening_pass(opening_pass_m: float, body_radius_m: float, hard_margin_m: float) -> None:
    """ValueError where the narrowest opening flown would not let the body through at its hard margin
    (the settings and the configuration file both ask this)."""
    body = 2.0 * (body_radius_m + hard_margin_m)
    if opening_pass_m < body:
        raise ValueError(f"opening_pass_m ({opening_pass_m:g} m) is narrower than the body with its hard margin on "
                         f"both sides ({body:g} m)")


_END_DEPTHS_M = (-0.1, 0.0, 0.1)
"""A measured opening's side is put in at its measured end and this far either way across its wall
(the end is a jamb's front or its back corner, whichever the camera saw)."""


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return np.asarray((angle + math.pi) % (2.0 * math.pi) - math.pi)


class Avoidance:
    """Chooses the reference velocity from the operator's command and the obstacle map, one step at a time."""

    def __init__(self, obstacle_map: ObstacleMap, settings: AvoidanceSettings = AvoidanceSettings()) -> None:
        self.map = obstacle_map
        self.settings = s = settings
        region, camera = obstacle_map.region, obstacle_map.camera
        self._directions = np.arange(s.n_directions) * (2.0 * math.pi / s.n_directions) - math.pi
        self._dir_cos, self._dir_sin = np.cos(self._directions), np.sin(self._directions)
        self._scales = np.asarray(s.speed_scales, dtype=np.float64)
        self._climbs = np.asarray(s.climb_offsets_mps, dtype=np.float64)
        n_slices = len(self._climbs)
        if not n_slices or self._climbs[0] != 0.0:
            raise ValueError("climb_offsets_mps must start with 0.0 (the operator's own vertical speed)")
        if n_slices > 30:
            raise ValueError("at most 30 climb offsets (one bit each in a column summary)")
        self._slices = np.empty((n_slices, 10))
        self._climb_run = np.zeros(n_slices)
        self._columns = np.empty((region.n_rho * region.n_psi + 2 * len(_END_DEPTHS_M), ak.COLUMN_SIZE))
        self._ring_half = 0.5 * np.hypot(region.d_rho_m, obstacle_map.ring_rho * region.d_psi_rad)
        self._l_free = np.empty((s.n_directions, n_slices))
        self._l_end = np.empty((s.n_directions, n_slices))
        self._l_known = np.empty((s.n_directions, n_slices))
        self._l_squeeze = np.empty((s.n_directions, n_slices))
        n = 2 * s.plan_half_cells + 1
        # Two rasters: the seen-free plan's stays for the viewpoint after the optimistic plan has run.
        self._grid, self._grid_optimistic = np.zeros((n, n), dtype=np.int8), np.zeros((n, n), dtype=np.int8)
        self._factor, self._factor_optimistic = np.ones((n, n)), np.ones((n, n))
        self._dist, self._dist_optimistic = np.empty((n, n)), np.empty((n, n))
        self._length, self._length_optimistic = np.empty((n, n)), np.empty((n, n))
        self._pred, self._pred_optimistic = np.empty((n, n), dtype=np.int64), np.empty((n, n), dtype=np.int64)
        self._heap_cost = np.empty(8 * n * n)
        self._heap_node = np.empty(8 * n * n, dtype=np.int64)
        self._plan_out = np.empty(8)
        self._view_out = np.empty(5)
        # The camera's view in the horizontal plane (half angle), and how far it is blind ahead.
        half_fov = math.atan2(camera.width / 2.0, camera.fx)
        self._view_cos = math.cos(half_fov)
        self._standoff = camera.range_min_m + float(camera.p_q_c_m[0]) + s.standoff_extra_m
        self._r_plan = s.body_radius_m + s.clearance_margin_m
        # Knowledge is asked of the layers whose centres lie inside the body: the body's top and
        # bottom layer, straddling its edge, cannot be seen just ahead of it (vertical field of view).
        self._known_half_m = max(s.body_half_height_m - 0.5 * region.d_z_m, 0.25 * region.d_z_m)
        self._r_hard = s.body_radius_m + s.hard_margin_m
        self._r_squeeze = s.body_radius_m + max(s.squeeze_margin_m, s.hard_margin_m)
        check_opening_pass(s.opening_pass_m, s.body_radius_m, s.hard_margin_m)
        # Where the camera's view spans an opening w wide: w / 2 / tan(half the field of view) before it.
        self._span_per_width = 0.5 / math.tan(half_fov)
        self._mouth_m = 0.0
        """Set per step by _opening_gate: how far ahead _on_through counts columns as beside the body."""
        self._in_the_way: OpeningH | None = None
        """Set per step by _opening_gate: the opening in the way (passable or not), or None."""
        self._passable: OpeningH | None = None
        """Set per step by _opening_gate: the passable opening in the way, or None."""
        self._hold: tuple[float, float, float] | None = None
        """Set per step by _opening_gate: a refused opening's centre (H) and the room left toward it."""
        # The body's front stops a bin short of space not seen free: the map marks the body's own
        # footprint free, and a front allowed up to unknown space would ratchet into it bin by bin.
        self._r_front = s.body_radius_m + region.d_rho_m
        self._flank_cos = math.cos(math.radians(s.flank_from_deg))
        # A column centred within half a bin of the body's surface overlaps the body: it is where the
        # body is, not ahead of it (the footprint marking stops at the surface, so the ring of bins on
        # it would otherwise hold a vehicle at rest for good).
        self._r_body_columns = s.body_radius_m + 0.5 * region.d_rho_m
        self._max_run = region.rho_max_m
        self._previous_offset = 0.0
        self._previous_output = np.zeros(3)
        self._target_world: tuple[float, float] | None = None
        self._viewpoint_world: tuple[float, float] | None = None
        """Where the vehicle goes to see past what blocks it (world), or None (_route_to_viewpoint)."""
        self._exploring = False
        """Going from viewpoint to viewpoint: one lost on the way is replaced without a search first."""
        self._progress_from: tuple[float, float] | None = None
        """Where (odometry) the vehicle was when it last got progress_m further while the command was
        not open, or None (_note_progress)."""
        self._still_s = 0.0
        """How long since then (a way known or not)."""
        self._stuck_s = 0.0
        """How much of that a way was followed."""
        self._dt_s = 0.0
        self._moving_world: float | None = None
        """The direction the vehicle last moved in (odometry frame, rad), while it did; None once at rest."""
        self._search: float | None = None
        """Where a way might be while none is known (H, rad), or None: where the look turns to search."""
        self.look = Look(LookSettings(
            rate_radps=s.look_rate_radps, gain_per_s=s.look_gain_per_s,
            max_deg=s.look_max_deg, deadband_deg=s.look_deadband_deg, release_deg=s.look_release_deg,
            search_max_deg=s.look_search_max_deg, dwell_s=s.look_dwell_s,
            lead_overshoot_deg=s.look_lead_overshoot_deg))

    def reset(self) -> None:
        self._moving_world = None
        self._previous_offset = 0.0
        self._previous_output[:] = 0.0
        self._forget_the_way()
        self.look.reset()

    # ---------------------------------------------------------------- the map around the vehicle

    def _summarise(self, vz_mps: np.ndarray, ground_distance_m: float) -> int:
        s, m = self.settings, self.map
        reach = self._max_run + self._r_plan
        for c, vz in enumerate(vz_mps):
            travel = vz * s.horizon_s
            self._slices[c, 0] = min(0.0, travel) - s.body_half_height_m - s.vertical_margin_m
            self._slices[c, 1] = max(0.0, travel) + s.body_half_height_m + s.vertical_margin_m
            # Knowledge is asked at the current height only: the camera never sees right above or
            # below the body, and a climb's path through known obstacles is judged by occupancy.
            self._slices[c, 2] = -self._known_half_m
            self._slices[c, 3] = self._known_half_m
            self._slices[c, 4] = travel - s.body_half_height_m - s.vertical_margin_m
            self._slices[c, 5] = travel + s.body_half_height_m + s.vertical_margin_m
            self._slices[c, 6] = travel - self._known_half_m
            self._slices[c, 7] = travel + self._known_half_m
            # A climb in place passes through what lies beyond the body's top (or bottom) up to the end.
            above = travel < 0.0
            edge = s.body_half_height_m
            self._slices[c, 8] = travel - edge - s.vertical_margin_m if above else edge + 1e-6
            self._slices[c, 9] = -edge - 1e-6 if above else travel + edge + s.vertical_margin_m
            if travel == 0.0:
                self._slices[c, 8], self._slices[c, 9] = math.inf, -math.inf  # no vertical motion
        floor_z = ground_distance_m - s.floor_margin_m if math.isfinite(ground_distance_m) else math.inf
        return int(ak.column_summary(m.prob, m.known, m.pose, reach, self._slices, floor_z, -math.inf, s.p_min,
                                     s.known_min, m.ring_rho, self._ring_half, m.sector_cos, m.sector_sin,
                                     m.layer_z, self._columns))

    def _world_from_h(self, x: float, y: float) -> tuple[float, float]:
        ox, oy, yaw = self.map.odometry
        c, sn = math.cos(yaw), math.sin(yaw)
        return ox + c * x - sn * y, oy + sn * x + c * y

    def _h_from_world(self, x: float, y: float) -> tuple[float, float]:
        ox, oy, yaw = self.map.odometry
        c, sn = math.cos(yaw), math.sin(yaw)
        dx, dy = x - ox, y - oy
        return c * dx + sn * dy, -sn * dx + c * dy

    def _way(self, count: int, heading: float) -> tuple[float, bool]:
        """(direction of the way toward the operator's goal, whether one exists through seen-free space).

        Where none does, the vehicle holds and the look searches. With `viewpoints` on, where the plan
        through unknown space too has a way, the way leads to a viewpoint instead: the nearest
        seen-free place, with room around it, from which the first unknown space on that plan is in
        sight and in the camera's range (a gap round a wall's end, behind the wall from where the
        vehicle stopped). It goes there through seen-free space like any way, and searches once
        there; without the look (which turns the camera to it) the vehicle only searches.
        """
        s = self.settings
        goal_x, goal_y = s.goal_distance_m * math.cos(heading), s.goal_distance_m * math.sin(heading)
        prev = self._h_from_world(*self._target_world) if self._target_world is not None else (math.nan, math.nan)
        self._note_progress()
        out = self._plan(count, goal_x, goal_y, prev, unknown_blocks=True)
        found = out[0] >= 0.5 and not (out[3] == 0.0 and out[4] == 0.0)
        if found:
            self._stuck_s += self._dt_s
            if self._stuck_s >= 2.0 * s.stuck_after_s:
                self._stuck_s = 0.0  # held and searched as long as it was followed: tried again
        if found and self._stuck_s < s.stuck_after_s:
            self._search = None
            self._forget_viewpoint()
            self._target_world = self._world_from_h(float(out[1]), float(out[2]))
            return math.atan2(out[4], out[3]), True
        self._target_world = None
        unknown = self._unknown_on_the_way(count, goal_x, goal_y) if self.look.enabled else None
        self._search = None if unknown is None else math.atan2(unknown[1], unknown[0])
        route = self._route_to_viewpoint(count, unknown) if s.viewpoints else None
        if route is None:
            return heading, False
        return math.atan2(route[1], route[0]), True

    def _route_to_viewpoint(self, count: int, unknown: tuple[float, float] | None) -> tuple[float, float] | None:
        """The lookahead point (H) of the seen-free path to the viewpoint, or None: the vehicle waits
        (and searches) where it is.

        A viewpoint, once chosen, is kept until reached or no longer reachable with room around it (chosen
        afresh each step it followed the plan's unknown cell about and the vehicle dithered). Inside
        the planning margin of an obstacle the vehicle goes to the nearest place with room around it
        first, before any search: beside it, that close, is what the camera cannot see (too near, out
        of the view), and held still there the estimate's drift carried the body onto it unseen (a
        zig-zag's gap, 20 s of search, a collision); but only once it has got no further for
        `retreat_after_s` (a way that flickers at the edge of the plan, in a passage, is followed
        through: retreating at each flicker, the vehicle shuttled in a gap for 10 s, drifting onto its
        edge; and timed from the last way known rather than the last progress, a way found for a frame
        now and then kept a vehicle searching 20 s beside a wall's end, unseen, until its memory had
        drifted 0.25 m and the way found went through the end). Otherwise a new viewpoint is chosen
        only once the look has searched both sides from here: a turn of the camera is cheaper than a trip.
        """
        s, out = self.settings, self._view_out
        if self._viewpoint_world is not None:
            tx, ty = self._h_from_world(*self._viewpoint_world)
            ak.route_to(self._grid, self._length, self._pred, s.plan_half_cells, s.plan_cell_m, tx, ty, s.lookahead_m,
                        out)
            if out[0] >= 0.5 and math.hypot(out[1], out[2]) >= s.view_arrived_m:
                return float(out[3]), float(out[4])
            self._viewpoint_world = None
            if out[0] >= 0.5:
                self._exploring = False
                return None  # there: search
        if self._still_s >= s.retreat_after_s and self._nearest_gap_m(count) < self._r_plan:
            route = self._go_to_viewpoint(count, (math.nan, math.nan))
            if route is not None:
                return route
            # Room within view_arrived_m (or none reachable): on to what the search asks for. Returning
            # here held a vehicle 0.47 m from a wall's end for 65 s: its room 0.22 m away counted as
            # reached, so the viewpoint past the end was never chosen (the 1.2 m zig-zag, seed 203).
        if unknown is not None and (self._exploring or self.look.searched_around):
            # (A viewpoint lost on the way, its path no longer seen free, is replaced at once.)
            return self._go_to_viewpoint(count, unknown)
        return None

    def _go_to_viewpoint(self, count: int, target: tuple[float, float]) -> tuple[float, float] | None:
        """The lookahead point (H) toward the viewpoint that sees `target` (H), or toward the nearest place
        with room around it for a NaN target; None where it is nearer than view_arrived_m or there is none."""
        s, out = self.settings, self._view_out
        ak.viewpoint(self._columns, count, s.plan_cell_m, s.plan_half_cells, self._grid, self._dist, self._length,
                     self._pred, target[0], target[1], self._standoff + s.view_extra_m, s.view_range_m, s.lookahead_m,
                     out)
        if out[0] < 0.5 or math.hypot(out[1], out[2]) < s.view_arrived_m:
            return None
        self._viewpoint_world = self._world_from_h(float(out[1]), float(out[2]))
        self._exploring = not math.isnan(target[0])
        return float(out[3]), float(out[4])

    def _note_progress(self) -> None:
        """Each step the operator's direction is not open: has the vehicle got progress_m further (by its
        odometry) since the last time it had? Then both clocks start again. A way followed for
        stuck_after_s without that is no way for as long again (_way): one the plan finds but the motion
        rules will not fly (the body stopped a few centimetres short of an edge, the active term pushing
        it back; met with an interim planner) held a vehicle in a gap's mouth for 30 s with the camera
        ahead, never searching, while the estimate's drift carried it 0.6 m sideways onto the wall
        beside it, unseen."""
        x, y = float(self.map.odometry[0]), float(self.map.odometry[1])
        if self._progress_from is None or math.hypot(x - self._progress_from[0],
                                                     y - self._progress_from[1]) >= self.settings.progress_m:
            self._progress_from, self._still_s, self._stuck_s = (x, y), 0.0, 0.0
        else:
            self._still_s += self._dt_s

    def _forget_the_way(self) -> None:
        """No way is asked for (the command open, none given, a reset): no target, no viewpoint, and
        progress is measured afresh from the next time one is."""
        self._target_world = None
        self._forget_viewpoint()
        self._progress_from = None

    def _forget_viewpoint(self) -> None:
        """A way is known, or none is asked for: no viewpoint."""
        self._viewpoint_world = None
        self._exploring = False

    def _occupied_here(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y (H) and half-diagonal of this step's columns occupied at the current height (slice 0)."""
        cols = self._columns[:count]
        occupied = (cols[:, ak.C_OCC].astype(np.int64) & 1) != 0
        return cols[occupied, ak.C_X], cols[occupied, ak.C_Y], cols[occupied, ak.C_HALF]

    def _nearest_gap_m(self, count: int) -> float:
        """The least distance from the vehicle to an occupied column (slice 0) less its half-diagonal."""
        x, y, half = self._occupied_here(count)
        gaps = np.hypot(x, y) - half
        return float(gaps.min()) if gaps.size else math.inf

    def _direction_index(self, angle_h: float) -> int:
        """The candidate direction nearest `angle_h` (H, rad)."""
        return int(np.argmin(np.abs(_wrap(self._directions - angle_h))))

    def _plan(self, count: int, goal_x: float, goal_y: float, previous: tuple[float, float],
              unknown_blocks: bool) -> np.ndarray:
        """ak.plan over this step's columns toward the goal (H), into the one output buffer: the seen-free
        way (unknown_blocks) or the optimistic one through unknown space too (where to look), each on
        its own raster."""
        s = self.settings
        grid, factor, dist, length, pred = (
            (self._grid, self._factor, self._dist, self._length, self._pred) if unknown_blocks else
            (self._grid_optimistic, self._factor_optimistic, self._dist_optimistic, self._length_optimistic,
             self._pred_optimistic))
        ak.plan(self._columns, count, s.plan_cell_m, s.plan_half_cells, self._r_hard, self._r_plan + s.plan_soft_m,
                s.soft_cost, s.unknown_cost, goal_x, goal_y, previous[0], previous[1], s.keep_m, s.kappa, s.min_gain_m,
                s.soft_gain_m, s.lookahead_m, self._standoff, unknown_blocks, s.hope_behind_m, grid, factor, dist,
                length, pred, self._heap_cost, self._heap_node, self._plan_out)
        return self._plan_out

    def _unknown_on_the_way(self, count: int, goal_x: float, goal_y: float) -> tuple[float, float] | None:
        """Where a way might be (the plan through unknown space too, toward its first unknown cell), in H.

        A forward camera sees nothing of the space beside the vehicle: where no way through seen-free
        space exists, the look turns the camera toward where one might be (occupancy/look.py), or the
        vehicle goes where it can see it (the viewpoint), then the way planner takes over again. None
        where no such plan exists either.
        """
        out = self._plan(count, goal_x, goal_y, (math.nan, math.nan), unknown_blocks=False)
        if out[0] < 0.5 or (out[3] == 0.0 and out[4] == 0.0):
            return None
        # Toward the first space on that path not seen free: what the camera must see before moving.
        # (The path's first step may lead away from it: backing off a wall before sliding along it.)
        if math.isfinite(out[6]):
            return float(out[6]), float(out[7])
        return float(out[3]), float(out[4])

    # ---------------------------------------------------------------- (21)

    def _passive(self, command: np.ndarray, ground_distance_m: float) -> tuple[np.ndarray, dict[str, float]]:
        s = self.settings
        speed = math.hypot(command[0], command[1])
        heading = math.atan2(command[1], command[0]) if speed > 0.0 else 0.0
        vz = np.clip(command[2] + self._climbs, -s.max_speed_z_mps, s.max_speed_z_mps)
        count = self._summarise(vz, ground_distance_m)
        r_squeeze = self._opening_gate(heading)
        if (self._passable is not None and s.opening_edges_measured and self._passable.age_s <= s.opening_fresh_s
                and abs(float(vz[0])) * s.horizon_s <= self.map.settings.openings.band_m - s.body_half_height_m
                - s.vertical_margin_m):
            count = self._edges_measured(count, self._passable)
        # A climb is done within speed * (horizon + latency) along the path (a slower candidate
        # finishes sooner): what the body reaches later is in the way only at the end height.
        self._climb_run[:] = np.where(vz == 0.0, 0.0, speed * (s.horizon_s + s.latency_s))
        ak.sweep(self._columns, count, self._dir_cos, self._dir_sin, self._r_plan, self._r_hard, r_squeeze,
                 s.centre_line_m, s.body_radius_m, self._flank_cos, self._r_front, self._r_body_columns,
                 self._standoff, self._view_cos, self._max_run, self._climb_run, self._standoff + s.climb_unseen_m,
                 self._l_free, self._l_end, self._l_known, self._l_squeeze)
        # The operator's direction is followed while obstacles let it be flown at the commanded speed;
        # otherwise the way the plan found (through space seen free) becomes the reference.
        command_dir = self._direction_index(heading)
        command_open = self._l_free[command_dir, 0] >= s.open_run_m
        if speed > 0.0 and not command_open:
            way, open_way = self._way(count, heading)
        else:
            way, open_way = heading, True
            self._forget_the_way()
        # A vertical speed takes the body's top (or bottom) into what is over (or under) it now, whatever
        # the horizontal motion: moving away from a beam just passed over does not make a descent
        # into it safe (the camera never saw the beam's far side; that one did touch).
        vertical_clear = self._vertical_clear(count)
        if not open_way:
            through = self._on_through(count, speed, heading, float(vz[0]) if vertical_clear[0] else 0.0)
            if through is not None:
                return through
        # Candidates: direction d, scale, climb c (plus stops for each climb).
        offsets = _wrap(self._directions - heading)
        allowed_dir = np.abs(offsets) <= math.radians(s.max_deflection_deg) + 1e-9
        run = np.minimum(self._l_free, self._l_known)  # (n_dir, n_slices)
        cap = stopping_speed(run, s.latency_s, s.brake_mps2)
        # Each scale of the operator's speed, but never faster than the vehicle can stop from.
        # Through a passage narrower than the planning clearance (one the body passes with the squeeze
        # margin): at squeeze_mps, slowing down to it before entering.
        cap = np.minimum(cap, np.maximum(stopping_speed(self._l_squeeze, s.latency_s, s.brake_mps2), s.squeeze_mps))
        if self._hold is not None:
            cap = self._held_off(cap, self._hold)
        speeds = np.minimum(speed * self._scales[None, :, None], cap[:, None, :])  # (n_dir, n_scales, n_slices)
        feasible = (speeds > 1e-3) & allowed_dir[:, None, None] & vertical_clear[None, None, :]
        if math.hypot(self._previous_output[0], self._previous_output[1]) < s.start_speed_mps:
            feasible &= (run >= s.start_run_m)[:, None, :]
        ref = np.where(np.arange(len(self._climbs)) == 0, way, heading)  # the plan is for the current height
        dev = np.abs(_wrap(self._directions[:, None] - ref[None, :]))  # (n_dir, n_slices)
        other_side = (offsets * self._previous_offset < 0.0)[:, None]
        cost = (s.w_psi * dev[:, None, :] + s.w_cmd * np.abs(offsets)[:, None, None]
                + s.w_z * np.abs(self._climbs)[None, None, :] + s.w_rho * (1.0 - speeds / max(speed, 1e-9))
                + s.w_switch * (np.abs(offsets - self._previous_offset)[:, None] * other_side)[:, :, None])
        cost = np.where(feasible, cost, np.inf)
        # Stopping horizontally: with each vertical speed whose slice is clear around the vehicle, or
        # holding height (always possible; it costs the change of the operator's vertical speed).
        # Where no way exists at this height, stopping is the right answer and costs less than a slide
        # that leads nowhere; climbing (or descending) in place costs less again where the operator's
        # direction is open at the height it leads to: then the vehicle goes over or under.
        stop_base = s.w_rho if open_way else s.w_rho_blocked
        stop_vz = np.append(vz, 0.0)
        # Only an obstacle at this height makes a climb worth it (not this height's lack of knowledge:
        # the camera sees no more from higher up), and only toward a way open up there.
        needed = stop_distance(speed, s.latency_s, s.brake_mps2)
        here = self._l_free[command_dir, 0]
        # The gain is judged on one measure: l_end (obstacles at one height only) at the height the climb
        # leads to against l_end here. l_free here is also cut by the narrow-passage and one-sided
        # squeeze rules, which l_end does not apply: against it, every height "opened" the way where a
        # passage looked narrow, and a vehicle between two pillars bobbed up and down in place for good.
        here_end = max(here, self._l_end[command_dir, 0])
        opens = (self._l_end[command_dir] >= max(needed, here_end + s.climb_gain_m)) & (here < needed)
        # ...judged by what the camera sees there now: turned away (the look), the wall's memory fades
        # and its unseen upper part would pass for open (a climb in place, into a ceiling never seen).
        # Not while searching either: each pass of the camera across the wall would climb a step more,
        # up through a ceiling never seen.
        opens &= math.cos(heading) >= self._view_cos and self.look.kind != "search"
        climb_cost = (np.where(opens, s.w_rho_blocked * s.climb_in_place_factor, stop_base)
                      + s.w_z * np.abs(self._climbs))
        climb_cost[0] = stop_base
        stop_cost = np.append(np.where(vertical_clear, climb_cost, np.inf),
                              stop_base + s.w_z * abs(command[2]))
        best_flat = int(np.argmin(cost))
        best_stop = int(np.argmin(stop_cost))
        # The direction of motion (the way, or the command where it is open) is limited by space not
        # seen free rather than by an obstacle: where the camera should look (occupancy/look.py).
        way_dir = self._direction_index(way)
        known_way = self._l_known[way_dir, 0]
        unknown_ahead = known_way < self._l_free[way_dir, 0] and float(
            stopping_speed(np.array(known_way), s.latency_s, s.brake_mps2)) < 0.9 * speed
        info = {"way": wrap(way - heading), "blocked": 0.0 if open_way else 1.0,
                "unknown_ahead": 1.0 if unknown_ahead else 0.0, "way_h": way}
        if cost.flat[best_flat] < stop_cost[best_stop]:
            d, sc, c = np.unravel_index(best_flat, cost.shape)
            v = float(speeds[d, sc, c])
            out = np.array([v * self._dir_cos[d], v * self._dir_sin[d], vz[c]])
            self._previous_offset = float(offsets[d])
            info.update(offset=float(offsets[d]), scale=v / max(speed, 1e-9), climb=float(self._climbs[c]),
                        free=float(self._l_free[d, c]), known=float(self._l_known[d, c]))
            return out, info
        self._previous_offset = 0.0
        climb = float(stop_vz[best_stop] - command[2])
        info.update(offset=0.0, scale=0.0, climb=climb, free=0.0, known=0.0)
        return np.array([0.0, 0.0, float(stop_vz[best_stop])]), info

    def _opening_gate(self, heading: float) -> float:
        """The squeeze radius for this step, after the nearest opening in the way: a passable one
        (opening_pass_m) within opening_ahead_m and opening_cone_deg of the command, or within
        opening_near_m, lets the rule that goes on through apply from its mouth; a refused one the
        command leads into (not one it passes by, a side door along a corridor) makes nothing squeezed
        (the squeeze radius is the planning radius) and holds the motion toward it off (self._hold)."""
        s = self.settings
        if not s.opening_gate:
            return self._r_squeeze
        nearest, nearest_m = None, math.inf
        cone = math.radians(s.opening_cone_deg)
        for opening in self.map.openings_h():
            distance = math.hypot(opening.x_m, opening.y_m)
            if opening.width_m >= s.opening_pass_m:
                in_the_way = distance < s.opening_near_m or (
                    opening.x_m > 0.0 and distance < s.opening_ahead_m
                    and abs(wrap(math.atan2(opening.y_m, opening.x_m) - heading)) < cone)
            else:
                in_the_way = opening.crossed_by(heading, s.body_radius_m, s.opening_ahead_m)
            if in_the_way and distance < nearest_m:
                nearest, nearest_m = opening, distance
        if nearest is None:
            return self._r_squeeze
        self._in_the_way = nearest
        if nearest.width_m >= s.opening_pass_m:
            self._mouth_m, self._passable = s.opening_mouth_m, nearest
            return self._r_squeeze
        room = nearest_m - (self._span_per_width * nearest.width_m + s.opening_hold_extra_m)
        self._hold = (nearest.x_m, nearest.y_m, room)
        return self._r_plan

    def _edges_measured(self, count: int, opening: OpeningH) -> int:
        """The columns with the opening's measured sides in place of the bins blurred into it (at the
        current height, slice 0, which the measurement's height band covers): occupied bits of slice 0
        cleared within opening_blur_m inside each side, near its wall; the sides themselves added as
        columns without extent, at the end measured and along the wall's depth. Returns the new count."""
        s, cols = self.settings, self._columns
        dx, dy = cols[:count, ak.C_X] - opening.x_m, cols[:count, ak.C_Y] - opening.y_m
        along = np.abs(dx * opening.axis_x + dy * opening.axis_y)
        across = np.abs(-dx * opening.axis_y + dy * opening.axis_x)
        half = 0.5 * opening.width_m
        blurred = (across < s.opening_depth_m) & (along < half) & (along >= half - s.opening_blur_m)
        for field in (ak.C_OCC, ak.C_OCC_END):
            bits = cols[:count, field].astype(np.int64)
            cols[:count, field] = np.where(blurred, bits & ~1, bits)
        for side in (-1.0, 1.0):
            ex, ey = opening.x_m + side * half * opening.axis_x, opening.y_m + side * half * opening.axis_y
            for depth in _END_DEPTHS_M:
                cols[count] = 0.0
                cols[count, ak.C_X], cols[count, ak.C_Y] = ex - depth * opening.axis_y, ey + depth * opening.axis_x
                cols[count, ak.C_OCC] = cols[count, ak.C_OCC_END] = 1.0
                count += 1
        return count

    def _held_off(self, cap: np.ndarray, hold: tuple[float, float, float]) -> np.ndarray:
        """Speed caps (n_dir, n_slices) with each direction's motion toward the refused opening (its centre
        in H and the room left toward it: `hold`) limited so the vehicle can stop where the camera still
        spans it; sideways and away are not limited."""
        s = self.settings
        x, y, room = hold
        toward = (self._dir_cos * x + self._dir_sin * y) / max(math.hypot(x, y), 1e-9)
        limit = float(stopping_speed(np.array(max(room, 0.0)), s.latency_s, s.brake_mps2))
        held = np.minimum(cap, (limit / np.maximum(toward, 1e-3))[:, None])
        return np.where((toward > 0.0)[:, None], held, cap)

    def _on_through(self, count: int, speed: float, heading: float,
                    vz: float) -> tuple[np.ndarray, dict[str, float]] | None:
        """Inside a passage (occupied columns beside the body on both sides of the way it was moving), no
        way known: on through along that way, steered toward the middle between the two sides, at
        squeeze_mps at most, as far as the space seen free allows and every occupied column held off
        at the hard margin (as for a vehicle already inside a planning margin). Stopped there to
        search (the planner's raster resolves no way with centimetres to spare, or the sides' memory
        came a little near), the vehicle waited beside edges the camera cannot see, inside its blind
        range, while the estimate's drift carried their memory off the real ones, then went on and
        touched one (the 1.2 m zig-zag, sessions 8-10: sim.scenarios memory). Not against the
        operator: only while the operator's direction (`heading`, H) is within 90 degrees of that way
        (one who turns back backs out by the usual rules). None where the rule does not apply."""
        s = self.settings
        if self._moving_world is None:
            return None
        psi = wrap(self._moving_world - float(self.map.odometry[2]))
        if abs(wrap(psi - heading)) > 0.5 * math.pi:
            return None
        c, sn = math.cos(psi), math.sin(psi)
        x, y, half = self._occupied_here(count)
        a, lateral = x * c + y * sn, -x * sn + y * c
        beside = ((a >= -(s.body_radius_m + half)) & (a <= s.body_radius_m + half + self._mouth_m)
                  & (np.abs(lateral) - half < self._r_plan))
        plus, minus = beside & (lateral > 0.0), beside & (lateral < 0.0)
        if not (plus.any() and minus.any()):
            return None
        room_plus = float(np.min(lateral[plus] - half[plus]))
        room_minus = float(np.min(-lateral[minus] - half[minus]))
        direction = wrap(psi + math.atan2(0.5 * (room_plus - room_minus), s.lookahead_m))
        c, sn = math.cos(direction), math.sin(direction)
        a, lateral = x * c + y * sn, -x * sn + y * c
        # Everything held off at the hard radius, as for a vehicle already inside a margin (held off at
        # the planning radius, what stands ahead of a gap's far corner stopped a vehicle in it again).
        reach = self._r_hard + half
        touching = (np.abs(lateral) < reach) & (a > 0.0)
        contact = np.where(touching, a - np.sqrt(np.maximum(reach ** 2 - lateral ** 2, 0.0)), np.inf)
        d = self._direction_index(direction)
        run = min(float(np.min(np.maximum(contact, 0.0), initial=self._max_run)), float(self._l_known[d, 0]))
        if run < s.progress_m:
            return None
        v = min(speed, s.squeeze_mps, float(stopping_speed(np.array(run), s.latency_s, s.brake_mps2)))
        offset = wrap(direction - heading)  # reported as the chosen direction and the way, both
        info = {"way": offset, "blocked": 0.0, "unknown_ahead": 0.0, "way_h": direction, "offset": offset,
                "scale": v / max(speed, 1e-9), "climb": 0.0, "free": run, "known": float(self._l_known[d, 0])}
        return np.array([v * c, v * sn, vz]), info

    def _vertical_clear(self, count: int) -> np.ndarray:
        """Per slice: nothing occupied within the hard radius that a climb in place would rise (or sink)
        into beyond the body: a climb away from an obstacle under (or over) the body is allowed."""
        cols = self._columns[:count]
        near = np.hypot(cols[:, ak.C_X], cols[:, ak.C_Y]) < self._r_hard + cols[:, ak.C_HALF]
        bits = cols[near, ak.C_OCC_VERT].astype(np.int64)
        return np.array([not np.any(bits & (1 << c)) for c in range(len(self._climbs))])

    # ---------------------------------------------------------------- one step

    def step(self, command: OperatorCommand, dt_s: float, ground_distance_m: float = math.inf) -> AvoidanceResult:
        """One avoidance step for the operator's command; dt_s since the previous step (rate limit);
        ground_distance_m (estimated) tells the floor apart from obstacles."""
        s, m = self.settings, self.map
        wanted = np.asarray(command.velocity_h_mps, dtype=np.float64)
        if not np.all(np.isfinite(wanted)) or not math.isfinite(command.yaw_rate_radps):
            raise ValueError(f"operator command must be finite: {command}")
        if math.isnan(ground_distance_m):
            ground_distance_m = math.inf
        # The command is in the operator's frame: into H by the look's offset (0 with the look off).
        self._dt_s = max(dt_s, 0.0)
        self.look.begin_step(m.odometry[2], command.yaw_rate_radps, dt_s)
        wanted[0], wanted[1] = self.look.to_h(wanted[0], wanted[1])
        info = {"offset": 0.0, "scale": 0.0, "climb": 0.0, "way": 0.0, "blocked": 0.0, "free": 0.0, "known": 0.0,
                "unknown_ahead": 0.0}
        self._search = None
        # This step's opening state (_opening_gate sets it where there is a command to judge).
        self._mouth_m, self._hold, self._in_the_way, self._passable = 0.0, None, None, None
        if math.hypot(wanted[0], wanted[1]) > s.min_command_mps or abs(wanted[2]) > s.min_command_mps:
            passive, info = self._passive(wanted, ground_distance_m)
            if self.look.turning_to_lead():
                passive[:2] = 0.0  # first see where the operator wants to go, then go
        else:
            passive = np.zeros(3)
            self._previous_offset = 0.0
            self._forget_the_way()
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
        if math.hypot(passive[0], passive[1]) >= s.start_speed_mps:
            self._moving_world = float(m.odometry[2]) + math.atan2(passive[1], passive[0])
        elif math.hypot(out[0], out[1]) < s.start_speed_mps:
            self._moving_world = None
        moving = math.hypot(wanted[0], wanted[1]) > s.min_command_mps
        stopped = passive[0] == passive[1] == 0.0 and info["climb"] == 0.0  # climbing over is a way
        command_h = math.atan2(wanted[1], wanted[0])
        self.look.decide(moving, command_h, info.get("way_h", command_h), bool(info["unknown_ahead"]), stopped,
                         bool(info["blocked"]), self._search)
        yaw_rate = self.look.yaw_rate(command.yaw_rate_radps)
        return AvoidanceResult((float(out[0]), float(out[1]), float(out[2])), yaw_rate,
                               (float(passive[0]), float(passive[1]), float(passive[2])),
                               (float(active[0]), float(active[1])), info["offset"], info["scale"], info["climb"],
                               info["way"], bool(info["blocked"]), info["free"], info["known"],
                               int(self._l_free.size * len(self._scales) + len(self._climbs)),
                               self.look.offset_rad, self.look.kind, *self._opening_report())

    def _opening_report(self) -> tuple[float, bool]:
        opening = self._in_the_way
        if opening is None:
            return math.nan, False
        return opening.width_m, self._hold is not None


def warm_up() -> None:
    """Compile (or load from numba's cache) the avoidance kernels before the daemon reports ready: one
    step with a command over a map with an obstacle ahead and seen free space."""
    obstacle_map = ObstacleMap()
    obstacle_map.prob[obstacle_map.region.index_of(np.array([0.8, 0.0, 0.0]))] = 0.9
    obstacle_map.known[:] = 1.0
    Avoidance(obstacle_map).step(OperatorCommand((0.3, 0.0, 0.0), 0.0), 0.033, 1.0)
