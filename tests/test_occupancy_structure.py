"""Structure of occupancy/: no import circles, and the avoidance's kernels against their NumPy references.

Why: a module that imports one that imports it back works or fails depending on which is imported
first (and hides a dependency the design forbids: the map must not know the avoidance). And an
obstacle that the avoidance leaves out is flown into as if it were free space, so the gathering of
columns near the vehicle must be complete however dense the map is (an old fixed buffer of 8192
rows dropped, silently, every bin past the 8192nd in scan order); the column buffer now has a row
per column of S, and the kernels agree with plain NumPy on dense random maps.
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companiond.kernels import KERNEL_MODULES
from occupancy import _avoid_kernels as ak
from occupancy import reference as ref
from occupancy.avoidance import Avoidance, AvoidanceSettings, OperatorCommand
from occupancy.geometry import Region
from occupancy.map import ObstacleMap

PACKAGE = Path(__file__).resolve().parent.parent / "occupancy"


def module_name(path: Path) -> str:
    return "occupancy" if path.name == "__init__.py" else f"occupancy.{path.stem}"


def occupancy_imports(path: Path, modules: set[str]) -> set[str]:
    """The occupancy modules `path` imports anywhere in it (module level or inside functions)."""
    this = module_name(path)
    package = this if path.name == "__init__.py" else "occupancy"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name in modules}
        elif isinstance(node, ast.ImportFrom):
            base = package if node.level else (node.module or "")
            if node.level and node.module:
                base = f"{package}.{node.module}"
            if base in modules:
                found.add(base)
            # `from occupancy import map` imports the submodule occupancy.map
            found |= {f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in modules}
    return found - {this}


def import_graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.glob("*.py"))
    modules = {module_name(p) for p in paths}
    return {module_name(p): occupancy_imports(p, modules) for p in paths}


def test_no_occupancy_module_imports_one_that_imports_it_back() -> None:
    graph = import_graph()
    assert graph["occupancy.avoidance"] >= {"occupancy.map"}  # the check sees real imports

    def cycle_from(start: str) -> list[str] | None:
        stack = [(start, [start])]
        while stack:
            node, path = stack.pop()
            for target in graph[node]:
                if target == start:
                    return path + [start]
                if target not in path:
                    stack.append((target, path + [target]))
        return None

    cycles = [cycle for cycle in map(cycle_from, graph) if cycle]
    assert not cycles, " ; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("module", sorted(import_graph()))
def test_each_occupancy_module_imports_alone_in_a_fresh_interpreter(module: str) -> None:
    code = f"import importlib; importlib.import_module({module!r})"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            cwd=PACKAGE.parent)
    assert result.returncode == 0, result.stderr


def test_warming_up_the_map_does_not_load_the_avoidance() -> None:
    """The daemon warms up both; each module's warm_up covers its own kernels, nothing else."""
    code = ("import sys, occupancy.map as m; m.warm_up(); "
            "assert 'occupancy.avoidance' not in sys.modules, 'map.warm_up imported the avoidance'")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                            cwd=PACKAGE.parent)
    assert result.returncode == 0, result.stderr
    assert {"occupancy.map", "occupancy.avoidance"} <= set(KERNEL_MODULES)


# --- the avoidance's kernels against their references -----------------------------------------

def random_state(rng: np.random.Generator, region: Region, density: float) -> tuple[np.ndarray, np.ndarray]:
    prob = np.full(region.shape, 1e-6, dtype=np.float32)
    mask = rng.random(region.shape) < density
    prob[mask] = rng.uniform(0.05, 0.99, int(mask.sum())).astype(np.float32)
    known = rng.uniform(0.0, 1.0, region.shape).astype(np.float32)
    return prob, known


def random_pose(rng: np.random.Generator) -> np.ndarray:
    heading = float(rng.uniform(-math.pi, math.pi))
    return np.array([*rng.uniform(-0.25, 0.25, 2), float(rng.uniform(-0.2, 0.2)), math.cos(heading), math.sin(heading)])


