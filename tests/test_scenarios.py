"""The scenario suite: the scene format and its loader, the frame conversion, the clearance metric, the
harness's models, and closed-loop flights of the suite's scenes asserting the project's promise
(docs/scenarios.md): no collision, and completion wherever a way exists.

The CI-sized run (one scene of each class, one seed, about 22 s of wall time with two processes) is part of
`make test`; the full suite (every scene, 5 seeds) runs only with COMPANIOND_FULL_SCENARIOS=1 (or
`make scenarios`, which also writes the report).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companiond.config import Config
from occupancy.avoidance import Avoidance
from occupancy.geometry import DepthCamera
from sim import scenarios
from sim.depth_camera import DepthRenderer
from sim.flight import DRIFT_FREE, IDEAL, Realism, Vehicle, VelocityError, drop_edges, fly_scene
from sim.scene import (
    BODY_HALF_HEIGHT_M,
    BODY_RADIUS_M,
    Obstacle,
    Operator,
    Room,
    Scene,
    SceneError,
    Start,
    box_ned,
    box_table,
    ceiling_obstacle,
    clearances_m,
    load_scene,
    ned_from_scene,
    parse_scene,
    scene_from_ned,
    scene_obstacles,
    world_epochs,
    yaw_ned_from_scene,
)
from sim.scripted_operator import ScriptedOperator

SUITE = Path(__file__).resolve().parent.parent / "scenarios"


def full_scene() -> dict[str, Any]:
    """Every field of the format set to a value other than its default."""
    return {
        "name": "zigzag", "description": "d", "duration_s": 120.0, "seed": 1, "expect_complete": False,
        "start": {"position_m": [0.0, 0.5, 0.0], "yaw_rad": 0.3},
        "room": {"ceiling_m": 2.6},
        "obstacles": [{"center_m": [1.8, 0.75, 1.0], "size_m": [0.1, 1.7, 2.0], "yaw_rad": 0.2, "appear_s": 5.0},
                      {"center_m": [4.0, -0.75, 1.0], "size_m": [0.1, 1.7, 2.0]}],
        "operator": {"altitude_m": 1.2, "speed_mps": 0.7, "yaw_rate_max_radps": 0.5, "heading": "fixed",
                     "waypoints_m": [[9.0, 0.0, 1.0], [0.6, 0.0, 1.0]], "reach_radius_m": 0.3, "land": False},
    }


def problems(data: dict[str, Any]) -> list[str]:
    with pytest.raises(SceneError) as caught:
        parse_scene(data)
    return caught.value.problems


# --- the format and the loader -------------------------------------------------------------------------

def test_every_field_is_read():
    scene = parse_scene(full_scene())
    assert (scene.name, scene.description, scene.duration_s, scene.seed, scene.expect_complete) == \
        ("zigzag", "d", 120.0, 1, False)
    assert scene.start.position_m == (0.0, 0.5, 0.0) and scene.start.yaw_rad == 0.3
    assert scene.room is not None and scene.room.ceiling_m == 2.6
    first = scene.obstacles[0]
    assert (first.center_m, first.size_m, first.yaw_rad, first.appear_s) == \
        ((1.8, 0.75, 1.0), (0.1, 1.7, 2.0), 0.2, 5.0)
    op = scene.operator
    assert (op.altitude_m, op.speed_mps, op.yaw_rate_max_radps, op.heading, op.reach_radius_m, op.land) == \
        (1.2, 0.7, 0.5, "fixed", 0.3, False)
    assert op.waypoints_m == ((9.0, 0.0, 1.0), (0.6, 0.0, 1.0))


def test_optional_fields_take_their_documented_defaults():
    data = full_scene()
    for key in ("description", "seed", "expect_complete", "room", "obstacles"):
        del data[key]
    del data["start"]["yaw_rad"]
    for key in ("yaw_rate_max_radps", "heading", "reach_radius_m", "land"):
        del data["operator"][key]
    scene = parse_scene(data)
    assert (scene.description, scene.seed, scene.expect_complete, scene.room, scene.obstacles) == \
        ("", 0, True, None, ())
    assert scene.start.yaw_rad == 0.0
    op = scene.operator
    assert (op.yaw_rate_max_radps, op.heading, op.reach_radius_m, op.land) == (0.8, "waypoint", 0.5, True)
    with_defaults = full_scene()
    del with_defaults["obstacles"][0]["yaw_rad"], with_defaults["obstacles"][0]["appear_s"]
    assert parse_scene(with_defaults).obstacles[0].appear_s == 0.0


def test_unknown_keys_are_refused_with_their_dotted_path():
    data = full_scene()
    data["colour"] = "red"
    data["start"]["pitch_rad"] = 0.0
    data["obstacles"][1]["material"] = "wood"
    data["operator"]["wind_mps"] = 1.0
    assert sorted(problems(data)) == ["colour: unknown key", "obstacles.1.material: unknown key",
                                      "operator.wind_mps: unknown key", "start.pitch_rad: unknown key"]


def test_missing_required_fields_are_named():
    data = full_scene()
    del data["name"], data["duration_s"], data["start"]["position_m"], data["obstacles"][0]["size_m"]
    del data["operator"]["waypoints_m"], data["operator"]["altitude_m"], data["operator"]["speed_mps"]
    del data["room"]["ceiling_m"]
    assert sorted(problems(data)) == sorted(
        ["name: required", "duration_s: required", "start.position_m: required", "obstacles.0.size_m: required",
         "operator.waypoints_m: required", "operator.altitude_m: required", "operator.speed_mps: required",
         "room.ceiling_m: required"])
    assert problems({}) == ["name: required", "duration_s: required", "start: required", "operator: required"]


def test_types_are_taken_at_tomls_word_and_bounds_hold():
    data = full_scene()
    data["duration_s"] = "120"  # a string is not a number
    data["operator"]["land"] = 1  # an integer is not a boolean
    data["operator"]["heading"] = "sideways"
    data["obstacles"][0]["size_m"] = [0.1, -1.7, 2.0]
    data["start"]["position_m"] = [0.0, 0.5]
    lines = problems(data)
    fields = sorted(line.split(":")[0] for line in lines)
    assert fields == ["duration_s", "obstacles.0.size_m.1", "operator.heading", "operator.land", "start.position_m.2"]


def test_a_scene_must_fit_its_room():
    data = full_scene()
    data["operator"]["altitude_m"] = 2.5
    assert any("no room under the ceiling" in line for line in problems(data))


def test_a_bad_file_stops_the_runner_with_exit_78_and_one_line_per_problem(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = 10.0\ntypo = 1\n[start]\nposition_m = [0.0, 0.0, 0.0]\n'
                   "[operator]\naltitude_m = 1.0\nspeed_mps = 0.5\n", encoding="utf-8")
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n", encoding="utf-8")
    assert scenarios.main(["run", str(bad), str(broken)]) == 78
    err = capsys.readouterr().err.splitlines()
    assert f"{bad}: typo: unknown key" in err and f"{bad}: operator.waypoints_m: required" in err
    assert any(line.startswith(f"{broken}: TOML syntax error") for line in err)
    with pytest.raises(SceneError):
        load_scene(tmp_path / "missing.toml")


def test_the_runner_flies_a_configuration_file_and_refuses_a_bad_one(tmp_path, capsys, monkeypatch):
    scene = tmp_path / "short.toml"
    scene.write_text('name = "short"\nduration_s = 2.0\n[start]\nposition_m = [0.0, 0.0, 0.0]\n'
                     "[operator]\naltitude_m = 1.0\nspeed_mps = 0.5\nwaypoints_m = [[1.0, 0.0, 1.0]]\n",
                     encoding="utf-8")
    bad = tmp_path / "bad.toml"
    bad.write_text("[avoidance]\nviewpoints = 3\n", encoding="utf-8")
    assert scenarios.main(["run", "--config", str(bad), str(scene)]) == 78
    assert any(line.startswith(f"{bad}: avoidance.viewpoints") for line in capsys.readouterr().err.splitlines())
    flown: list[Config | None] = []

    def recording(*args, config=None, **kwargs):
        flown.append(config)
        return fly_scene(*args, config=config, **kwargs)

    monkeypatch.setattr(scenarios, "fly_scene", recording)
    good = tmp_path / "good.toml"
    good.write_text("[avoidance]\nviewpoints = true\nbody_radius_m = 0.3\n", encoding="utf-8")
    scenarios.main(["run", "--seeds", "1", "--jobs", "1", "--config", str(good), str(scene)])
    assert len(flown) == 2 and all(c is not None and c.avoidance.viewpoints and c.avoidance.body_radius_m == 0.3
                                   for c in flown)
    assert str(good) in capsys.readouterr().out


def test_the_runner_flies_seeds_beyond_the_suites_with_or_without_references(tmp_path, capsys, monkeypatch):
    scene = tmp_path / "short.toml"
    scene.write_text('name = "short"\nduration_s = 2.0\nseed = 7\n[start]\nposition_m = [0.0, 0.0, 0.0]\n'
                     "[operator]\naltitude_m = 1.0\nspeed_mps = 0.5\nwaypoints_m = [[1.0, 0.0, 1.0]]\n",
                     encoding="utf-8")
    flown: list[tuple[int, bool]] = []

    def recording(scene, seed, with_obstacles=True, **kwargs):
        flown.append((seed, with_obstacles))
        return fly_scene(scene, seed, with_obstacles, **kwargs)

    monkeypatch.setattr(scenarios, "fly_scene", recording)
    scenarios.main(["run", "--seeds", "2", "--seed-offset", "10", "--no-references", "--jobs", "1", str(scene)])
    assert sorted(flown) == [(17, True), (18, True)]
    out = capsys.readouterr().out
    assert "from seed + 10" in out and "with obstacles only" in out
    flown.clear()
    scenarios.main(["run", "--seeds", "1", "--jobs", "1", str(scene)])
    assert sorted(flown) == [(7, False), (7, True)]
    with pytest.raises(SystemExit):
        scenarios.main(["run", "--seed-offset", "-1", str(scene)])


def test_the_report_lists_close_calls_closest_first_apart_from_contacts(tmp_path, capsys, monkeypatch):
    """A table row shows a scene's closest flight only; +0.004 m in one seed of thirty (the 1.0 m door,
    session 13) needed a script of its own to find. Contacts are failures, not close calls."""
    scene = tmp_path / "short.toml"
    scene.write_text('name = "short"\nduration_s = 2.0\nseed = 7\n[start]\nposition_m = [0.0, 0.0, 0.0]\n'
                     "[operator]\naltitude_m = 1.0\nspeed_mps = 0.5\nwaypoints_m = [[1.0, 0.0, 1.0]]\n",
                     encoding="utf-8")
    clearance = {7: 0.3, 8: 0.031, 9: -0.02, 10: 0.004, 11: scenarios.CLOSE_CALL_M}

    def with_clearance(scene, seed, with_obstacles=True, **kwargs):
        return dataclasses.replace(fly_scene(scene, seed, with_obstacles, **kwargs),
                                   min_clearance_m=clearance[seed])

    monkeypatch.setattr(scenarios, "fly_scene", with_clearance)
    scenarios.main(["run", "--seeds", "5", "--no-references", "--jobs", "1", str(scene)])
    out = capsys.readouterr().out
    calls = out.split("Close calls")[1].strip().splitlines()[1:]
    assert [line.split(":")[0] for line in calls] == ["- short seed 10", "- short seed 8"]
    assert "+0.00 m" in calls[0] and "+0.03 m" in calls[1]
    assert "- short seed 9: collision" in out.split("Close calls")[0]
    summaries = scenarios.summarise(scenarios.load_scenes([scene]), [])
    assert scenarios.close_calls(summaries) == []


def test_the_suite_has_every_class_of_scene_and_every_file_loads():
    scenes = scenarios.load_scenes(scenarios.scene_paths([SUITE]))
    names = {s.name for s in scenes}
    assert len(scenes) >= 12
    assert {p.stem for p in SUITE.glob("*.toml")} == names
    for prefix in ("dead_end_", "zigzag_", "pillars_", "door_", "thin_pole", "beam_", "corridor_", "sidestep_",
                   "backward_", "appear_"):
        assert any(n.startswith(prefix) for n in names), prefix
    assert {s.operator.speed_mps for s in scenes if s.name.startswith("dead_end_")} == {0.4, 0.7, 1.0}
    assert not any(s.expect_complete for s in scenes if s.name.startswith("dead_end_"))


def test_the_door_sweep_loads_and_spans_the_widths_around_the_promise():
    """scenarios/door_sweep (not in the suite): 1.0 m traps and 1.1-1.3 m doors that must be flown."""
    scenes = scenarios.load_scenes(scenarios.scene_paths([SUITE / "door_sweep"]))
    assert {p.stem for p in (SUITE / "door_sweep").glob("*.toml")} == {s.name for s in scenes}
    widths = {round(s.obstacles[2].size_m[1], 2): s.expect_complete for s in scenes}  # the lintel spans the door
    assert widths == {1.0: False, 1.1: True, 1.2: True, 1.3: True}
    assert not set(scenarios.scene_paths([SUITE])) & set(scenarios.scene_paths([SUITE / "door_sweep"]))


def test_the_documentation_names_every_field_and_every_scene():
    doc = (Path(__file__).resolve().parent.parent / "docs" / "scenarios.md").read_text(encoding="utf-8")
    for model in (Scene, Start, Room, Obstacle, Operator):
        for name in model.model_fields:
            shown = (f"{name} = ", f"[{name}]", f"[[{name}]]")  # a key, a table or an array of tables
            assert any(form in doc for form in shown), f"docs/scenarios.md does not show {model.__name__}.{name}"
    for path in SUITE.glob("*.toml"):
        assert f"| {path.stem} |" in doc, f"docs/scenarios.md does not list {path.stem}"


# --- the frame conversion ----------------------------------------------------------------------------------

def test_scene_frame_to_ned_flips_y_z_and_yaw():
    assert np.array_equal(ned_from_scene((1.0, 2.0, 3.0)), [1.0, -2.0, -3.0])
    assert np.array_equal(scene_from_ned(ned_from_scene((1.0, 2.0, 3.0))), [1.0, 2.0, 3.0])
    assert yaw_ned_from_scene(0.5) == -0.5
    # a box turned 30 degrees to the left (x towards y-left) in the scene: its corners, converted
    turned = Obstacle(center_m=(2.0, 1.0, 1.0), size_m=(1.0, 0.2, 2.0), yaw_rad=math.radians(30))
    c, s = math.cos(turned.yaw_rad), math.sin(turned.yaw_rad)
    corners_scene = [(2.0 + c * dx - s * dy, 1.0 + s * dx + c * dy, 1.0 + dz)
                     for dz in (-1.0, 1.0) for dy in (-0.1, 0.1) for dx in (-0.5, 0.5)]
    expected = sorted(tuple(np.round(ned_from_scene(p), 9)) for p in corners_scene)
    assert sorted(tuple(np.round(p, 9)) for p in box_ned(turned).corners_ned_m()) == expected


def test_something_on_the_left_in_the_scene_is_seen_on_the_left_of_the_image():
    camera = DepthCamera.xtion(320)
    left = Obstacle(center_m=(3.0, 0.8, 1.0), size_m=(0.2, 0.4, 2.0))
    _, world = world_epochs((left,))[0]
    depth = DepthRenderer(camera, world).render(ned_from_scene((0.0, 0.0, 1.0)), yaw_ned_from_scene(0.0))
    row = depth[int(camera.cy)]
    hit = np.flatnonzero((row > 2500) & (row < 3000))  # the box's face at 2.9 m (camera 0.12 m ahead)
    assert len(hit) and hit.max() < camera.cx  # image x is to the right: left is small columns
    # turned 90 degrees left (scene yaw +pi/2), the vehicle looks along scene +y and its right is scene +x
    ahead = Obstacle(center_m=(0.5, 3.0, 1.0), size_m=(0.4, 0.2, 2.0))
    _, world = world_epochs((ahead,))[0]
    depth = DepthRenderer(camera, world).render(ned_from_scene((0.0, 0.0, 1.0)), yaw_ned_from_scene(math.pi / 2))
    hit = np.flatnonzero(depth[int(camera.cy)] > 0)
    assert len(hit) and hit.min() > camera.cx
    assert depth[int(camera.cy) - 20, int(camera.cx) + 40] > 0  # not only at the floor: it is a box


def test_the_ceiling_is_rendered_and_appearing_boxes_change_the_world():
    data = full_scene()
    scene = parse_scene(data)
    ceiling = ceiling_obstacle(scene)
    assert ceiling is not None and ceiling.center_m[2] - ceiling.size_m[2] / 2 == pytest.approx(2.6)
    epochs = world_epochs(scene_obstacles(scene))
    assert [(t, len(w.boxes)) for t, w in epochs] == [(0.0, 2), (5.0, 3)]  # ceiling + second box, then the first
    assert len(scene_obstacles(scene, with_obstacles=False)) == 1  # the reference flight keeps the room
    camera = DepthCamera.xtion(320)
    pitch = math.radians(30)  # nose up: the top row looks 30 degrees + half the vertical field of view up
    up = DepthRenderer(camera, epochs[0][1]).render(ned_from_scene((0.0, 0.0, 1.6)), 0.0, 0.0, pitch)
    above = math.atan(camera.cy / camera.fy)  # the top row's angle above the optical axis
    rise = 2.6 - 1.6 - camera.p_q_c_m[0] * math.sin(pitch)  # from the camera (0.12 m ahead, tilted) to the ceiling
    depth = rise / math.sin(pitch + above) * math.cos(above)  # along the optical axis, as depth cameras measure
    assert up[0, int(camera.cx)] / 1000 == pytest.approx(depth, abs=0.002)


# --- the clearance metric, on hand-computed cases ------------------------------------------------------------

def clearance(obstacle: Obstacle, position_scene: tuple[float, float, float]) -> float:
    return float(clearances_m(box_table((obstacle,)), ned_from_scene(position_scene))[0])


CUBE = Obstacle(center_m=(0.0, 0.0, 1.0), size_m=(2.0, 2.0, 2.0))  # x, y in [-1, 1], z in [0, 2]


@pytest.mark.parametrize(("position", "expected"), [
    ((3.0, 0.0, 1.0), 2.0 - 0.35),  # beside: g_h; g_v < 0
    ((0.0, -1.5, 1.9), 0.5 - 0.35),
    ((0.3, 0.2, 2.5), 0.5 - 0.15),  # above, axis over the footprint: g_v; g_h < 0
    ((1.0 + 0.35 + 0.3, 0.0, 2.0 + 0.15 + 0.4), 0.5),  # diagonally off the top edge: sqrt(0.3^2 + 0.4^2)
    ((1.2, 0.0, 1.5), 0.2 - 0.35),  # overlap: max(g_h, g_v) = max(-0.15, -0.65)
    ((0.5, 0.0, 2.1), 2.1 - 1.0 - 1.15),  # axis over the box, rim 5 cm into its top: max(-0.35, -0.05)
    ((1.3, 0.0, 2.1), -0.05),  # both overlaps are 5 cm: max(-0.05, -0.05)
    ((1.2, 1.2, 1.0), math.hypot(0.2, 0.2) - 0.35),  # off the vertical edge, horizontally
])
def test_clearance_of_an_axis_aligned_box(position, expected):
    assert clearance(CUBE, position) == pytest.approx(expected, abs=1e-12)


def test_clearance_of_a_turned_box():
    plank = Obstacle(center_m=(0.0, 0.0, 1.0), size_m=(2.0, 0.2, 2.0), yaw_rad=math.radians(45))
    # (1, 1) is on the plank's long axis, sqrt(2) - 1 beyond its end
    assert clearance(plank, (1.0, 1.0, 1.0)) == pytest.approx(math.sqrt(2) - 1.0 - BODY_RADIUS_M, abs=1e-12)
    # (0.9, -0.9) would be inside the footprint if the plank were not turned; it is 1.27 m across from it
    assert clearance(plank, (0.9, -0.9, 1.0)) == pytest.approx(0.9 * math.sqrt(2) - 0.1 - BODY_RADIUS_M, abs=1e-12)
    # a turn to the right (negative yaw) puts the plank's end at (1, -1) instead
    mirrored = plank.model_copy(update={"yaw_rad": -plank.yaw_rad})
    assert clearance(mirrored, (1.0, -1.0, 1.0)) == pytest.approx(math.sqrt(2) - 1.0 - BODY_RADIUS_M, abs=1e-12)


def test_clearance_to_the_ceiling():
    scene = parse_scene(full_scene())
    ceiling = ceiling_obstacle(scene)
    assert ceiling is not None
    assert clearance(ceiling, (5.0, -3.0, 2.0)) == pytest.approx(2.6 - 2.0 - BODY_HALF_HEIGHT_M, abs=1e-9)


# --- the harness's models ---------------------------------------------------------------------------------

def test_edge_dropouts_remove_both_sides_of_a_jump_only():
    depth = np.full((6, 8), 2000, dtype=np.uint16)
    depth[:, 4:] = 3000  # a 1 m jump between columns 3 and 4
    depth[0, 0] = 0  # an invalid pixel is not an edge
    depth[5, :] = 2000 + np.arange(8, dtype=np.uint16) * 100  # a slope of 0.1 m per pixel is not an edge
    out = drop_edges(depth, 0.2)
    assert np.all(out[:5, 3:5] == 0) and np.all(out[1:4, :3] == 2000) and np.all(out[:4, 5:] == 3000)
    assert np.array_equal(out[0, :3], [0, 2000, 2000])  # the invalid pixel's neighbours are kept
    # the last row's slope is kept, except where it meets the 1 m jump of the row above (columns 3-7:
    # 3000 above 2300-2700)
    assert np.array_equal(out[5, :3], depth[5, :3])


def test_drift_free_is_the_default_without_the_estimates_correlated_error():
    assert DRIFT_FREE == dataclasses.replace(Realism(), velocity_error_sigma_mps=0.0)
    assert scenarios.REALISMS["drift-free"] is DRIFT_FREE
    drifts = {}
    for name, realism in (("default", Realism()), ("drift-free", DRIFT_FREE)):
        error = VelocityError(np.random.default_rng(3), realism)
        drifts[name] = np.abs(sum(error.step(0.1 * k, 0.1) * 0.1 for k in range(200))[:2]).max()  # 20 s integrated
    assert drifts["drift-free"] == 0.0 and drifts["default"] > 0.05


def test_the_vehicle_lags_is_acceleration_limited_tilts_and_stands_on_the_floor():
    realism = Realism()
    vehicle = Vehicle(np.array([0.0, 0.0, -1.0]), 0.0, realism)
    h = 1.0 / 300.0
    for _ in range(30):  # 0.1 s: limited to 3 m/s^2, not the lag's 1/0.18 s * 1 m/s = 5.6 m/s^2
        vehicle.step((1.0, 0.0, 0.0), 0.0, h)
    assert vehicle.v[0] == pytest.approx(0.3, abs=0.01)
    roll, pitch = vehicle.tilt()
    assert pitch == pytest.approx(-math.atan(3.0 / 9.81)) and roll == 0.0  # nose down to speed up
    for _ in range(600):
        vehicle.step((1.0, 0.0, 0.0), 0.0, h)
    assert vehicle.v[0] == pytest.approx(1.0, abs=1e-3)
    vehicle.yaw = math.pi / 2  # facing east: H's x is NED east, and H's y (right) is NED south
    vehicle.v = [0.0, 1.0, 0.0]
    for _ in range(3):
        vehicle.step((1.0, 0.1, 0.0), 0.0, h)
    assert vehicle.v[0] < 0.0  # a reference 0.1 m/s to the right of east accelerates south
    assert vehicle.tilt()[0] > 0.0  # accelerating to the right: roll right
    for _ in range(600):
        vehicle.step((0.0, 0.0, 1.0), 0.0, h)  # 1 m/s down, for 2 s, from 1 m
    assert vehicle.p[2] == -BODY_HALF_HEIGHT_M and vehicle.v[2] == 0.0


def test_the_operator_takes_off_flies_the_waypoints_in_h_and_lands():
    scene = parse_scene(full_scene() | {"operator": {"altitude_m": 1.0, "speed_mps": 0.5,
                                                      "waypoints_m": [[0.0, 2.0, 1.0]]}})
    pilot = ScriptedOperator(scene.operator, 0.0)
    command = pilot.command(0.0, np.array([0.0, 0.0, -BODY_HALF_HEIGHT_M]), 0.0)
    assert pilot.phase == "takeoff" and command.velocity_h_mps[:2] == (0.0, 0.0) and command.velocity_h_mps[2] < 0
    command = pilot.command(1.0, np.array([0.0, 0.0, -0.95]), 0.0)
    assert pilot.phase == "transit"
    # the waypoint is 2 m to the LEFT in the scene: NED -y, which is H's -y for a vehicle facing north
    assert command.velocity_h_mps[0] == pytest.approx(0.0, abs=1e-12) and command.velocity_h_mps[1] == -0.5
    assert command.yaw_rate_radps == -0.8  # "waypoint" heading: yaws left toward it, at the limit
    facing = pilot.command(1.1, np.array([0.0, 0.0, -1.0]), -math.pi / 2)  # now facing it (NED yaw -90 deg)
    assert facing.velocity_h_mps[0] == pytest.approx(0.5) and facing.yaw_rate_radps == pytest.approx(0.0, abs=1e-9)
    pilot.command(5.0, np.array([0.0, -1.6, -1.0]), -math.pi / 2)
    assert pilot.phase == "land" and pilot.reached_s == [5.0]
    pilot.command(7.0, np.array([0.0, -1.6, -BODY_HALF_HEIGHT_M]), -math.pi / 2)
    assert pilot.phase == "done" and pilot.done_s == 7.0


def test_a_fixed_heading_operator_strafes_and_holds_its_yaw():
    data = full_scene()
    data["operator"] = {"altitude_m": 1.0, "speed_mps": 0.5, "heading": "fixed", "waypoints_m": [[0.0, 2.0, 1.0]]}
    pilot = ScriptedOperator(parse_scene(data).operator, 0.0)
    pilot.command(0.0, np.array([0.0, 0.0, -1.0]), 0.0)
    command = pilot.command(0.1, np.array([0.0, 0.0, -1.0]), 0.05)
    assert command.velocity_h_mps[1] < -0.49 and command.yaw_rate_radps < 0.0  # left, and back to the start yaw


def tiny_scene(**changes: Any) -> Scene:
    data = {"name": "tiny", "duration_s": 3.0, "start": {"position_m": [0.0, 0.0, 0.0]}, "room": {"ceiling_m": 2.6},
            "obstacles": [{"center_m": [3.0, 0.0, 1.3], "size_m": [0.15, 6.0, 2.6]}],
            "operator": {"altitude_m": 1.0, "speed_mps": 0.5, "waypoints_m": [[0.0, 0.0, 1.0]]}} | changes
    return parse_scene(data)


def test_an_exception_in_the_avoidance_fails_the_flight_not_the_runner(monkeypatch):
    def broken(self, *args, **kwargs):
        raise RuntimeError("kernel exploded")

    monkeypatch.setattr(Avoidance, "step", broken)
    result = fly_scene(tiny_scene(), 0)
    assert result.error is not None and "RuntimeError" in result.error and "kernel exploded" in result.error
    assert not result.completed and result.frames == 1


def test_a_flight_reports_completion_time_and_the_reference_is_free():
    scene = tiny_scene(duration_s=15.0, operator={"altitude_m": 1.0, "speed_mps": 0.5,
                                                  "waypoints_m": [[1.0, 0.0, 1.0]]})
    flown, free = fly_scene(scene, 3), fly_scene(scene, 3, with_obstacles=False)
    assert flown.completed and flown.waypoints_reached == 1 and flown.time_s is not None
    assert free.time_s is not None and 3.0 < free.time_s < 12.0  # climb to 1 m, 0.5 m forward, land
    assert flown.time_s < 1.5 * free.time_s  # the wall 2 m beyond the waypoint hardly matters
    assert free.min_clearance_m == pytest.approx(2.6 - 1.0 - BODY_HALF_HEIGHT_M, abs=0.1)  # only the ceiling
    assert flown.min_floor_m is not None and not flown.collided and not flown.floor_contact


# --- closed-loop flights of the suite ----------------------------------------------------------------------

CI_SCENES = ("thin_pole", "zigzag_1_5", "door_1_1_30deg", "door_1_2_0deg", "pillars_0_5", "corridor_1_3",
             "beam_flight_height", "appear_in_flight", "dead_end_0_7", "sidestep_into_box", "backward_into_wall")
"""One scene of each class (two doors), one seed: about 40 s of wall time on the 2-core machine (2 processes)."""
CI_TRAP_DURATION_S = 25.0
"""A trap flies until duration_s whatever happens; in CI it is cut to this (long after the vehicle has been
stopped at the closed end), so that the run stays within its budget."""
MUST_COMPLETE = ("thin_pole", "beam_flight_height", "corridor_1_3", "appear_in_flight", "pillars_0_5",
                 "door_1_2_0deg", "zigzag_1_5")
"""Scenes of CI_SCENES the avoidance completes in every seed of the full suite today (docs/occupancy.md,
Scenario suite). Not the 30 degree door: its seed 410 (the one flown here) holds in the door's mouth and
is through after the scene's limit (What remains). The 1.2 m zig-zag, completed in every seed since
session 10, is not in CI_SCENES: its flight (3.5 times the obstacle-free one) would double the run."""
NARROW_PASSAGES = ("door_1_1_30deg", "corridor_1_3")
"""Narrower than the planning clearance: flown on the hard margin, where the memory of the walls beside
the body (seen seconds earlier, drifting with the velocity estimate) decides."""


def ci_scenes(names) -> list:
    scenes = []
    for name in names:
        scene = load_scene(SUITE / f"{name}.toml")
        if not scene.expect_complete:
            scene = scene.model_copy(update={"duration_s": min(scene.duration_s, CI_TRAP_DURATION_S)})
        scenes.append(scene)
    return scenes


def check(summaries: list[scenarios.SceneSummary]) -> None:
    lines = scenarios.failures(summaries)
    assert not lines, "\n" + scenarios.table(summaries) + "\n" + "\n".join(lines)


def test_ci_sized_run_no_collision_and_completion_where_a_way_exists():
    scenes = ci_scenes(CI_SCENES)
    started = time.perf_counter()
    results = scenarios.fly_all(scenes, seeds=1, jobs=2, references=False)
    wall = time.perf_counter() - started
    assert wall < 90.0, f"the CI-sized run took {wall:.0f} s: keep it near its 35 s budget"
    summaries = scenarios.summarise(scenes, results)
    report = scenarios.table(summaries) + "\n" + "\n".join(scenarios.failures(summaries))
    for summary in summaries:
        name = summary.scene.name
        for flight in summary.flights:
            assert flight.error is None and not flight.floor_contact and not flight.collided, report
            if name in MUST_COMPLETE:
                assert flight.completed, report


def test_narrow_passages_are_flown_without_contact_with_a_perfect_estimate():
    scenes = ci_scenes(NARROW_PASSAGES)
    results = scenarios.fly_all(scenes, seeds=1, jobs=2, realism=IDEAL, references=False)
    for summary in scenarios.summarise(scenes, results):
        for flight in summary.flights:
            assert flight.error is None and not flight.collided and not flight.floor_contact, \
                scenarios.table([summary])


def test_the_pillar_field_is_completed_with_a_perfect_estimate():
    # Between two pillars whose memory is a little too near on one side, the planning margin stopped the
    # way ahead at this height but not at the heights above and below (judged without that margin), so
    # every height looked like an opening: the vehicle climbed and sank in place until the time ran out.
    scenes = ci_scenes(("pillars_0_5",))
    results = scenarios.fly_all(scenes, seeds=1, jobs=1, realism=IDEAL, references=False)
    for summary in scenarios.summarise(scenes, results):
        for flight in summary.flights:
            assert flight.completed and not flight.collided, scenarios.table([summary])


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("COMPANIOND_FULL_SCENARIOS") != "1",
                    reason="the full scenario suite (about 4 min): COMPANIOND_FULL_SCENARIOS=1 or make scenarios")
def test_full_suite_no_collision_and_completion_where_a_way_exists():
    scenes = scenarios.load_scenes(scenarios.scene_paths([SUITE]))
    results = scenarios.fly_all(scenes, seeds=scenarios.DEFAULT_SEEDS, jobs=2, references=False)
    check(scenarios.summarise(scenes, results))
