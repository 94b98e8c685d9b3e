"""Openings measured in the depth frame (Registration.openings, occupancy/openings.py) and the avoidance's
gate on them: a door's width is what decides whether it is flown, not the map's bins, which blur a 1.1 m
door to 0.77-0.84 m and a 1.0 m one to 0.70-0.75 m (the two overlap edge by edge)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from occupancy import _register_kernels as rk
from occupancy import reference
from occupancy.avoidance import Avoidance, AvoidanceSettings, OperatorCommand
from occupancy.geometry import DepthCamera, Region
from occupancy.map import BofSettings, ObstacleMap
from occupancy.openings import OpeningH, OpeningMemory, OpeningSettings
from sim.depth_camera import Box, DepthRenderer, World
from tests.test_registration import GRID, _frame, _surface

CAMERA = DepthCamera.xtion(320)


def door(x_m: float, width_m: float, centre_y_m: float = 0.0, angle_rad: float = 0.0, thickness_m: float = 0.15,
         height_m: float = 2.5) -> list[Box]:
    """A wall across the view at x_m (NED, y right) with a door width_m wide, turned by angle_rad about
    the door's centre (built of short slabs, which Box cannot rotate)."""
    if angle_rad == 0.0:
        half = 0.5 * width_m
        return [Box((x_m, centre_y_m - 4.0, -height_m), (x_m + thickness_m, centre_y_m - half, 0.0)),
                Box((x_m, centre_y_m + half, -height_m), (x_m + thickness_m, centre_y_m + 4.0, 0.0))]
    boxes = []
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    step = 0.02
    for side in (-1.0, 1.0):
        for k in range(150):
            along = side * (0.5 * width_m + step * (k + 0.5))
            x, y = x_m - s * along, centre_y_m + c * along
            boxes.append(Box((x - 0.5 * step, y - 0.5 * step, -height_m), (x + 0.5 * step, y + 0.5 * step, 0.0)))
    return boxes


def measured(world: World, position_ned=(0.0, 0.0, -1.0), yaw=0.0, seed=0, frames=1) -> list[OpeningH]:
    """The openings a map remembers after `frames` frames from a vehicle at rest (H = NED turned by yaw)."""
    obstacle_map = ObstacleMap(camera=CAMERA)
    renderer = DepthRenderer(CAMERA, world, 0.0025, 0.02, seed)
    for _ in range(frames):
        obstacle_map.update(renderer.render(np.asarray(position_ned, dtype=float), yaw), 0.0, 0.0, 1.0)
    return obstacle_map.openings_h()


@pytest.mark.parametrize("width", [0.8, 1.0, 1.1, 1.3])
def test_frame_openings_kernel_matches_numpy(width):
    depth = _frame(World(tuple(door(2.0, width, 0.1))))
    R_gc, t_g = CAMERA.pose_h(0.0, 0.0)
    frame = _surface(depth, R_gc, t_g)
    out = np.zeros((8 * GRID.height, 5))
    h, w = depth.shape
    points = frame[:3].T.reshape(h, w, 3).astype(np.float64)
    for stride in (1, 2):
        n = rk.frame_openings(frame, GRID.height, GRID.width, stride, float(t_g[0]), float(t_g[1]), -0.3, 0.3, 0.5,
                              out)
        expected = reference.frame_openings(points, frame[6].reshape(h, w), t_g[:2], -0.3, 0.3, 0.5, stride)
        assert n == len(expected) and n >= 10  # rows of the door at the body's height
        np.testing.assert_allclose(out[:n], expected, atol=1e-5)
        assert np.median(expected[:, 2]) == pytest.approx(width, abs=0.03)


def in_view(distance_m: float, lateral_m: float, yaw_rad: float, width_m: float) -> bool:
    """Both sides of the door, with 0.2 m of wall beyond each, within 26 degrees of the camera's axis."""
    half = 0.5 * width_m + 0.2
    return all(abs(math.atan2(lateral_m + side * half, distance_m) - yaw_rad) < math.radians(26.0)
               for side in (-1.0, 1.0))