SLICES = np.array([[-0.25, 0.25, -0.1, 0.1, -0.25, 0.25, -0.1, 0.1, math.inf, -math.inf],
                   [-0.9, 0.25, -0.1, 0.1, -0.9, -0.4, -0.75, -0.55, -0.9, -0.15],
                   [-0.25, 0.9, -0.1, 0.1, 0.4, 0.9, 0.55, 0.75, 0.15, 0.9]])


@pytest.mark.parametrize("seed", range(3))
def test_column_summary_gathers_every_column_of_a_dense_map_like_numpy(seed: int) -> None:
    rng = np.random.default_rng(50 + seed)
    region = Region()
    m = ObstacleMap(region)
    prob, known = random_state(rng, region, 0.3)
    pose = random_pose(rng)
    avoidance = Avoidance(m)
    ring_half = avoidance._ring_half
    out = avoidance._columns  # one row per column of S (and a measured door's sides): nothing can be left out
    assert len(out) >= region.n_rho * region.n_psi
    floor_z = 0.6
    count = ak.column_summary(prob, known, pose, 3.5, SLICES, floor_z, -math.inf, 0.25, 0.3, m.ring_rho, ring_half,
                              m.sector_cos, m.sector_sin, m.layer_z, out)
    expected = ref.column_summary(prob, known, region, pose, 3.5, SLICES, floor_z, -math.inf, 0.25, 0.3, ring_half)
    assert count == len(expected) > 1000
    np.testing.assert_allclose(out[:count], expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_sweep_matches_the_reference(seed: int) -> None:
    rng = np.random.default_rng(70 + seed)
    n = 400
    cols = np.column_stack([rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(0.05, 0.16, n), rng.integers(0, 8, n),
                            rng.integers(0, 8, n), rng.integers(0, 8, n), rng.integers(0, 8, n),
                            rng.integers(0, 8, n)]).astype(np.float64)
    cols[:, 5] = cols[:, 5].astype(int) & cols[:, 3].astype(int)  # at the end height only where occupied
    directions = np.linspace(-math.pi, math.pi, 37)[:-1]
    climb_run = np.array([0.0, 0.6, 0.6])
    got = [np.empty((len(directions), 3)) for _ in range(4)]
    radii = (0.45, 0.38, 0.41, 0.1, 0.35, -0.3, 0.45, 0.35, 0.67)  # plan, hard, squeeze, known, flank (and its
    # cosine), front, body, standoff
    ak.sweep(cols, n, np.cos(directions), np.sin(directions), *radii, math.cos(0.5), 3.0, climb_run, 1.17, *got)
    expected = ref.sweep(cols, directions, 3, *radii, math.cos(0.5), 3.0, climb_run, 1.17)
    for kernel_run, reference_run in zip(got, expected, strict=True):
        np.testing.assert_allclose(kernel_run, reference_run, rtol=1e-12, atol=1e-12)


def test_a_passage_narrower_than_the_planning_clearance_slows_and_one_narrower_than_the_squeeze_margin_stops():
    # Door edges 1.0 m ahead; forward (direction 0) passes them at lateral 0.47 m (between the squeeze
    # radius 0.44 and the planning radius 0.5, each plus the column's half 0.02), at 0.44 (between the
    # hard radius 0.41 and the squeeze radius) or at 0.40 (inside the hard radius).
    def runs(laterals: tuple[float, ...], standoff: float = 0.2, view_cos: float = 0.85,
             alongside: tuple[float, ...] = ()) -> tuple[float, float]:
        # occupied at this height and (no climb: the same) at the end height; `alongside`: columns beside
        # the body (x = 0)
        cols = np.array([[1.0, y, 0.02, 1, 0, 1, 0, 0] for y in laterals]
                        + [[0.0, y, 0.02, 1, 0, 1, 0, 0] for y in alongside], dtype=np.float64)
        out = [np.empty((1, 1)) for _ in range(4)]
        ak.sweep(cols, len(cols), np.array([1.0]), np.array([0.0]), 0.5, 0.41, 0.44, 0.1, 0.35, -0.5, 0.45, 0.4,
                 standoff, view_cos, 3.0, np.zeros(1), 1.0, *out)
        expected = ref.sweep(cols, np.array([0.0]), 1, 0.5, 0.41, 0.44, 0.1, 0.35, -0.5, 0.45, 0.4, standoff,
                             view_cos, 3.0, np.zeros(1), 1.0)
        for got, want in zip(out, expected, strict=True):
            np.testing.assert_allclose(got, want)
        return float(out[0][0, 0]), float(out[3][0, 0])

    entered = 1.0 - math.sqrt(0.52**2 - 0.47**2)  # where the body enters the edges' planning margin
    free, squeeze = runs((-0.47, 0.47))
    assert free == 3.0 and squeeze == pytest.approx(entered)  # a passage: not a stop, a slow-down
    free, squeeze = runs((-0.47, 0.47), standoff=0.6)
    assert free == 3.0 and squeeze == pytest.approx(0.4)  # in view: slowed from the standoff already
    free, squeeze = runs((0.47,))
    assert free == pytest.approx(entered) and squeeze == 3.0  # one side only: passed with the clearance
    free, squeeze = runs((-0.40, 0.40))
    assert free < 1.0 and squeeze == 3.0  # within the hard margin: a stop
    free, squeeze = runs((-0.44, 0.44))  # beyond the hard margin but not the squeeze margin (0.44 + 0.02)
    assert free == pytest.approx(1.0 - math.sqrt(0.52**2 - 0.44**2)) and squeeze == 3.0  # stopped at the margin
    # Too narrow, out of the camera's view (a door whose edges it loses on the way in): the vehicle waits
    # the standoff in front of it, not at its margin with the body half inside.
    free, squeeze = runs((-0.44, 0.44), standoff=0.6, view_cos=0.99)
    assert free == pytest.approx(0.4) and squeeze == 3.0
    free, squeeze = runs((0.44,), standoff=0.6, view_cos=0.99)  # one side: a corner, passed at the margin
    assert free == pytest.approx(1.0 - math.sqrt(0.52**2 - 0.44**2)) and squeeze == 3.0
    free, squeeze = runs((-0.47, 0.47), standoff=0.6, view_cos=0.99)  # wide enough to squeeze: entered
    assert free == 3.0 and squeeze == pytest.approx(entered)
    # Already inside a passage that narrow (its edges beside the body on both sides): on through, each
    # edge held off at the planning margin as it comes, not stopped where the vehicle already is.
    free, squeeze = runs((-0.44, 0.44), standoff=0.6, view_cos=0.99, alongside=(-0.44, 0.44))
    assert free == pytest.approx(1.0 - math.sqrt(0.52**2 - 0.44**2)) and squeeze == 3.0
    free, squeeze = runs((-0.44, 0.44), standoff=0.6, view_cos=0.99, alongside=(0.44,))  # one side: not in it
    assert free == pytest.approx(0.4) and squeeze == 3.0


@pytest.mark.parametrize("start_inside", (False, True))
@pytest.mark.parametrize("unknown_blocks", (True, False))
@pytest.mark.parametrize("seed", range(3))
def test_the_way_planner_matches_a_plain_dijkstra(seed: int, unknown_blocks: bool, start_inside: bool) -> None:
    rng = np.random.default_rng(90 + seed)
    n = 120
    cols = np.column_stack([rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(0.05, 0.16, n), rng.integers(0, 2, n),
                            rng.integers(0, 2, n), np.zeros(n), np.zeros(n), np.zeros(n)]).astype(np.float64)
    if start_inside:  # the vehicle inside an edge's blocked zone: the plan finds the way out, only out
        cols = np.vstack([cols[np.hypot(cols[:, 0], cols[:, 1]) > 0.6], [[0.15, 0.32, 0.06, 1, 0, 0, 0, 0]]])
    else:
        cols = cols[np.hypot(cols[:, 0], cols[:, 1]) > 0.6]  # a free start
    s = AvoidanceSettings()
    avoidance = Avoidance(ObstacleMap())
    out = np.empty(8)
    ak.plan(cols, len(cols), s.plan_cell_m, s.plan_half_cells, 0.38, 0.45, s.soft_cost, s.unknown_cost, 2.5, 0.0,
            math.nan, math.nan, s.keep_m, s.kappa, s.min_gain_m, s.soft_gain_m, s.lookahead_m, 0.5, unknown_blocks, 0.5,
            avoidance._grid, avoidance._factor, avoidance._dist, avoidance._length, avoidance._pred,
            avoidance._heap_cost, avoidance._heap_node, out)
    grid, factor = ref.plan_raster(cols, s.plan_cell_m, s.plan_half_cells, 0.38, 0.45, unknown_blocks, s.soft_cost,
                                   (2.5, 0.0), 0.5)
    np.testing.assert_array_equal(avoidance._grid, grid)
    soft = grid == 1
    np.testing.assert_allclose(avoidance._factor[soft], factor[soft], rtol=1e-12)
    blocked = grid == 2
    np.testing.assert_allclose(avoidance._factor[blocked], factor[blocked], rtol=1e-12, atol=1e-12)
    assert np.all(factor[soft] >= 1.0) and np.all(factor[soft] <= s.soft_cost + 1e-9)
    dist = ref.plan_distances(grid, s.plan_cell_m, factor, s.unknown_cost, s.soft_cost)
    reachable = np.isfinite(dist)
    np.testing.assert_allclose(np.where(reachable, avoidance._dist, 0.0), np.where(reachable, dist, 0.0),
                               rtol=1e-9, atol=1e-9)
    assert np.array_equal(np.isfinite(avoidance._dist), np.isfinite(dist))
    half = s.plan_half_cells
    # Blocked cells are reached only from the vehicle's own blocked zone, each less deep than the start.
    assert (grid[half, half] == 2) == start_inside
    if start_inside:
        assert np.any(reachable & ~blocked)
        assert np.all(factor[reachable & blocked] <= factor[half, half])
    else:
        assert not np.any(reachable & blocked)
    # The path lengths: at least the straight line, at most the cost (every factor is 1 or more).
    a, b = np.meshgrid(np.arange(grid.shape[0]), np.arange(grid.shape[0]), indexing="ij")
    length = avoidance._length
    assert np.array_equal(np.isfinite(length), reachable)
    straight = np.hypot(a - half, b - half) * s.plan_cell_m
    assert np.all(length[reachable] >= straight[reachable] - 1e-9)
    assert np.all(length[reachable] <= dist[reachable] + 1e-9)
    # The target is the reachable cell nearest the goal (with the path-length term), and reachable.
    ta, tb = round(out[1] / s.plan_cell_m) + half, round(out[2] / s.plan_cell_m) + half
    assert np.isfinite(dist[ta, tb])
    to_goal = np.hypot((a - half) * s.plan_cell_m - 2.5, (b - half) * s.plan_cell_m)
    score = np.where(((grid == 1) & (2.5 - to_goal < s.soft_gain_m)) | blocked, np.inf, to_goal + s.kappa * length)
    score[half, half] = 2.5  # staying: the score a way must beat
    assert score[ta, tb] == pytest.approx(np.min(score), abs=1e-9)
    # The optimistic plan names the first unknown cell on its path (where to look); the strict one none.
    if unknown_blocks:
        assert math.isnan(out[6])
    elif math.isfinite(out[6]):
        ua, ub = round(out[6] / s.plan_cell_m) + half, round(out[7] / s.plan_cell_m) + half
        assert grid[ua, ub] == 3 and np.isfinite(dist[ua, ub]) and dist[ua, ub] <= dist[ta, tb] + 1e-9
        assert math.hypot(out[6], out[7]) >= 0.5 - 1e-9


def test_a_way_that_gains_less_than_its_detour_costs_is_no_way() -> None:
    """A pocket open only behind the vehicle, a wall beyond its front: the space between them is 1.2 m
    nearer the goal but 9 m of path away (kappa times that is more): staying scores better, no way (a
    vehicle followed such a way in a gap's mouth for 30 s, and drifted onto a wall)."""
    def line(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
        n = round(math.hypot(x1 - x0, y1 - y0) / 0.05) + 1
        return [[x0 + (x1 - x0) * t, y0 + (y1 - y0) * t, 0.05, 1, 0, 1, 0, 0] for t in np.linspace(0.0, 1.0, n)]

    s = AvoidanceSettings()
    avoidance = Avoidance(ObstacleMap())
    out = np.empty(8)

    def plan(cols: np.ndarray) -> np.ndarray:
        ak.plan(cols, len(cols), s.plan_cell_m, s.plan_half_cells, 0.41, 0.7, s.soft_cost, s.unknown_cost, 2.5, 0.0,
                math.nan, math.nan, s.keep_m, s.kappa, s.min_gain_m, s.soft_gain_m, s.lookahead_m, 0.5, True, 0.5,
                avoidance._grid, avoidance._factor, avoidance._dist, avoidance._length, avoidance._pred,
                avoidance._heap_cost, avoidance._heap_node, out)
        return out

    pocket = line(0.5, -0.8, 0.5, 0.8) + line(-2.0, 0.8, 0.5, 0.8) + line(-2.0, -0.8, 0.5, -0.8)
    assert plan(np.array(pocket + line(1.7, -3.3, 1.7, 3.3)))[0] == 0.0
    half = s.plan_half_cells
    assert avoidance._length[half + 12, half] > 8.0  # reachable, round the back, 1.3 m from the goal
    assert plan(np.array(pocket))[0] == 1.0  # with room beyond, the detour gains enough: a way


def wall_with_a_gap() -> ObstacleMap:
    """A wall 1.5 m ahead with a 1.4 m gap to the left (+y), everything else known free."""
    region = Region()
    obstacle_map = ObstacleMap(region)
    c = region.centres_h()
    wall = (np.abs(c[..., 0] - 1.5) < 0.06) & ((c[..., 1] > -2.5) & (c[..., 1] < 0.3) | (c[..., 1] > 1.7)) \
        & (np.abs(c[..., 2]) < 1.0)
    obstacle_map.prob[wall] = 0.95
    obstacle_map.known[~wall] = 1.0
    return obstacle_map


def test_the_way_goes_through_a_gap_in_a_wall_seen_free() -> None:
    """A wall 1.5 m ahead with a 1.4 m gap to the left and known free space: the way turns to the gap."""
    result = Avoidance(wall_with_a_gap()).step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 0.033, 1.0)
    assert not result.blocked and result.way_offset_rad > math.radians(10)  # toward +y: the gap
    assert result.passive_h_mps[1] > 0.0


def test_a_way_the_vehicle_does_not_get_on_along_is_given_up_for_a_search() -> None:
    """The gap of the test above, but the vehicle does not move (what the motion rules or the active term
    would not fly, the estimate says it did not fly): after stuck_after_s the way counts as none for as
    long again, so the vehicle holds and the camera searches, then the way is tried again (never refused
    for good); moving (the map told of the motion), it keeps the way."""
    def flight(moving: bool) -> list[bool]:
        obstacle_map = wall_with_a_gap()
        avoidance = Avoidance(obstacle_map)
        blocked = []
        for _ in range(round(12.0 * 30)):
            result = avoidance.step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 1 / 30, 1.0)
            blocked.append(result.blocked)
            if moving:
                obstacle_map.predict((0.05, 0.0, 0.0), 0.0, 1 / 30)  # 5 cm/s: 0.2 m in 4 s
        return blocked

    settings = AvoidanceSettings()
    still = flight(moving=False)
    onset = round(settings.stuck_after_s * 30)
    assert not any(still[:onset - 1]) and all(still[onset + 1:2 * onset - 1]) and not any(still[2 * onset + 1:])
    assert not any(flight(moving=True))


