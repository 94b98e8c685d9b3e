"""What users rely on, flown in closed loop through rendered depth frames (sim/avoidance_run.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from occupancy.avoidance import AvoidanceSettings, OperatorCommand
from occupancy.map import BofSettings
from occupancy.registration import RegistrationSettings
from sim.avoidance_run import constant, fly
from sim.depth_camera import Box, World, staircase_wall, wall_ahead

RESTRICTED_RHO_M = 0.40
"""What these flights must keep between the vehicle's centre and every box: the body (0.35 m) and 5 cm.
The avoidance plans with 0.45 m plus each bin's extent; closer than that it only moves away."""
HARD_RHO_M = 0.38
"""What a flight that starts closer than the planning margin (a box beside the path) must keep: the
body and 3 cm (hard_margin_m, 6 cm from bins inflated by their half-diagonal, less how a surface
falls inside its bin)."""


CEILING = Box((-20.0, -20.0, -2.8), (20.0, 20.0, -2.6))
"""A room's ceiling at 2.6 m: without one, a vehicle that found no way round a wall may climb over it."""


def test_a_wall_ahead_stops_the_vehicle_before_it_enters_s_r():
    # 30 s: long after the wall, too close for the camera to see, would have faded from memory; the
    # look turns the camera away to search for a way meanwhile (10 m of wall: none within reach)
    flight = fly(World((wall_ahead(2.0, (-2.6, 0.0)), CEILING)), constant((0.5, 0.0, 0.0)), 30.0)
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M  # however long the operator pushes
    last = flight.position_ned_m[flight.t_s > 10.0, 0]
    assert last.max() - last.min() < 0.15  # it stopped: no creeping towards the wall
    assert flight.position_ned_m[-1][0] > 0.8  # it did fly towards the wall first


def test_a_wall_at_an_angle_makes_the_command_slide_along_it():
    flight = fly(World(staircase_wall((1.5, -2.0), math.radians(45), 6.0)), constant((0.5, 0.0, 0.0)), 8.0)
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M
    end = flight.position_ned_m[-1]
    assert end[0] > 2.5 and end[1] > 0.5  # moved along the wall's direction (45 degrees)


def test_a_gap_wider_than_the_robot_is_passed():
    gap = World((Box((2.0, -5.0, -3.0), (2.2, -0.75, 0.0)), Box((2.0, 0.75, -3.0), (2.2, 5.0, 0.0))))
    flight = fly(gap, constant((0.5, 0.0, 0.0)), 10.0)
    assert flight.position_ned_m[-1][0] > 2.3  # through the wall line
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M


def test_an_obstacle_out_of_view_after_a_90_degree_turn_is_still_avoided():
    pillar = World((Box((1.4, -0.2, -3.0), (1.8, 0.2, 0.0)),))

    def command(t, position, yaw):
        if t < 2.0:
            return OperatorCommand((0.0, 0.0, 0.0), 0.0)  # look at the pillar
        if t < 2.0 + (math.pi / 2) / 0.8:
            return OperatorCommand((0.0, 0.0, 0.0), -0.8)  # turn left: the pillar leaves the view
        return OperatorCommand((0.0, 0.5, 0.0), 0.0)  # sideways (right in H) = towards the pillar

    # The look off: the memory alone must hold (with it, the camera turns back toward the strafe).
    flight = fly(pillar, command, 10.0, avoid=AvoidanceSettings(look_rate_radps=0.0))
    assert math.degrees(flight.yaw_rad[-1]) == pytest.approx(-90.0, abs=2.0)
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M


def test_a_beam_across_the_path_is_passed_over_or_under():
    beam = World((Box((2.0, -5.0, -1.15), (2.2, 5.0, -0.85)),))  # at the flight height of 1 m
    flight = fly(beam, constant((0.5, 0.0, 0.0)), 10.0)
    assert flight.position_ned_m[-1][0] > 2.6
    heights = -flight.position_ned_m[:, 2]
    assert heights.max() > 1.3 or heights.min() < 0.6
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M