@pytest.mark.parametrize("width", [0.8, 0.95, 1.0, 1.05, 1.1, 1.2, 1.3])
def test_a_door_s_width_is_measured_to_a_few_centimetres_from_many_places(width):
    places = [(d, lateral, math.radians(yaw)) for d in (1.3, 1.8, 2.3) for lateral in (-0.3, 0.0, 0.25)
              for yaw in (-15.0, 0.0, 10.0) if in_view(d, lateral, math.radians(yaw), width)]
    assert len(places) >= 3
    for distance, lateral, yaw in places:
        openings = measured(World(tuple(door(distance, width, lateral))), yaw=yaw)
        assert len(openings) == 1, (distance, lateral, yaw)
        o = openings[0]
        # Seen from one side, one side's end is the jamb's front corner, the other's its back corner (the
        # jamb's inner face in view): their distance is the diagonal, sqrt(w^2 + t^2) for a wall t thick.
        diagonal = math.hypot(width, 0.15)
        assert width - 0.03 <= o.width_m <= diagonal + 0.02, (distance, lateral, yaw)
        # the centre, seen from the vehicle (H): between the wall's faces
        c, s = math.cos(yaw), math.sin(yaw)
        centre = (c * (distance + 0.075) + s * lateral, -s * (distance + 0.075) + c * lateral)
        assert math.hypot(o.x_m - centre[0], o.y_m - centre[1]) < 0.12, (distance, lateral, yaw)
        skew = math.atan2(0.15, width) + math.radians(3.0)  # the diagonal's, plus noise
        assert abs(o.axis_x * s + o.axis_y * c) > math.cos(skew)  # along the wall: NED y in H is (sin, cos) yaw


def test_a_door_in_a_wall_seen_at_an_angle_is_measured_too():
    for angle_deg in (-25.0, 20.0):
        openings = measured(World(tuple(door(2.0, 1.1, 0.0, math.radians(angle_deg)))))
        assert len(openings) == 1 and openings[0].width_m == pytest.approx(1.1, abs=0.04)


def test_two_doors_in_view_are_two_openings():
    # one wall at 2.4 m with two 0.8 m doors either side of a 0.4 m pier
    wall = [door(2.4, 0.8, -0.6)[0], Box((2.4, -0.2, -2.5), (2.55, 0.2, 0.0)), door(2.4, 0.8, 0.6)[1]]
    openings = sorted(measured(World(tuple(wall))), key=lambda o: o.y_m)
    assert len(openings) == 2
    assert openings[0].y_m == pytest.approx(-0.6, abs=0.1) and openings[1].y_m == pytest.approx(0.6, abs=0.1)
    assert all(o.width_m == pytest.approx(0.8, abs=0.03) for o in openings)


def test_a_near_pillar_beside_a_far_wall_s_end_is_no_opening():
    # The pillar's right side and the far wall's left end are 1.3 m apart in range: not one wall's gap.
    pillar = Box((1.0, -0.4, -2.5), (1.2, -0.2, 0.0))
    far_wall = Box((2.3, 0.3, -2.5), (2.45, 4.0, 0.0))
    assert measured(World((pillar, far_wall))) == []
    # the same gap's sides at the same range are one (two pillars 0.6 m apart)
    pillars = (Box((1.6, -0.5, -2.5), (1.8, -0.3, 0.0)), Box((1.6, 0.3, -2.5), (1.8, 0.5, 0.0)))
    (o,) = measured(World(pillars))
    assert o.width_m == pytest.approx(0.6, abs=0.03)


def test_an_opening_above_or_below_the_body_is_not_one_at_its_height():
    # A gap between two boxes that stand only below the body (1 m up: boxes to 0.5 m) is not measured.
    low = [Box((2.0, -3.0, -0.5), (2.15, -0.5, 0.0)), Box((2.0, 0.5, -0.5), (2.15, 3.0, 0.0))]
    assert measured(World(tuple(low))) == []


def test_cluster_openings_keeps_each_opening_and_drops_strays_like_numpy():
    rng = np.random.default_rng(1)
    a = np.column_stack([2.0 + rng.normal(0, 0.01, 20), rng.normal(0, 0.01, 20), 1.1 + rng.normal(0, 0.01, 20),
                         np.zeros(20), np.ones(20)])
    b = a[:6] + (0.0, 1.5, -0.2, 0.0, 0.0)
    stray = np.array([[1.0, -1.0, 2.5, 0.0, 1.0]])
    rows = np.vstack([a, stray, b])
    out = np.zeros((8, 5))
    found = rk.cluster_openings(rows, len(rows), 0.2, 3, out)
    np.testing.assert_allclose(out[:found], reference.cluster_openings(rows, 0.2, 3))
    assert found == 2
    assert out[0, 2] == pytest.approx(1.1, abs=0.01) and out[1, 2] == pytest.approx(0.9, abs=0.01)
    assert rk.cluster_openings(a, 2, 0.2, 3, out) == 0
    for seed in range(5):  # random rows: many small clusters, as in a cluttered view
        rows = np.random.default_rng(seed).uniform(-1.0, 1.0, (240, 5))
        found = rk.cluster_openings(rows, len(rows), 0.3, 3, out)
        expected = reference.cluster_openings(rows, 0.3, 3)[:8]
        np.testing.assert_allclose(out[:found], expected)


