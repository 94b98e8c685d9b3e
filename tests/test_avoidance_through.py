"""A vehicle inside a passage with no way known goes on through, centred, instead of stopping in it
(occupancy/avoidance.py: Avoidance._on_through; docs/occupancy.md, On through)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occupancy import _avoid_kernels as ak
from occupancy.avoidance import Avoidance
from occupancy.map import ObstacleMap


def inside(columns: list[tuple[float, float]], moving_rad: float | None = 0.0,
           known_m: float = 3.0) -> tuple[Avoidance, int]:
    """An avoidance whose last summary holds these occupied columns (H, half-diagonal 0.05 m), whose
    vehicle was moving along `moving_rad` (H; None: at rest), with `known_m` seen free every way."""
    a = Avoidance(ObstacleMap())
    for o, (x, y) in enumerate(columns):
        a._columns[o] = (x, y, 0.05, 1, 0, 1, 0, 0)
    a._moving_world = moving_rad
    a._l_known[:] = known_m
    return a, len(columns)


def gap(left_m: float, right_m: float, extra: list[tuple[float, float]] | None = None) -> list[tuple[float, float]]:
    """Edges beside the body: columns along x in [-0.2, 0.2] at y = -left_m and y = +right_m (H: y right),
    each 0.05 m of half-diagonal: a passage the body's planning clearance (0.5 m) does not fit."""
    xs = np.linspace(-0.2, 0.2, 5)
    return [(float(x), -left_m) for x in xs] + [(float(x), right_m) for x in xs] + (extra or [])


def test_inside_a_passage_it_goes_on_along_its_way_at_the_squeeze_speed():
    a, count = inside(gap(0.5, 0.5))
    result = a._on_through(count, 0.5, 0.0, -0.1)
    assert result is not None
    velocity, info = result
    assert velocity[0] == pytest.approx(a.settings.squeeze_mps) and abs(velocity[1]) < 1e-9
    assert velocity[2] == -0.1  # the vertical speed it is given
    assert info["blocked"] == 0.0


def test_off_centre_it_steers_toward_the_middle():
    a, count = inside(gap(0.47, 0.53))  # nearer the left edge: steer right (+y in H)
    velocity, _ = a._on_through(count, 0.5, 0.0, 0.0)
    assert velocity[1] > 0.01 and velocity[0] > 0.0
    a, count = inside(gap(0.53, 0.47))
    velocity, _ = a._on_through(count, 0.5, 0.0, 0.0)
    assert velocity[1] < -0.01


def test_a_wall_in_its_path_is_kept_at_the_hard_margin():
    wall = [(1.0, float(y)) for y in np.linspace(-0.5, 0.5, 11)]
    a, count = inside(gap(0.5, 0.5, wall))
    velocity, info = a._on_through(count, 0.5, 0.0, 0.0)
    assert info["free"] == pytest.approx(1.0 - (a._r_hard + 0.05), abs=0.02)  # stops at its hard radius
    assert 0.0 < velocity[0] <= a.settings.squeeze_mps
    near = [(0.6, float(y)) for y in np.linspace(-0.5, 0.5, 11)]
    a, count = inside(gap(0.5, 0.5, near))
    assert a._on_through(count, 0.5, 0.0, 0.0) is None  # no room to get on: the usual rules hold it


@pytest.mark.parametrize("case", ["one side", "at rest", "unknown ahead", "sides behind", "operator turned back"])
def test_it_applies_only_inside_a_passage_while_moving_into_space_seen_free_the_operators_way(case):
    columns, moving, known = gap(0.5, 0.5), 0.0, 3.0
    if case == "one side":
        columns = columns[:5]
    elif case == "at rest":
        moving = None
    elif case == "unknown ahead":
        known = 0.1
    else:
        columns = [(x - 1.0, y) for x, y in columns]  # passed already
    a, count = inside(columns, moving, known)
    heading = math.radians(135.0) if case == "operator turned back" else 0.0
    assert a._on_through(count, 0.5, heading, 0.0) is None


def test_the_direction_is_kept_in_the_world_while_the_vehicle_turns():
    a, count = inside(gap(0.5, 0.5), moving_rad=0.0)
    a.map.odometry[2] = math.radians(30.0)  # since it moved, the vehicle has turned 30 degrees right (+y)
    # ...so the passage, fixed in the world, now lies 30 degrees to its left in H, its columns too.
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    for o in range(count):
        x, y = a._columns[o, ak.C_X], a._columns[o, ak.C_Y]
        a._columns[o, ak.C_X], a._columns[o, ak.C_Y] = c * x + s * y, -s * x + c * y
    velocity, info = a._on_through(count, 0.5, math.radians(-10.0), 0.0)  # the operator's way 20 degrees off it
    assert math.degrees(math.atan2(velocity[1], velocity[0])) == pytest.approx(-30.0, abs=1.0)
    assert math.degrees(info["offset"]) == pytest.approx(-20.0, abs=1.0) == math.degrees(info["way"])