def speckle(rng, fraction=0.1, frames=60):
    """Noise-only frames for the first `frames`: `fraction` of the pixels at random depths, the rest invalid."""

    def override(n, depth):
        if n >= frames:
            return depth
        frame = np.zeros_like(depth)
        mask = rng.random(depth.shape) < fraction
        frame[mask] = rng.integers(300, 4000, size=int(mask.sum()))
        return frame

    return override


def test_noise_only_frames_leave_no_phantom_obstacle_once_the_scene_is_seen():
    room = World((wall_ahead(3.0),))
    flight = fly(room, constant((0.0, 0.0, 0.0)), 4.0, frame_override=speckle(np.random.default_rng(3)))
    occupied = flight.obstacle_map.occupancy_h(0.5)
    assert len(occupied) > 0 and occupied[:, 0].min() > 2.7  # only the wall at 3 m is left
    assert flight.obstacle_map.collision_probability() < 0.01


def test_false_alarms_nobody_can_clear_still_decay_beyond_the_blind_range():
    # Nothing in range returns depth, so the phantoms are never seen free: the survival probability
    # alone must let them fade. In front of the camera within its blind range nothing decays, by
    # design (an obstacle the vehicle stopped at must not be forgotten): those are kept.
    flight = fly(World((), floor_z_m=None), constant((0.0, 0.0, 0.0)), 12.0,
                 frame_override=speckle(np.random.default_rng(4)))
    occupied = flight.obstacle_map.occupancy_h(0.5)
    blind = flight.obstacle_map._blind_rho  # noqa: SLF001
    assert not np.any(np.hypot(occupied[:, 0], occupied[:, 1]) > blind + 0.1)
    assert not np.any(occupied[:, 0] < 0.0)  # beside and behind, phantoms fade too


def test_drift_into_an_obstacle_is_pushed_back_by_the_active_term():
    # No command; the estimate claims 8 cm/s towards the wall while the vehicle hovers still. Without
    # registration the map drifts the wall onto the vehicle (as it does wherever the camera sees nothing
    # to register against): the active term pushes it away.
    unregistered = replace(BofSettings(), registration=RegistrationSettings(enabled=False))
    flight = fly(World((wall_ahead(0.8),)), constant((0.0, 0.0, 0.0)), 8.0, velocity_bias_h_mps=(0.08, 0.0, 0.0),
                 bof=unregistered)
    assert any(r.active_h_mps[0] < 0.0 for r in flight.results)
    assert all(r.passive_h_mps == (0.0, 0.0, 0.0) for r in flight.results)
    assert flight.position_ned_m[:, 0].min() < -0.1  # moved away from the wall


def test_drift_toward_a_wall_in_view_is_registered_out_and_the_vehicle_stays():
    # The same drift with the wall in view: registration holds the map on the wall, nothing moves.
    flight = fly(World((wall_ahead(0.8),)), constant((0.0, 0.0, 0.0)), 8.0, velocity_bias_h_mps=(0.08, 0.0, 0.0))
    assert np.abs(flight.position_ned_m[:, 0] - flight.position_ned_m[0, 0]).max() < 0.02
    assert flight.obstacle_map.registration is not None and flight.obstacle_map.registration.corrected_m > 0.5


def test_no_command_and_nothing_near_gives_exactly_zero():
    flight = fly(World((wall_ahead(2.5),)), constant((0.0, 0.0, 0.0)), 3.0)
    assert {r.velocity_h_mps for r in flight.results} == {(0.0, 0.0, 0.0)}


def test_flying_low_over_the_floor_is_not_stopped_by_it():
    flight = fly(World(()), constant((0.5, 0.0, 0.0)), 6.0, start_ned_m=(0.0, 0.0, -0.4))
    assert flight.position_ned_m[-1][0] > 2.5
    assert flight.obstacle_map.collision_probability() < 0.05