def test_the_memory_renews_the_nearest_and_forgets_old_and_far_openings():
    memory = OpeningMemory(OpeningSettings(merge_m=0.3, max_age_s=10.0, reach_m=4.0))
    memory.renew([(2.0, 0.0, 1.0, 0.0, 1.0), (2.0, 1.0, 0.9, 0.0, 1.0)])
    memory.renew([(2.1, 0.1, 1.02, 0.0, 1.0), (math.nan, 0.0, 1.0, 0.0, 1.0), (2.0, -2.0, -1.0, 0.0, 1.0)])
    assert sorted(o.width_m for o in memory) == [0.9, 1.02]  # renewed in place; bad measurements dropped
    memory.age(6.0, 0.0, 0.0)
    memory.renew([(2.0, 1.0, 0.9, 0.0, 1.0)])
    memory.age(6.0, 0.0, 0.0)
    assert [o.width_m for o in memory] == [0.9]  # the one not renewed for 12 s is gone
    memory.age(0.0, -2.5, 1.0)
    assert len(memory) == 0  # 4.5 m away


def test_openings_stay_where_they_are_in_the_world_through_re_centrings_and_turns():
    obstacle_map = ObstacleMap()
    obstacle_map.openings.renew([(2.0, 0.5, 1.1, 0.0, 1.0)])  # the grid is H at the start
    world = np.array([2.0, 0.5])
    for step in range(90):
        obstacle_map.predict((0.4, 0.1, 0.0), 0.3, 1.0 / 30.0)
        x, y, yaw = obstacle_map.odometry
        c, s = math.cos(yaw), math.sin(yaw)
        d = world - (x, y)
        (o,) = obstacle_map.openings_h()
        assert (o.x_m, o.y_m) == pytest.approx((c * d[0] + s * d[1], -s * d[0] + c * d[1]), abs=1e-9), step
        assert (o.axis_x, o.axis_y) == pytest.approx((s, c), abs=1e-9)
    assert obstacle_map.recentres >= 3


def test_a_line_through_an_opening_crosses_it_and_one_along_its_wall_does_not():
    ahead = OpeningH(2.0, 0.0, 1.0, 0.0, 1.0)
    assert ahead.crossed_by(0.0, 0.35, 3.0) and ahead.crossed_by(math.radians(20.0), 0.35, 3.0)
    assert not ahead.crossed_by(math.radians(40.0), 0.35, 3.0)  # beside it, into the wall
    assert not ahead.crossed_by(math.pi, 0.35, 3.0) and not ahead.crossed_by(0.0, 0.35, 1.5)
    side_door = OpeningH(0.7, -0.9, 0.8, 1.0, 0.0)  # in a corridor's left wall, ahead-left
    assert not side_door.crossed_by(0.0, 0.35, 3.0) and side_door.crossed_by(math.radians(-50.0), 0.35, 3.0)


# ---------------------------------------------------------------- the avoidance's gate

MAP_SETTINGS = BofSettings(survival_per_s=1.0, known_survival_per_s=1.0, known_erosion_mps=0.0)
"""Bins that do not fade: the map is built by hand and never seen by a camera here."""


def wall_with_door(door_x_m: float, half_width_m: float, region: Region = Region()) -> ObstacleMap:
    """A wall across x = door_x_m (H) with a door between y = +-half_width_m in the bins, all else seen free."""
    obstacle_map = ObstacleMap(region, settings=MAP_SETTINGS)
    c = region.centres_h()
    wall = (np.abs(c[..., 0] - door_x_m) < 0.08) & (np.abs(c[..., 1]) > half_width_m) & (np.abs(c[..., 2]) < 1.4)
    obstacle_map.prob[wall] = 0.95
    obstacle_map.known[~wall] = 1.0
    return obstacle_map


def fly(obstacle_map: ObstacleMap, settings: AvoidanceSettings, command=(0.5, 0.0, 0.0), seconds=8.0,
        seen=None) -> np.ndarray:
    """The vehicle's path (odometry x, y) flying the map's own output (a perfect estimate, no turns).
    `seen`: an opening (start frame) measured again each frame while the vehicle is over a metre from it
    (as the camera would, until its view no longer spans a door)."""
    avoidance = Avoidance(obstacle_map, settings)
    path = []
    for _ in range(round(seconds * 30)):
        if seen is not None and seen[0] - obstacle_map.odometry[0] > 1.0:
            offset = obstacle_map.pose[:2] - obstacle_map.odometry[:2]  # the grid's axes stay H's: no yaw
            obstacle_map.openings.renew([(seen[0] + offset[0], seen[1] + offset[1], *seen[2:])])
        obstacle_map.mark_footprint_free()
        out = avoidance.step(OperatorCommand(command, 0.0), 1 / 30, 1.0).velocity_h_mps
        obstacle_map.predict(out, 0.0, 1 / 30)
        path.append(obstacle_map.odometry[:2].copy())
    return np.array(path)