def test_room_close_by_does_not_keep_a_vehicle_from_the_viewpoint_its_search_asks_for(monkeypatch) -> None:
    """Held inside an obstacle's planning clearance, the vehicle first goes where it has room; where that
    place is nearer than view_arrived_m (it is there already), the viewpoint the search asks for is still
    chosen. Until session 13 that case returned "wait here": the 1.2 m zig-zag's seed 203 searched 65 s
    0.47 m from a wall's end, the gap behind the end never in view, and ran out of its 120 s."""
    avoidance = Avoidance(ObstacleMap(Region()))
    asked: list[tuple[float, float]] = []

    def go_to_viewpoint(count: int, target: tuple[float, float]) -> tuple[float, float] | None:
        asked.append(target)
        return None if math.isnan(target[0]) else (0.3, -0.2)  # room: here already; the viewpoint: a trip

    monkeypatch.setattr(avoidance, "_go_to_viewpoint", go_to_viewpoint)
    monkeypatch.setattr(avoidance, "_nearest_gap_m", lambda count: 0.45)  # inside the planning clearance
    monkeypatch.setattr(type(avoidance.look), "searched_around", property(lambda look: True))
    avoidance._still_s = AvoidanceSettings().retreat_after_s
    assert avoidance._route_to_viewpoint(0, (1.3, -1.1)) == (0.3, -0.2)
    assert math.isnan(asked[0][0]) and asked[1:] == [(1.3, -1.1)]  # room first, then the viewpoint
    asked.clear()
    assert avoidance._route_to_viewpoint(0, None) is None and len(asked) == 1  # nothing to see: it waits
    monkeypatch.setattr(type(avoidance.look), "searched_around", property(lambda look: False))
    asked.clear()
    assert avoidance._route_to_viewpoint(0, (1.3, -1.1)) is None and len(asked) == 1  # search first


