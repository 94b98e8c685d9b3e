"""The map's registration onto a keyframe (occupancy/registration.py): kernels against NumPy, and what a
user relies on: the velocity estimate's drift taken out where the camera sees surfaces that fix it,
nothing invented where they do not."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from occupancy import _register_kernels as rk
from occupancy import reference
from occupancy.geometry import DepthCamera
from occupancy.map import BofSettings, ObstacleMap, pooled_camera
from occupancy.registration import Registration, RegistrationSettings
from sim.depth_camera import Box, DepthRenderer, World, rotated_wall, wall_ahead

CAMERA = DepthCamera.xtion(320)
GRID = pooled_camera(CAMERA, 2)
SETTINGS = RegistrationSettings()

WALL_AND_CORNER = World((wall_ahead(2.2), rotated_wall((1.2, -1.8), math.radians(60), 3.0)))
"""A wall ahead (fixes motion toward it) and a wall at 60 degrees (fixes the rest): every direction."""
WALL_ONLY = World((wall_ahead(2.0, width_m=20.0),))
"""A flat wall: it fixes motion across it and says nothing about motion along it."""
WALL_WITH_END = World((Box((2.0, -3.0, -2.5), (2.15, 0.4, 0.0)), Box((1.4, -0.6, -2.0), (1.6, -0.3, 0.0))))
"""A cross wall ending 0.4 m right of the vehicle's line (a zig-zag's wall and its gap) and a box before
it: their ends fix the shift along the wall."""
WALL_INTO_MIN_RANGE = World((rotated_wall((0.3, -0.3), math.radians(40), 3.0),))
"""A wall across the view at 40 degrees from 0.5 m ahead-left to 2 m ahead-right: its near part is closer
than the camera's minimum range, where it returns nothing."""
WALL_ALONG_THE_VIEW = World((Box((0.3, 0.25, -3.0), (8.0, 0.45, 0.0)),))
"""A wall 0.25 m right of the vehicle, along its heading (a corridor's side): seen at a grazing angle, each
pixel along a row lies up to 0.2 m and more farther than the last."""