def test_the_yaw_rate_passes_through():
    # With the look off, always; with it on, wherever it has nothing to look for (open space ahead).
    flight = fly(World((wall_ahead(1.2),)), constant((0.5, 0.0, 0.0), 0.3), 2.0,
                 avoid=AvoidanceSettings(look_rate_radps=0.0))
    assert all(r.yaw_rate_radps == 0.3 for r in flight.results)
    flight = fly(World(()), constant((0.5, 0.0, 0.0), 0.3), 2.0)
    assert all(r.yaw_rate_radps == 0.3 and r.look == "" for r in flight.results)


def test_output_respects_speed_and_acceleration_limits():
    flight = fly(World(()), constant((3.0, 0.0, 2.0)), 3.0)
    velocities = np.array([r.velocity_h_mps for r in flight.results])
    assert np.max(np.hypot(velocities[:, 0], velocities[:, 1])) <= 1.0 + 1e-9
    assert np.max(np.abs(velocities[:, 2])) <= 0.5 + 1e-9
    steps = np.linalg.norm(np.diff(velocities, axis=0), axis=1)
    assert steps.max() <= 3.0 / 30.0 + 1e-9


def test_blocked_with_no_way_seen_it_turns_to_look_toward_where_a_way_might_be():
    # A wall ahead ending 0.6 m to the left of the path; what lies past its end was never seen.
    # Climbs are left out: over a wall whose top it cannot see the vehicle would first climb to look
    # over it (and, up where no floor is in range, know nothing: see docs/occupancy.md, Known limits).
    wall = Box((1.2, -0.6, -3.0), (1.3, 5.0, 0.0))
    settings = AvoidanceSettings(climb_offsets_mps=(0.0,))
    # 15 s: the search may look at the closed side first (one side, then the other)
    flight = fly(World((wall,)), constant((0.5, 0.0, 0.0)), 15.0, avoid=settings)
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M
    yaws = np.degrees(flight.yaw_rad)
    assert yaws.min() < -15.0  # it looked left (negative yaw in NED), toward the wall's end
    assert flight.position_ned_m[-1][1] < -0.3 or flight.position_ned_m[-1][0] > 1.4  # and went that way


def test_a_strafe_into_never_seen_space_turns_the_camera_to_lead_and_stops_at_what_it_sees():
    # A wall 1.3 m to the right, never in view: the operator strafes right and keeps pushing.
    wall = World((Box((-3.0, 1.3, -3.0), (3.0, 1.5, 0.0)),))
    flight = fly(wall, constant((0.0, 0.5, 0.0)), 15.0)
    assert flight.clearance_m.min() >= RESTRICTED_RHO_M
    # the camera turned toward the strafe (NED: right); stopped at the wall, it then searches side to side
    assert np.degrees(flight.yaw_rad).max() > 60.0
    assert flight.position_ned_m[-1][1] > 0.3  # and the vehicle went that way, up to what it saw
    assert {r.look for r in flight.results} >= {"lead"}


def test_a_strafe_into_open_space_is_flown_with_the_look_and_refused_without():
    with_look = fly(World(()), constant((0.0, 0.5, 0.0)), 10.0)
    without = fly(World(()), constant((0.0, 0.5, 0.0)), 10.0, avoid=AvoidanceSettings(look_rate_radps=0.0))
    assert with_look.position_ned_m[-1][1] > 3.0  # most of the 5 m asked for
    assert without.position_ned_m[-1][1] < 1.0  # unknown is not free: sideways into never-seen space
    # The operator's frame held: the motion stayed along the operator's right, whatever the yaw (the
    # vehicle waits while the camera turns, then strafes).
    end = with_look.position_ned_m[-1]
    assert math.degrees(math.atan2(end[1], end[0])) == pytest.approx(90.0, abs=3.0)


