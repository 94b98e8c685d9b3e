"""Structure of occupancy/: no import circles, and the avoidance considers every obstacle bin.

Why: a module that imports one that imports it back works or fails depending on which is imported
first (and hides a dependency the design forbids: the map must not know the avoidance). And an
obstacle that the avoidance leaves out of (21) is flown into as if it were free space, so the
gathering of obstacles near the vehicle must be complete however dense the map is; the old fixed
buffer of 8192 rows dropped, silently, every bin past the 8192nd in scan order (the outer rings).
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
from occupancy import _kernels as k
from occupancy import reference as ref
from occupancy.avoidance import Avoidance, AvoidanceResult, AvoidanceSettings, OperatorCommand
from occupancy.geometry import Region
from occupancy.map import ObstacleMap

PACKAGE = Path(__file__).resolve().parent.parent / "occupancy"
OLD_CAP = 8192
"""The fixed number of obstacle rows the avoidance used to gather (AvoidanceSettings.max_obstacles)."""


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


# --- every obstacle bin within reach is gathered -------------------------------------------------

def near_mask(prob: np.ndarray, region: Region, pose: np.ndarray, p_min: float, reach_m: float, z_lo: float,
              z_hi: float) -> np.ndarray:
    """Plain NumPy: which bins have p > p_min, lie within reach_m of the vehicle (horizontally, in H)
    and have z in [z_lo, z_hi]."""
    h = ref.to_h(region, pose)
    within = h[..., 0] ** 2 + h[..., 1] ** 2 <= reach_m ** 2
    return (prob > p_min) & within & (h[..., 2] >= z_lo) & (h[..., 2] <= z_hi)


def near_obstacles_numpy(prob: np.ndarray, region: Region, pose: np.ndarray, p_min: float, reach_m: float,
                         z_lo: float, z_hi: float) -> np.ndarray:
    """The rows near_obstacles must produce: (x, y, z in H, log(1 - p)) of every bin of near_mask, in
    the kernel's scan order (ring, sector, layer: C order)."""
    keep = near_mask(prob, region, pose, p_min, reach_m, z_lo, z_hi)
    return np.column_stack([ref.to_h(region, pose)[keep], np.log1p(-prob[keep].astype(np.float64))])


def dense_map(rng: np.random.Generator, region: Region, density: float) -> np.ndarray:
    prob = np.full(region.shape, 1e-6, dtype=np.float32)
    mask = rng.random(region.shape) < density
    prob[mask] = rng.uniform(0.3, 0.99, int(mask.sum())).astype(np.float32)
    return prob


@pytest.mark.parametrize("seed", range(3))
def test_near_obstacles_gathers_every_bin_of_a_dense_map(seed: int) -> None:
    rng = np.random.default_rng(50 + seed)
    region = Region()
    m = ObstacleMap(region)
    prob = dense_map(rng, region, 0.8)
    heading = float(rng.uniform(-math.pi, math.pi))
    pose = np.array([*rng.uniform(-0.25, 0.25, 2), float(rng.uniform(-0.2, 0.2)), math.cos(heading), math.sin(heading)])
    reach, z_lo, z_hi = 1.85, -1.025, 0.925  # a 1 m/s command: 0.5 + 1.25 + 0.1 m, z +- 0.725 m around S_R
    out = Avoidance(m)._obstacles  # the buffer the avoidance gathers into
    count = k.near_obstacles(prob, pose, 0.25, reach, z_lo, z_hi, m.ring_rho, m.sector_cos, m.sector_sin,
                             m.layer_z, out)
    expected = near_obstacles_numpy(prob, region, pose, 0.25, reach, z_lo, z_hi)
    assert count == len(expected) > OLD_CAP
    np.testing.assert_allclose(out[:count, :3], expected[:, :3], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[:count, 3], expected[:, 3], rtol=1e-6)  # log1p of a float32 in the kernel
    # Into a smaller buffer the kernel still counts every bin, so the caller can tell.
    small = np.empty((OLD_CAP, 4))
    assert k.near_obstacles(prob, pose, 0.25, reach, z_lo, z_hi, m.ring_rho, m.sector_cos, m.sector_sin,
                            m.layer_z, small) == count
    np.testing.assert_array_equal(small, out[:OLD_CAP])