def _pooled(depth_mm: np.ndarray) -> np.ndarray:
    h, w = depth_mm.shape
    valid = np.where(depth_mm > 0, depth_mm, np.uint16(65535)).reshape(h // 2, 2, w // 2, 2).min(axis=(1, 3))
    return np.where(valid == 65535, 0, valid).astype(np.uint16)


def _surface(depth_mm: np.ndarray, R_gc: np.ndarray, t_g: np.ndarray) -> np.ndarray:
    rays = GRID.rays_c()
    out = np.zeros((7, GRID.width * GRID.height), dtype=np.float32)
    surf = np.array([0.5, 3.0, 0.85, -1e30, SETTINGS.baseline_px, SETTINGS.edge_m, SETTINGS.edge_jump_m,
                     SETTINGS.edge_range_max_m])
    rk.surface_points(depth_mm, np.ascontiguousarray(rays[..., 0]).reshape(-1),
                      np.ascontiguousarray(rays[..., 1]).reshape(-1), R_gc, t_g, surf, out)
    rk.surface_normals(GRID.height, GRID.width, surf, out)
    rk.surface_edges(depth_mm, surf, out)  # after the normals, as a keyframe's are made
    return out


def _frame(world: World, position_ned=(0.0, 0.0, -1.0), yaw=0.0, noise=0.0025, seed=0) -> np.ndarray:
    renderer = DepthRenderer(CAMERA, world, noise, 0.02, seed)
    return _pooled(renderer.render(np.asarray(position_ned, dtype=float), yaw))


@pytest.mark.parametrize("world", [WALL_AND_CORNER, WALL_WITH_END], ids=["corner", "ends"])
def test_surface_frame_kernel_matches_numpy(world):
    depth = _frame(world)
    R_gc, t_g = CAMERA.pose_h(0.02, -0.03)
    out = _surface(depth, R_gc, t_g)
    p, valid, normals = reference.surface_frame(depth, GRID.rays_c(), R_gc, t_g, 0.5, 3.0, 0.85, -1e30,
                                                SETTINGS.baseline_px, SETTINGS.edge_m)
    h, w = depth.shape
    edges = reference.surface_edges(depth, p, valid, SETTINGS.baseline_px, SETTINGS.edge_m, SETTINGS.edge_jump_m,
                                    SETTINGS.edge_range_max_m, 0.5, 3.0)
    assert np.array_equal(out[5].reshape(h, w) == 1.0, valid)
    np.testing.assert_allclose(out[:3].reshape(3, h, w).transpose(1, 2, 0)[valid], p[valid], atol=1e-4)
    kernel_normals = out[3:5].reshape(2, h, w).transpose(1, 2, 0)
    has_k, has_r = (kernel_normals != 0).any(-1), (normals != 0).any(-1)
    assert has_r.sum() > 1500  # the scene is mostly vertical surface
    assert (has_k != has_r).mean() < 0.002  # float32 against float64 at the thresholds' edges only
    both = has_k & has_r
    np.testing.assert_allclose(kernel_normals[both], normals[both], atol=1e-3)
    assert np.array_equal(out[6].reshape(h, w), edges)
    if world is WALL_WITH_END:  # the wall's end and both ends of the box before it
        assert (edges == 1).sum() > 40 and (edges == -1).sum() > 20


@pytest.mark.parametrize("world", [WALL_INTO_MIN_RANGE, WALL_ALONG_THE_VIEW], ids=["min-range", "grazing"])
def test_the_camera_s_limits_make_no_ends_and_true_motion_is_not_taken_out(world):
    # Where a surface comes closer than the minimum range the camera returns nothing, as past a wall's
    # end; along a wall seen at a grazing angle each pixel lies farther than the last by the jump. Taken
    # for ends, those places move with the camera, and registered onto them cancelled the vehicle's true
    # motion: 0.19-0.30 m in 3 s toward the first wall, 0.31-0.45 m along the second (session 13's code).
    depth = _frame(world)
    R_gc, t_g = CAMERA.pose_h(0.0, 0.0)
    out = _surface(depth, R_gc, t_g)
    h, w = depth.shape
    p, valid, _ = reference.surface_frame(depth, GRID.rays_c(), R_gc, t_g, 0.5, 3.0, 0.85, -1e30,
                                          SETTINGS.baseline_px, SETTINGS.edge_m)
    edges = reference.surface_edges(depth, p, valid, SETTINGS.baseline_px, SETTINGS.edge_m, SETTINGS.edge_jump_m,
                                    SETTINGS.edge_range_max_m, 0.5, 3.0)
    assert np.array_equal(out[6].reshape(h, w), edges)
    assert not edges.any()
    for velocity in ((0.15, 0.0), (-0.15, 0.0), (0.0, 0.1)):  # forward, backward, sideways
        errors, _ = _fly_biased(world, 3.0, bias_h=(0.0, 0.0), velocity_h=velocity)
        assert np.abs(errors).max() < 0.02, velocity


def test_register_kernel_matches_numpy():
    R_gc, t_g = CAMERA.pose_h(0.0, 0.0)
    key = _surface(_frame(WALL_WITH_END, seed=1), R_gc, t_g)
    moved = _frame(WALL_WITH_END, position_ned=(0.05, -0.03, -1.0), seed=2)
    current = _surface(moved, R_gc, t_g)  # computed at the old pose: off by the motion
    reg = np.array([GRID.fx, GRID.fy, GRID.cx, GRID.cy, 2, 40.0, 0.03, SETTINGS.min_edges, SETTINGS.edge_search_px])
    gates = np.array(SETTINGS.gates_m)
    result = np.zeros(8)
    rk.register(current, key, np.ascontiguousarray(R_gc.T), t_g, GRID.width, GRID.height, reg, gates, result)
    h, w = GRID.height, GRID.width
    shift, pairs, edges, overlap = reference.register(
        current[:3].T.reshape(h, w, 3).astype(np.float64), current[5].reshape(h, w) == 1,
        key[:3].T.reshape(h, w, 3).astype(np.float64), key[3:5].T.reshape(h, w, 2), R_gc, t_g, GRID.fx, GRID.fy,
        GRID.cx, GRID.cy, 2, 40.0, 0.03, gates, current[6].reshape(h, w), key[6].reshape(h, w), SETTINGS.min_edges,
        SETTINGS.edge_search_px)
    assert abs(result[2] - pairs) <= max(2, 0.002 * pairs)
    assert edges >= SETTINGS.min_edges and abs(result[6] - edges) <= 1
    assert abs(result[7] - overlap) <= max(2, 0.002 * overlap) and overlap >= pairs
    np.testing.assert_allclose(result[:2], shift, atol=2e-4)
    # and it measured the motion: the camera moved 5 cm forward and 3 cm left, the frame's points came as
    # much nearer and to the right; shifted by this they lie on the keyframe's surfaces
    assert result[0] == pytest.approx(0.05, abs=0.005) and result[1] == pytest.approx(-0.03, abs=0.005)


def _fly_biased(world: World, seconds: float, bias_h=(0.04, -0.04), velocity_h=(0.0, 0.0), yaw_rate=0.0,
                registration=True, blind=lambda t: False, seed=0):
    """Map fed with a biased velocity while the true vehicle moves at velocity_h (in H); the odometry's error."""
    settings = replace(BofSettings(), registration=RegistrationSettings(enabled=registration))
    obstacle_map = ObstacleMap(camera=CAMERA, settings=settings)
    renderer = DepthRenderer(CAMERA, world, 0.0025, 0.02, seed)
    rng = np.random.default_rng(seed)
    dt = 1.0 / 30.0
    position, yaw = np.array([0.0, 0.0, -1.0]), 0.0
    errors = []
    for n in range(round(seconds * 30.0)):
        t = n * dt
        if n:
            noise = rng.normal(0.0, 0.01, 2)
            estimate = (velocity_h[0] + bias_h[0] + noise[0], velocity_h[1] + bias_h[1] + noise[1], 0.0)
            obstacle_map.predict(estimate, yaw_rate, dt, 0.015)
        c, s = math.cos(yaw), math.sin(yaw)
        depth = renderer.render(position, yaw)
        if blind(t):
            depth = np.zeros_like(depth)
        obstacle_map.update(depth, 0.0, 0.0, 1.0)
        errors.append(obstacle_map.odometry[:2] - position[:2])
        position = position + np.array([c * velocity_h[0] - s * velocity_h[1], s * velocity_h[0] + c * velocity_h[1],
                                        0.0]) * dt
        yaw += yaw_rate * dt
    return np.array(errors), obstacle_map


def test_drift_is_taken_out_where_the_surfaces_fix_every_direction():
    errors, _ = _fly_biased(WALL_AND_CORNER, 10.0)
    assert np.hypot(*errors[-1]) < 0.03  # 0.4 m each way without
    errors_off, _ = _fly_biased(WALL_AND_CORNER, 10.0, registration=False)
    assert np.abs(errors_off[-1]).min() > 0.3


def test_moving_and_turning_through_recentres_the_drift_stays_bounded():
    errors, obstacle_map = _fly_biased(WALL_AND_CORNER, 8.0, velocity_h=(0.15, 0.0), yaw_rate=0.05)
    assert obstacle_map.recentres >= 3  # the keyframe went through the grid's resampling
    assert np.hypot(errors[:, 0], errors[:, 1]).max() < 0.05  # 0.45 m without


@pytest.mark.parametrize("along_mps", [0.0, 0.1, -0.15])
def test_a_flat_wall_corrects_across_it_and_invents_nothing_along_it(along_mps):
    # The vehicle moving along the wall too (a dead end's end wall, the vehicle sliding): the noise of a
    # flat wall's normals once passed for information along it and walked the map 0.5 m in 5 s.
    errors, _ = _fly_biased(WALL_ONLY, 8.0, velocity_h=(0.0, along_mps))
    assert np.abs(errors[:, 0]).max() < 0.02  # across the wall: the drift is gone
    along = errors[:, 1] - (-0.04) * np.arange(len(errors)) / 30.0  # the estimate's own drift along it ...
    assert np.abs(along).max() < 0.03  # ... untouched: no correction invented


def test_a_wall_s_end_in_view_fixes_the_drift_along_the_wall_too():
    errors, obstacle_map = _fly_biased(WALL_WITH_END, 8.0)
    assert np.hypot(*errors[-1]) < 0.03 and np.abs(errors[:, 1]).max() < 0.04  # 0.32 m along it without
    errors_flat, _ = _fly_biased(WALL_ONLY, 8.0)
    assert abs(errors_flat[-1][1]) > 0.25  # the same drift, and no end in view: nothing to fix it with


def test_a_blind_spell_keeps_the_keyframe_and_the_drift_is_taken_out_when_the_view_returns():
    errors, obstacle_map = _fly_biased(WALL_AND_CORNER, 7.0, blind=lambda t: 1.0 <= t < 4.0)
    blind_end = round(3.9 * 30)
    assert np.hypot(*errors[blind_end]) > 0.15  # 3 s of a 5.7 cm/s bias, nothing seen
    assert np.hypot(*errors[-1]) < 0.03  # seen again: back onto the keyframe, not a new one at the drifted pose
    assert obstacle_map.registration is not None and obstacle_map.registration.keyframes == 1


def test_a_blind_spell_beyond_the_gates_starts_a_new_keyframe_and_the_drift_stops_growing():
    # 2.5 s of nothing at a 0.14 m/s bias: 0.35 m, beyond every gate. The old keyframe still overlaps
    # the view but pairs with nothing; kept, it would correct nothing for as long as it is in view.
    errors, obstacle_map = _fly_biased(WALL_AND_CORNER, 7.0, bias_h=(0.1, -0.1), blind=lambda t: 1.0 <= t < 3.5)
    back = round(3.7 * 30)
    assert np.hypot(*errors[back]) > 0.25  # what the blind spell left: nothing could see it
    assert np.hypot(*(errors[-1] - errors[back])) < 0.03  # from there on held to the world again
    assert obstacle_map.registration is not None and obstacle_map.registration.keyframes >= 2


def test_an_obstacle_appearing_in_view_does_not_move_the_map():
    appeared = World(WALL_AND_CORNER.boxes + (Box((1.0, -0.3, -1.5), (1.3, 0.3, -0.5)),))
    settings = BofSettings()
    obstacle_map = ObstacleMap(camera=CAMERA, settings=settings)
    before, after = DepthRenderer(CAMERA, WALL_AND_CORNER, 0.0025, 0.02, 0), DepthRenderer(CAMERA, appeared, 0.0025,
                                                                                              0.02, 0)
    position = np.array([0.0, 0.0, -1.0])
    shifts = []
    for n in range(60):
        obstacle_map.predict((0.0, 0.0, 0.0), 0.0, 1.0 / 30.0, 0.015)
        shifts.append(obstacle_map.update((before if n < 30 else after).render(position, 0.0), 0.0, 0.0, 1.0).shift_m)
    shifts = np.array(shifts)
    assert np.abs(shifts.sum(axis=0)).max() < 0.005  # where the map holds the vehicle: unmoved
    assert np.abs(shifts[28:40]).max() < 0.003  # no jump when it appears (the noise's jitter only)


def test_frames_without_surfaces_or_with_garbage_register_nothing_and_do_not_fail():
    obstacle_map = ObstacleMap(camera=CAMERA)
    rng = np.random.default_rng(3)
    for depth in (np.zeros((240, 320), np.uint16), np.full((240, 320), 65535, np.uint16),
                  rng.integers(0, 65535, (240, 320)).astype(np.uint16)):
        for _ in range(3):
            obstacle_map.predict((0.0, 0.0, 0.0), 0.0, 1.0 / 30.0)
            stats = obstacle_map.update(depth, 0.0, 0.0, 1.0)
            assert all(math.isfinite(x) and abs(x) <= SETTINGS.max_step_m for x in stats.shift_m)
    assert np.all(np.isfinite(obstacle_map.pose))


def test_a_camera_mounted_rolled_finds_no_ends_along_its_rows():
    # Image rows vertical in the world: a "row end" would be a horizontal edge, no fix along anything.
    rolled = Registration(GRID)
    R_gc, t_g = CAMERA.pose_h(math.radians(80.0), 0.0)
    depth = _frame(WALL_WITH_END)
    rays = GRID.rays_c()
    ray_x, ray_y = np.ascontiguousarray(rays[..., 0]).reshape(-1), np.ascontiguousarray(rays[..., 1]).reshape(-1)
    rolled.step(depth, ray_x, ray_y, R_gc, t_g, 0.85, -1e30, 0.5, 3.5)
    made = rolled._keyframe if rolled._key_surface else rolled._current  # noqa: SLF001
    assert not np.any(made[6]) and np.any(made[5])  # points, and no ends among them
    level = Registration(GRID)
    R_gc, t_g = CAMERA.pose_h(0.0, 0.0)
    level.step(depth, ray_x, ray_y, R_gc, t_g, 0.85, -1e30, 0.5, 3.5)
    assert np.count_nonzero(level._keyframe[6] if level._key_surface else level._current[6]) > 20  # noqa: SLF001


def test_registration_can_be_turned_off_and_rejects_a_meaningless_setting():
    off = ObstacleMap(settings=replace(BofSettings(), registration=RegistrationSettings(enabled=False)))
    assert off.registration is None
    with pytest.raises(ValueError, match="stride"):
        Registration(GRID, RegistrationSettings(stride_px=0))


def test_the_map_s_warm_up_compiles_every_registration_kernel():
    # The daemon compiles (or loads) every kernel before it reports ready, not on the first frames in flight.
    import subprocess
    import sys

    code = ("import occupancy.map as m, occupancy._register_kernels as rk; m.warm_up(); "
            "kernels = [getattr(rk, n) for n in dir(rk) if hasattr(getattr(rk, n), 'signatures') "
            "and not n.startswith('_')]; "  # a _helper is compiled into the kernels that call it
            "missing = [k.__name__ for k in kernels if not k.signatures]; "
            "assert kernels and not missing, missing")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr


def test_the_occupancy_section_reaches_the_registration():
    from companiond.config import OccupancyConfig

    settings = OccupancyConfig(register_frames=False, register_max_step_m=0.01).to_settings().registration
    assert settings.enabled is False and settings.max_step_m == 0.01
    assert OccupancyConfig().to_settings().registration == RegistrationSettings()


@pytest.mark.parametrize("seed", range(10))
def test_random_clutter_registration_never_adds_drift(seed):
    # Boxes of random size, place and turn around a vehicle moving and turning under a biased estimate:
    # whatever the scene fixes or leaves open, registered memory is never further from the world than
    # unregistered memory (a wrong pairing, a noise-driven correction, would show as more error).
    rng = np.random.default_rng(100 + seed)
    boxes = []
    for _ in range(rng.integers(3, 9)):
        cx, cy = rng.uniform(1.0, 3.2), rng.uniform(-2.0, 2.0)
        sx, sy = rng.uniform(0.05, 1.2, 2)
        boxes.append(Box((cx - sx / 2, cy - sy / 2, -2.5), (cx + sx / 2, cy + sy / 2, 0.0),
                         yaw_rad=float(rng.uniform(-1.0, 1.0))))
    world = World(tuple(boxes))
    bias = tuple(rng.uniform(-0.05, 0.05, 2))
    motion = dict(velocity_h=(float(rng.uniform(0.0, 0.12)), float(rng.uniform(-0.08, 0.08))),
                  yaw_rate=float(rng.uniform(-0.15, 0.15)))
    on, _ = _fly_biased(world, 6.0, bias_h=bias, seed=seed, **motion)
    off, _ = _fly_biased(world, 6.0, bias_h=bias, seed=seed, registration=False, **motion)
    assert np.hypot(*on[-1]) <= np.hypot(*off[-1]) + 0.03
    assert np.hypot(on[:, 0], on[:, 1]).max() <= np.hypot(off[:, 0], off[:, 1]).max() + 0.03
    # (measured over seeds 0-15: 0.17-0.33 m without, 0.001-0.13 m with)