def doorway(distance_m: float, width_m: float, offset_m: float) -> World:
    """A wall from the floor to 2.6 m, `distance_m` ahead, with a door `width_m` wide (2 m high) centred at offset_m."""
    x0, x1 = distance_m, distance_m + 0.15
    left, right = offset_m - width_m / 2, offset_m + width_m / 2
    return World((Box((x0, -6.0, -2.6), (x1, left, 0.0)), Box((x0, right, -2.6), (x1, 6.0, 0.0)),
                  Box((x0, left, -2.6), (x1, right, -2.0))))


@pytest.mark.parametrize(("width_m", "offset_m"), [(0.9, 0.0), (1.0, 0.15), (1.2, -0.25)])
def test_a_doorway_seen_from_afar_is_open_at_its_real_width_once_near(width_m, offset_m):
    # From 3.2 m a bin spans 0.33 m across; the one holding the door's edge is occupied as a whole, and
    # moving the map copies it into the finer bins nearer by. Looking through the opening (nothing
    # there returns) must clear that, or the door is too narrow to fly through. Each re-centring copies
    # the edge's bins again, by up to half a bin: such a copy may stand in the opening for a few frames,
    # not longer (at the flight's last frame it once did, and the test read that as a smear that stays).
    door = doorway(3.2, width_m, offset_m)
    p_min = AvoidanceSettings().p_min
    in_opening: list[bool] = []  # per frame of the last second: a bin wholly inside the opening occupied
    wall_seen: list[bool] = []

    def look(t_s: float, position: np.ndarray, obstacle_map) -> None:
        if t_s < 3.0:
            return
        occupied = obstacle_map.occupancy_h(p_min)
        y_world = occupied[:, 1] + position[1]
        at_the_wall = np.abs(occupied[:, 0] + position[0] - 3.27) < 0.2
        at_body_height = np.abs(occupied[:, 2]) < 0.3
        region = obstacle_map.region
        half_extent = np.hypot(occupied[:, 0], occupied[:, 1]) * region.d_psi_rad / 2 + region.d_rho_m / 2
        inside = np.abs(y_world - offset_m) < width_m / 2 - half_extent  # the whole bin: not the edge's
        in_opening.append(bool(np.any(at_the_wall & at_body_height & inside)))
        wall_seen.append(bool(at_the_wall.any()))

    flight = fly(door, constant((0.5, 0.0, 0.0)), 4.0, seed=int(width_m * 10), on_map=look)
    x = flight.position_ned_m[-1][0]
    assert 1.0 < 3.2 - x < 1.6  # near the door, not through it
    assert all(wall_seen)  # the wall itself is there
    longest, run = 0, 0
    for occupied_there in in_opening:
        run = run + 1 if occupied_there else 0
        longest = max(longest, run)
    frames = "".join("x" if occupied_there else "." for occupied_there in in_opening)
    assert longest <= 6, f"a bin inside the opening stayed occupied for {longest} frames: {frames}"
    assert sum(in_opening) <= len(in_opening) / 3, frames  # a few frames per re-centring (every 0.6 s here)


def test_a_view_that_returns_nothing_at_all_clears_nothing():
    # A hand over the lens, or a black object filling the view: no block of any column returns, so
    # nothing says the view goes on into open space, and the wall seen before stays.
    def blank_after_2_s(n, depth):
        return depth if n < 60 else np.zeros_like(depth)

    flight = fly(World((wall_ahead(2.0),)), constant((0.0, 0.0, 0.0)), 5.0, frame_override=blank_after_2_s)
    occupied = flight.obstacle_map.occupancy_h(0.5)
    ahead = (np.abs(occupied[:, 0] - 2.1) < 0.2) & (np.abs(occupied[:, 1]) < 0.5) & (np.abs(occupied[:, 2]) < 0.3)
    assert ahead.sum() >= 10