def test_a_passage_too_narrow_at_every_height_is_not_climbed_at_in_place() -> None:
    """Memory of two pillars either side, narrowing ahead below the squeeze margin at every height: the
    way ahead is stopped at this height and a climb changes nothing, so the vehicle neither climbs in
    place nor goes on; it waits. (The flight that bobbed up and down between two pillars for good is
    tests/test_scenarios.py: the pillar field with a perfect estimate.)"""
    region = Region()
    obstacle_map = ObstacleMap(region)
    c = region.centres_h()
    lateral = np.abs(c[..., 1])
    pillars = (lateral > 0.44) & (lateral < 0.62) & (np.abs(c[..., 0] - 0.2) < 0.3) & (np.abs(c[..., 2]) < 1.4)
    obstacle_map.prob[pillars] = 0.95
    obstacle_map.known[~pillars] = 1.0
    avoidance = Avoidance(obstacle_map)
    for _ in range(10):
        result = avoidance.step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 0.033, 1.0)
        assert result.climb_offset_mps == 0.0 and result.velocity_h_mps[2] == 0.0
        assert result.velocity_h_mps[0] <= 0.0


def test_unknown_space_is_not_free_and_seen_free_space_is_not_slowed() -> None:
    def strafe(seen: bool) -> float:
        """How far 3 s of a 0.5 m/s sideways command takes the vehicle (the map moved with the output)."""
        obstacle_map = ObstacleMap()
        if seen:
            obstacle_map.known[:] = 1.0
        avoidance = Avoidance(obstacle_map)
        travelled = 0.0
        for _ in range(90):
            obstacle_map.mark_footprint_free()
            out = avoidance.step(OperatorCommand((0.0, 0.5, 0.0), 0.0), 1 / 30, 1.0).velocity_h_mps
            obstacle_map.predict(out, 0.0, 1 / 30)
            travelled += out[1] / 30
        return travelled

    assert strafe(seen=False) < 0.15  # never seen: the body's front may reach barely past where it is
    assert strafe(seen=True) > 1.3  # seen free: 0.5 m/s (after the output's acceleration limit)