def hold_distance(width_m: float, settings: AvoidanceSettings = AvoidanceSettings()) -> float:
    camera = ObstacleMap().camera
    return 0.5 * width_m * camera.fx / (0.5 * camera.width) + settings.opening_hold_extra_m


def test_a_door_measured_too_narrow_is_held_off_where_its_sides_stay_in_view():
    # The bins show a door the body could squeeze through (0.6 m each side); the depth frame measured
    # it 1.0 m wide: refused, the vehicle waits where the camera still spans it, not in its mouth.
    settings = AvoidanceSettings()
    obstacle_map = wall_with_door(2.0, 0.6)
    obstacle_map.openings.renew([(2.0, 0.0, 1.0, 0.0, 1.0)])
    path = fly(obstacle_map, settings)
    assert path[:, 0].max() < 2.0 - hold_distance(1.0) + 0.05
    result = Avoidance(obstacle_map, settings).step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 1 / 30, 1.0)
    assert result.opening_refused and result.opening_m == 1.0  # what the operator's display shows
    assert path[-1, 0] > 2.0 - hold_distance(1.0) - 0.3  # it came on as far as that, then waited
    # measured wide enough, the same bins are flown through
    obstacle_map = wall_with_door(2.0, 0.6)
    obstacle_map.openings.renew([(2.0, 0.0, 1.2, 0.0, 1.0)])
    assert fly(obstacle_map, settings)[:, 0].max() > 2.6
    # and with the gate off, the bins alone decide
    obstacle_map = wall_with_door(2.0, 0.6)
    obstacle_map.openings.renew([(2.0, 0.0, 1.0, 0.0, 1.0)])
    assert fly(obstacle_map, replace(settings, opening_gate=False))[:, 0].max() > 2.6


def test_a_narrow_side_door_does_not_stop_a_flight_past_it():
    # A corridor 1.8 m wide with a 0.8 m door in its left wall 0.8 m ahead: flown past, not held at it.
    region = Region()
    obstacle_map = ObstacleMap(region, settings=MAP_SETTINGS)
    c = region.centres_h()
    walls = (np.abs(np.abs(c[..., 1]) - 0.9) < 0.06) & (np.abs(c[..., 2]) < 1.4) \
        & ~((c[..., 1] < 0.0) & (np.abs(c[..., 0] - 0.8) < 0.4))
    obstacle_map.prob[walls] = 0.95
    obstacle_map.known[~walls] = 1.0
    obstacle_map.openings.renew([(0.8, -0.9, 0.8, 1.0, 0.0)])
    assert fly(obstacle_map, AvoidanceSettings(), seconds=6.0)[:, 0].max() > 2.0


def test_an_opening_the_body_cannot_pass_at_the_hard_margin_is_refused_in_the_settings():
    with pytest.raises(ValueError, match="opening_pass_m"):
        Avoidance(ObstacleMap(), AvoidanceSettings(opening_pass_m=0.8))



def test_a_door_the_bins_blur_shut_is_flown_as_wide_as_it_was_measured():
    # A 1.1 m door the bins remember 0.84 m wide (each side 0.13 m in: the body does not fit at its hard
    # margin), measured 1.1 m in the depth frame: flown through. Not measured (or the rule off): stopped.
    settings = AvoidanceSettings()

    def through(measured_m: float | None, rule: bool = True) -> bool:
        obstacle_map = wall_with_door(2.0, 0.42)
        seen = None if measured_m is None else (2.0, 0.0, measured_m, 0.0, 1.0)
        return fly(obstacle_map, replace(settings, opening_edges_measured=rule), seen=seen)[:, 0].max() > 2.6

    assert through(1.1)
    assert not through(None) and not through(1.1, rule=False)


def test_what_stands_in_a_measured_door_s_middle_is_not_taken_out():
    # Something in the middle of a door measured 1.2 m wide (a person who stepped in after it was
    # measured): the bins there are no blur of its sides, and the vehicle stops before it.
    region = Region()
    obstacle_map = wall_with_door(2.0, 0.6, region)
    c = region.centres_h()
    post = (np.hypot(c[..., 0] - 2.0, c[..., 1]) < 0.15) & (np.abs(c[..., 2]) < 1.4)
    obstacle_map.prob[post] = 0.95
    obstacle_map.known[post] = 0.0
    path = fly(obstacle_map, AvoidanceSettings(), seen=(2.0, 0.0, 1.2, 0.0, 1.0))
    assert path[:, 0].max() < 2.0 - 0.15 - 0.35