def test_a_view_that_returns_nothing_at_all_makes_nothing_known_free():
    # A surface closer than the minimum range (0.5 m) returns nothing, exactly like open space beyond
    # the reach: without a return lower in the same column (the floor, seen past), a blank block says
    # nothing of what is behind it. Before, every bin from 0.5 to 2 m in view became known free.
    from occupancy.map import ObstacleMap
    obstacle_map = ObstacleMap()
    blank = np.zeros((obstacle_map.camera.height, obstacle_map.camera.width), dtype=np.uint16)
    centres = obstacle_map.region.centres_h()
    beyond_the_body = np.hypot(centres[..., 0], centres[..., 1]) > 0.5  # the body's own space is marked free
    for _ in range(10):
        obstacle_map.update(blank, 0.0, 0.0, 1.0)
    assert obstacle_map.known[beyond_the_body].max() == 0.0
    # The same blank view above a floor that returns (the bottom rows, 3 m off): open space, known.
    floor_seen = blank.copy()
    floor_seen[-24:, :] = 3000
    obstacle_map.update(floor_seen, 0.0, 0.0, 1.0)
    assert obstacle_map.known[beyond_the_body].max() == 1.0


@pytest.mark.parametrize("look_rate_radps", [0.0, AvoidanceSettings().look_rate_radps])
@pytest.mark.parametrize("angle_deg", [-150.0, -120.0])
def test_backing_away_diagonally_does_not_sweep_the_body_into_a_box_never_seen(angle_deg, look_rate_radps):
    # The box stands beside the path flown forward, always out of the camera's view. Backing away at
    # an angle, the centre line runs through the band the body swept (known free), while the body's
    # flank sweeps the box's space: the whole width must be known there.
    box = World((Box((-0.3, -1.3, -3.0), (0.7, -0.5, 0.0)),))
    angle = math.radians(angle_deg)

    def command(t, position, yaw):
        if t < 2.5:
            return OperatorCommand((0.4, 0.0, 0.0), 0.0)
        return OperatorCommand((0.4 * math.cos(angle), 0.4 * math.sin(angle), 0.0), 0.0)

    # The look off: the flank rule alone. On: the camera turns toward the motion first and sees the box
    # from 0.5 m, inside the planning margin, so the hard margin is what holds.
    keep = RESTRICTED_RHO_M if look_rate_radps == 0.0 else HARD_RHO_M
    for seed in range(2):
        flight = fly(box, command, 12.0, seed=seed, avoid=AvoidanceSettings(look_rate_radps=look_rate_radps))
        assert flight.clearance_m.min() >= keep


def test_a_gap_hidden_behind_a_walls_end_is_gone_to_see_and_passed():
    # The paper's zig-zag, one cell of it: on the right (NED +y) of a 3.2 m corridor, a wall 1.9 m
    # ahead with its 1.2 m gap on the far left, 2 m to the side. From where the vehicle stops, the
    # gap is behind the wall's end at every turn of the camera: no way seen free exists there, and a
    # search (side to side) alone never finds one (it searched for the whole flight). It must go
    # where it can see past the end, through space seen free, and then through.
    side_walls = (Box((-2.0, -1.75, -3.0), (6.0, -1.6, 0.0)), Box((-2.0, 1.6, -3.0), (6.0, 1.75, 0.0)))
    wall = Box((1.9, -0.4, -3.0), (2.05, 1.6, 0.0))  # from the right side wall to 0.4 m left of centre
    settings = AvoidanceSettings(climb_offsets_mps=(0.0,), viewpoints=True)  # the default, said: it is what is tested
    flight = fly(World((*side_walls, wall, CEILING)), constant((0.5, 0.0, 0.0)), 35.0, start_ned_m=(0.0, 1.0, -1.0),
                 avoid=settings)
    assert flight.clearance_m.min() >= HARD_RHO_M
    passed = flight.position_ned_m[:, 0] > 2.6
    assert passed.any(), f"stopped at {flight.position_ned_m[-1]}"
    assert np.all(flight.position_ned_m[passed, 1] < 0.0)  # through the gap, not over the wall
