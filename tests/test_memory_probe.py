"""sim/memory_probe.py: where the map remembers a point of the scene, against the truth."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sim import scenarios
from sim.flight import IDEAL, Realism
from sim.memory_probe import trace_memory
from sim.scene import load_scene

WALL_FACE = (2.425, 0.0)
SCENE = """name = "wall_ahead"
duration_s = 9.0
[start]
position_m = [0.0, 0.0, 0.0]
[room]
ceiling_m = 2.6
[[obstacles]]
center_m = [2.5, 0.0, 1.3]
size_m = [0.15, 3.0, 2.6]
[operator]
altitude_m = 1.0
speed_mps = 0.5
waypoints_m = [[4.0, 0.0, 1.0]]
land = false
"""


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("probe") / "wall.toml"
    path.write_text(SCENE, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def short_scene_file(tmp_path_factory) -> Path:
    """The same, 4 s: taken off and flying toward the wall, seen ahead."""
    path = tmp_path_factory.mktemp("probe") / "short.toml"
    path.write_text(SCENE.replace("duration_s = 9.0", "duration_s = 4.0"), encoding="utf-8")
    return path


def test_a_wall_in_view_is_remembered_where_it_is_and_a_perfect_estimate_stays_nearly_perfect(scene_file):
    samples, result = trace_memory(load_scene(scene_file), 1, WALL_FACE, 4.0, 9.0, every_s=0.25, realism=IDEAL)
    assert len(samples) >= 19 and not result.collided
    in_view = [s for s in samples if abs(s.bearing_rad) < math.radians(25.0) and s.distance_m > 0.7]
    assert len(in_view) >= 3  # held in front of it (the look searches beside it too)
    for s in in_view:
        offset = s.memory_offset_m(WALL_FACE)
        assert offset is not None and math.hypot(*offset) < 0.15  # within a bin of the surface
    # what is left is the registration's own error (occupancy/registration.py): about a pixel's width
    # of the wall's ends (1.4 cm at 2 m)
    assert all(math.hypot(*s.estimate_error_m) < 0.02 for s in samples)


def test_the_estimate_error_of_the_default_realism_is_what_the_probe_reports(short_scene_file):
    samples, _ = trace_memory(load_scene(short_scene_file), 1, WALL_FACE, 3.0, 4.0, every_s=0.5, realism=Realism())
    assert samples and max(math.hypot(*s.estimate_error_m) for s in samples) > 0.005
    far = trace_memory(load_scene(short_scene_file), 1, (2.425, 40.0), 3.0, 3.5, realism=IDEAL)[0]
    assert far and all(s.remembered_m is None for s in far)  # nothing of the map near a point 40 m off


def test_the_runner_prints_one_line_per_sample_and_refuses_bad_arguments(short_scene_file, capsys):
    assert scenarios.main(["memory", str(short_scene_file), "--seed", "2", "--point", "2.425", "0", "--from", "3",
                           "--to", "4", "--every", "0.5", "--realism", "ideal"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("t=") for line in lines) >= 2 and lines[-1].startswith("wall_ahead seed 2:")
    with pytest.raises(SystemExit):
        scenarios.main(["memory", str(short_scene_file), "--point", "0", "0", "--every", "0"])