def test_the_column_buffer_holds_every_column_of_s() -> None:
    for region in (Region(), Region(n_psi=180), Region(rho_max_m=5.0, d_rho_m=0.05)):
        obstacle_map = ObstacleMap(region)
        obstacle_map.prob[:] = 0.9  # everything occupied: every column qualifies
        avoidance = Avoidance(obstacle_map)
        count = avoidance._summarise(np.zeros(len(AvoidanceSettings().climb_offsets_mps)), math.inf)
        assert count == region.n_rho * region.n_psi <= len(avoidance._columns)


@pytest.mark.parametrize("seed", range(4))
def test_the_viewpoint_is_the_best_scoring_place_in_sight_like_numpy(seed: int) -> None:
    """Where the vehicle goes to see past what blocks it: of the reachable places seen free with room
    around them, in range of the unknown point and in sight of it, the one with the least path cost
    plus distance; its route starts on the seen-free path to it."""
    rng = np.random.default_rng(300 + seed)
    n = 60
    cols = np.column_stack([rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(0.05, 0.16, n), rng.integers(0, 2, n),
                            rng.integers(0, 2, n), np.zeros(n), np.zeros(n), np.zeros(n)]).astype(np.float64)
    cols = cols[np.hypot(cols[:, 0], cols[:, 1]) > 0.8]
    s = AvoidanceSettings()
    a = Avoidance(ObstacleMap())
    ak.plan(cols, len(cols), s.plan_cell_m, s.plan_half_cells, 0.41, 0.65, s.soft_cost, s.unknown_cost, 2.5, 0.0,
            math.nan, math.nan, s.keep_m, s.kappa, s.min_gain_m, s.soft_gain_m, s.lookahead_m, 0.5, True, 0.5, a._grid,
            a._factor, a._dist, a._length, a._pred, a._heap_cost, a._heap_node, np.empty(8))
    half, cell = s.plan_half_cells, s.plan_cell_m
    for ux, uy in ((2.0, 1.0), (-1.5, 2.2), (0.5, -2.5), (math.nan, math.nan)):
        out = np.empty(5)
        ak.viewpoint(cols, len(cols), cell, half, a._grid, a._dist, a._length, a._pred, ux, uy, 0.97, 2.0,
                     s.lookahead_m, out)
        score = ref.viewpoint_scores(cols, a._grid, a._dist, cell, half, ux, uy, 0.97, 2.0)
        if not np.isfinite(score).any():
            assert out[0] == 0.0
            continue
        assert out[0] == 1.0
        va, vb = round(out[1] / cell) + half, round(out[2] / cell) + half
        assert score[va, vb] == pytest.approx(score.min(), abs=1e-9)
        # The route's lookahead point lies on the path to it: its predecessor chain reaches the vehicle's
        # cell, and it is lookahead_m along (or the viewpoint itself, nearer than that).
        la, lb = round(out[3] / cell) + half, round(out[4] / cell) + half
        assert a._length[la, lb] >= s.lookahead_m - 1e-9 or (la, lb) == (va, vb)
        node, chain = va * a._grid.shape[0] + vb, set()
        while node >= 0:
            chain.add(node)
            node = a._pred[node // a._grid.shape[0], node % a._grid.shape[0]]
        assert la * a._grid.shape[0] + lb in chain and half * a._grid.shape[0] + half in chain


def test_a_wall_between_blocks_the_sight_and_a_way_round_it_does_not() -> None:
    wall = np.array([[1.0, y, 0.06, 1, 0, 0, 0, 0] for y in np.arange(-1.0, 1.01, 0.1)], dtype=np.float64)
    cases = ((0.0, 0.0, False), (0.0, 1.8, False), (0.0, 3.0, True), (0.0, -3.0, True), (1.6, 0.0, True))
    for vx, vy, visible in cases:
        assert ak._in_sight(wall, len(wall), vx, vy, 2.0, 0.0, 0.1) == visible
        assert ref.in_sight(wall, vx, vy, 2.0, 0.0, 0.1) == visible