def test_the_chosen_candidates_collision_cost_counts_every_bin() -> None:
    """The collision part of (21) for the candidate chosen over a map crowded with bins that come first
    in scan order, recomputed in plain NumPy over every bin of S (no reach pre-selection at all)."""
    rng = np.random.default_rng(60)
    region = Region(n_psi=180)
    obstacle_map = ObstacleMap(region)
    obstacle_map.prob[:] = dense_map(rng, region, 0.02)
    obstacle_map.prob[clutter_no_candidate_reaches(region)] = 0.9
    s = AvoidanceSettings()
    result = Avoidance(obstacle_map, s).step(OperatorCommand((1.0, 0.0, 0.0), 0.0), 0.033)
    everything = near_obstacles_numpy(obstacle_map.prob, obstacle_map.region, obstacle_map.pose, s.p_min, math.inf,
                                      -math.inf, math.inf)
    times = np.arange(1, s.steps + 1) * (s.horizon_s / s.steps)
    displacements = np.asarray(result.passive_h_mps)[None, None, :] * times[None, :, None]
    r = region
    expected = ref.candidate_costs(everything, displacements, r.restricted_rho_m, r.restricted_z_min_m,
                                   r.restricted_z_max_m, s.w_t)[0]
    assert near_mask(obstacle_map.prob, region, obstacle_map.pose, s.p_min, 1.85, -1.025, 0.925).sum() > OLD_CAP
    assert result.collision_cost > 0.0  # the random obstacles do cost something
    assert result.collision_cost == pytest.approx(expected, rel=1e-9)


def wall_ahead(region: Region) -> np.ndarray:
    """A wall 1.45 m ahead (ring 14), 30 degrees wide, higher and lower than any climb reaches: the
    straight, full-speed candidate would have it in S_R after 1 s, climbing or not."""
    c = region.centres_h()
    rho, psi = np.hypot(c[..., 0], c[..., 1]), np.arctan2(c[..., 1], c[..., 0])
    return (np.abs(rho - 1.45) < 0.01) & (np.abs(psi) < math.radians(15.0)) & (c[..., 2] > -0.9) & (c[..., 2] < 0.8)


def clutter_no_candidate_reaches(region: Region) -> np.ndarray:
    """Bins within near_obstacles' reach that no candidate can bring into S_R: behind the vehicle
    (every candidate moves forward or sideways), and in the two layers just beyond the largest climb."""
    c = region.centres_h()
    behind = c[..., 0] < -0.6
    out_of_climb = (np.abs(c[..., 2] + 0.95) < 0.01) | (np.abs(c[..., 2] - 0.85) < 0.01)
    return (behind & (c[..., 2] > -1.0) & (c[..., 2] < 0.9)) | out_of_climb


def test_a_wall_past_the_old_8192_bins_in_scan_order_is_avoided_as_without_the_clutter() -> None:
    region = Region(n_psi=180)  # a finer map: 180 sectors of 2 degrees
    wall, clutter = wall_ahead(region), clutter_no_candidate_reaches(region)
    command = OperatorCommand((1.0, 0.0, 0.0), 0.0)

    def step(occupied: np.ndarray) -> tuple[AvoidanceResult, np.ndarray]:
        obstacle_map = ObstacleMap(region)
        obstacle_map.prob[occupied] = 0.9
        return Avoidance(obstacle_map).step(command, 0.033), obstacle_map.prob

    alone, _ = step(wall)
    cluttered, prob = step(wall | clutter)
    # The scene is the one the old buffer got wrong: the wall's first bin comes after the 9000th.
    gathered = near_mask(prob, region, np.array([0.0, 0.0, 0.0, 1.0, 0.0]), 0.25, 1.85, -1.025, 0.925)
    scan_position = np.cumsum(gathered.ravel()).reshape(gathered.shape) - 1
    assert gathered.sum() > OLD_CAP and scan_position[wall & gathered].min() > 9000
    # The wall is seen (no straight full-speed flight into it), and the clutter changes nothing.
    assert (alone.direction_offset_rad, alone.speed_scale) != (0.0, 1.0), alone
    assert cluttered == alone


def test_a_buffer_too_small_fails_loudly() -> None:
    obstacle_map = ObstacleMap()
    obstacle_map.prob[wall_ahead(obstacle_map.region)] = 0.9
    avoidance = Avoidance(obstacle_map)
    avoidance._obstacles = np.empty((3, 4))  # what a wrong bound would do
    with pytest.raises(RuntimeError, match="buffer holds 3"):
        avoidance.step(OperatorCommand((1.0, 0.0, 0.0), 0.0), 0.033)
