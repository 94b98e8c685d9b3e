"""Obstacle filter and avoidance: per-frame cost against the NumPy reference and OctoMap, one run.

A 2 s sequence in a room of boxes is rendered first (sim/depth_camera.py): the vehicle flies at
0.5 m/s while turning at 0.3 rad/s, so the frames include re-centrings of the grid. A frame is
predict (motion over 1/30 s) + measurement update; the kernel figure is the median over the
sequence, `bof_frame_mean_ms_qvga` the mean (re-centrings included). The NumPy reference
(occupancy/reference.py) does the same work on the same frames. OctoMap (pyoctomap) inserts the
same frame's valid points at 0.1 m into a persistent tree, the obstacle memory a user would pick
instead. `avoid_ms` is one avoidance step (21)-(22) on the resulting map; `avoid_max_ms_cluttered` the
slowest of 40 steps on a map where half of all bins, at random, are known and occupied (the kernels'
early skips do not apply: the worst case a 30 Hz loop has to budget for).

`render_ms_qvga_60_boxes` is the simulator's depth camera itself (sim/depth_camera.py, numba
kernels, with noise and dropped pixels) on a 60-box room at 24 poses; `render_numpy_ms_qvga_60_boxes`
its plain-NumPy reference on every third of those poses, `render_vs_numpy` their ratio.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from filters.frames import rot_z
from occupancy import reference as ref
from occupancy.avoidance import Avoidance, OperatorCommand
from occupancy.avoidance import warm_up as warm_up_avoidance
from occupancy.geometry import DepthCamera
from occupancy.map import ObstacleMap, warm_up
from occupancy.registration import needs_keyframe
from sim.depth_camera import Box, DepthRenderer, World
from sim.depth_camera import warm_up as warm_up_renderer

TARGETS = {"bof_frame_ms_qvga": ("<=", 1.0), "bof_frame_ms_vga": ("<=", 3.0), "bof_vs_numpy": (">=", 20.0),
           "bof_vs_octomap": (">=", 40.0), "avoid_ms": ("<=", 2.0), "render_ms_qvga_60_boxes": ("<=", 5.0)}
FRAMES = 60
RATE_HZ = 30.0
ROOM = World((Box((2.5, -3.0, -3.0), (2.7, 3.0, 0.0)), Box((-3.0, 2.0, -3.0), (3.0, 2.2, 0.0)),
              Box((1.2, -0.8, -3.0), (1.5, -0.5, 0.0)), Box((1.6, 0.3, -1.2), (1.9, 1.0, -0.7))), floor_z_m=0.0)


def _render_scene() -> World:
    """60 boxes in a 12 m x 12 m room: 4 walls, 48 pillars and crates (8 of them turned), 8 beams; seeded."""
    rng = np.random.default_rng(60)
    boxes = [Box((6.0, -6.0, -3.0), (6.2, 6.0, 0.0)), Box((-6.2, -6.0, -3.0), (-6.0, 6.0, 0.0)),
             Box((-6.0, 6.0, -3.0), (6.0, 6.2, 0.0)), Box((-6.0, -6.2, -3.0), (6.0, -6.0, 0.0))]
    for i in range(48):
        x, y = rng.uniform(-5.5, 5.5, 2)
        if math.hypot(x, y) < 1.2:  # keep the camera's circle of poses clear
            x, y = x + 2.0 * math.copysign(1.0, x), y
        hx, hy, height = rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.6), rng.uniform(0.5, 3.0)
        yaw = float(rng.uniform(-1.0, 1.0)) if i < 8 else 0.0
        boxes.append(Box((x - hx, y - hy, -height), (x + hx, y + hy, 0.0), yaw_rad=yaw))
    for _ in range(8):
        x, y, z = rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0), rng.uniform(-2.5, -1.5)
        boxes.append(Box((x - 2.0, y - 0.1, z - 0.1), (x + 2.0, y + 0.1, z + 0.1)))
    return World(tuple(boxes), floor_z_m=0.0)


def _time_render(frames: int = 24) -> dict[str, float]:
    """The simulator's depth camera (noise and dropped pixels as in sim/avoidance_run.py) at varying poses.

    The kernels (DepthRenderer.render, compiled first) and the NumPy reference (render_reference)
    render the same poses; the kernel figure without noise shows what the draws of noise cost.
    """
    warm_up_renderer()
    camera, world = DepthCamera.xtion(320), _render_scene()
    assert len(world.boxes) == 60
    poses = [(np.array([1.0 * math.cos(0.3 * i), 1.0 * math.sin(0.3 * i), -1.0 - 0.3 * math.sin(0.7 * i)]),
              0.45 * i, 0.1 * math.sin(0.5 * i), 0.1 * math.cos(0.4 * i)) for i in range(frames)]
    noisy = DepthRenderer(camera, world, 0.002, 0.01, 1)
    noiseless = DepthRenderer(camera, world)
    kernel, clean, numpy_ms = [], [], []
    for position, yaw, roll, pitch in poses:
        started = time.perf_counter()
        noisy.render(position, yaw, roll, pitch)
        kernel.append((time.perf_counter() - started) * 1e3)
        started = time.perf_counter()
        noiseless.render(position, yaw, roll, pitch)
        clean.append((time.perf_counter() - started) * 1e3)
    for position, yaw, roll, pitch in poses[::3]:  # the reference is ~100x slower: every third pose
        started = time.perf_counter()
        noisy.render_reference(position, yaw, roll, pitch)
        numpy_ms.append((time.perf_counter() - started) * 1e3)
    out = {"render_ms_qvga_60_boxes": statistics.median(kernel),
           "render_noiseless_ms_qvga_60_boxes": statistics.median(clean),
           "render_numpy_ms_qvga_60_boxes": statistics.median(numpy_ms)}
    out["render_vs_numpy"] = out["render_numpy_ms_qvga_60_boxes"] / out["render_ms_qvga_60_boxes"]
    return out


def _sequence(camera: DepthCamera):
    renderer = DepthRenderer(camera, ROOM, noise_m_per_m2=0.002, invalid_fraction=0.01, seed=1)
    position, yaw = np.array([0.0, 0.0, -1.0]), 0.0
    frames = []
    for _ in range(FRAMES):
        frames.append((renderer.render(position, yaw), position.copy(), yaw))
        position = position + rot_z(yaw) @ np.array([0.5, 0.0, 0.0]) / RATE_HZ
        yaw += 0.3 / RATE_HZ
    return frames


def _time_kernels(camera: DepthCamera, frames) -> tuple[list[float], ObstacleMap]:
    obstacle_map = ObstacleMap(camera=camera)
    times = []
    for depth, _, _ in frames:
        started = time.perf_counter()
        obstacle_map.predict((0.5, 0.0, 0.0), 0.3, 1.0 / RATE_HZ, 0.01)
        obstacle_map.update(depth, 0.0, 0.0, 1.0)
        times.append((time.perf_counter() - started) * 1e3)
    return times, obstacle_map


def _time_numpy(camera: DepthCamera, frames) -> list[float]:
    """The reference pipeline, the same work as the kernels': pool, registration onto a keyframe, measure,
    block statistics, update of occupancy and knowledge, the body's footprint, decay of both, and
    re-centring."""
    m = ObstacleMap(camera=camera)
    s, grid, region = m.settings, m.grid_camera, m.region
    prob = m.prob.astype(np.float64)
    known = m.known.astype(np.float64)
    known_survival = s.known_survival_per_s ** (1.0 / RATE_HZ)
    body = s.body_half_height_m + 0.5 * region.d_z_m
    rays = grid.rays_c()
    factor = camera.width // grid.width
    offset, heading = np.zeros(3), 0.0
    survival = s.survival_per_s ** (1.0 / RATE_HZ)
    centres = region.centres_h()  # constant: not part of the per-frame work
    r = s.registration
    key: tuple | None = None
    times = []
    for depth, _, _ in frames:
        started = time.perf_counter()
        offset += rot_z(heading) @ np.array([0.5, 0.0, 0.0]) / RATE_HZ
        heading += 0.3 / RATE_HZ
        ex, ey = centres[..., 0] - offset[0], centres[..., 1] - offset[1]
        blind = np.hypot(ex, ey) < m._blind_rho  # noqa: SLF001
        prob = np.where(blind, prob, np.clip(survival * prob, s.eps, 1 - s.eps))
        known = known_survival * known
        if math.hypot(offset[0], offset[1]) > s.recentre_m:
            dx, dy, dz = offset
            prob = ref.recentre(prob, region, dx, dy, dz, heading, s.prior, s.eps, s.recentre_nearest)
            known = ref.recentre(known, region, dx, dy, dz, heading, 0.0, 0.0, s.recentre_nearest)
            offset, heading = np.zeros(3), 0.0
        tiles = (depth.reshape(grid.height, factor, grid.width, factor).swapaxes(1, 2)
                 .reshape(grid.height, grid.width, -1))
        pooled = np.where(tiles > 0, tiles, 65535).min(axis=2)
        pooled = np.where(pooled == 65535, 0, pooled).astype(np.uint16)
        R_hc, t_h = camera.pose_h(0.0, 0.0)
        R_gh = rot_z(heading)
        R_gc, t_g = R_gh @ R_hc, R_gh @ t_h + offset
        floor_z = 1.0 - s.floor_margin_m + offset[2]
        points, valid = ref.surface_points(pooled, rays, R_gc, t_g, grid.range_min_m,
                                           min(grid.range_max_m, r.range_max_m), floor_z, -1e30)
        edges = ref.surface_edges(pooled, points, valid, r.baseline_px, r.edge_m, r.edge_jump_m, r.edge_range_max_m,
                                  grid.range_min_m, min(grid.range_max_m, r.range_max_m))
        overlap = pairs = 0
        if key is not None:
            shift, pairs, _, overlap = ref.register(points, valid, key[0], key[1], key[2], key[3], grid.fx, grid.fy,
                                                grid.cx, grid.cy, r.stride_px, r.min_information, r.min_ratio,
                                                r.gates_m, edges, key[5], r.min_edges, r.edge_search_px)
            offset[:2] += shift
            t_g = t_g + (shift[0], shift[1], 0.0)
            points = points + (shift[0], shift[1], 0.0)
        n_edges = int((edges != 0).sum())
        if needs_keyframe(r, 0 if key is None else key[4], 0 if key is None else key[6], overlap, pairs, n_edges):
            normals = ref.surface_normals(points, valid, r.baseline_px, r.edge_m)  # a new keyframe: its normals
            surface = int((normals[::r.stride_px, ::r.stride_px] != 0).any(-1).sum())
            if surface >= r.min_information:
                key = (points, normals, R_gc, t_g, surface, edges, n_edges)
        hits = ref.measure(pooled, rays, R_gc, t_g, region, grid.range_min_m, grid.range_max_m, floor_z, -math.inf)
        block_min, block_valid = ref.block_statistics(pooled, s.block_px)
        prob, _, _, known = ref.bof_update(
            prob, hits, block_min, block_valid, R_gc.T, t_g, region, grid.fx, grid.fy, grid.cx, grid.cy,
            grid.range_min_m, s.block_px, m._ring_threshold, s.p_detect, s.p_false_alarm, s.eps,  # noqa: SLF001
            s.min_valid_fraction, s.free_margin_m, known, s.no_return_free_m, s.p_no_return_occupied)
        pose = np.array([offset[0], offset[1], offset[2], math.cos(heading), math.sin(heading)])
        known = ref.footprint_free(known, region, pose, s.body_radius_m, -body, body)
        times.append((time.perf_counter() - started) * 1e3)
    return times


def _time_octomap(camera: DepthCamera, frames) -> list[float]:
    import pyoctomap

    tree = pyoctomap.OcTree(0.1)
    rays = camera.rays_c().reshape(-1, 3).astype(np.float64)
    times = []
    for depth, position, yaw in frames[:20]:
        d = depth.reshape(-1) * 0.001
        valid = d > 0
        R_w_c, p_h_c = camera.pose_h(0.0, 0.0)
        R = rot_z(yaw) @ R_w_c
        points = (rays[valid] * d[valid, None]) @ R.T + position + rot_z(yaw) @ p_h_c
        origin = np.ascontiguousarray(position + rot_z(yaw) @ p_h_c, dtype=np.float64)
        started = time.perf_counter()
        tree.insertPointCloud(np.ascontiguousarray(points, dtype=np.float64), origin)
        times.append((time.perf_counter() - started) * 1e3)
    return times


def _time_avoid_cluttered() -> float:
    cluttered = ObstacleMap()
    occupied = np.random.default_rng(0).random(cluttered.prob.shape) < 0.5
    cluttered.prob[...] = np.where(occupied, 0.99, 0.01)
    cluttered.known[...] = 1.0
    avoidance = Avoidance(cluttered)
    avoidance.step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 1 / RATE_HZ)
    slowest = 0.0
    for i in range(40):
        command = OperatorCommand((0.8, 0.3 * math.sin(i / 5.0), 0.2 * math.cos(i / 3.0)), 0.0)
        started = time.perf_counter()
        avoidance.step(command, 1 / RATE_HZ)
        slowest = max(slowest, (time.perf_counter() - started) * 1e3)
    return slowest


def run() -> dict[str, float]:
    qvga, vga = DepthCamera.xtion(320), DepthCamera.xtion(640)
    frames_qvga, frames_vga = _sequence(qvga), _sequence(vga)
    warm_up()  # compile or load every kernel before timing
    warm_up_avoidance()
    kernel_qvga, obstacle_map = _time_kernels(qvga, frames_qvga)
    kernel_vga, _ = _time_kernels(vga, frames_vga)
    numpy_qvga = _time_numpy(qvga, frames_qvga[:20])
    octomap_qvga = _time_octomap(qvga, frames_qvga)
    avoidance = Avoidance(obstacle_map)
    avoidance.step(OperatorCommand((0.5, 0.0, 0.0), 0.0), 1 / RATE_HZ)
    avoid = []
    for i in range(40):
        started = time.perf_counter()
        avoidance.step(OperatorCommand((0.5, 0.2 * math.sin(i / 5.0), 0.0), 0.0), 1 / RATE_HZ)
        avoid.append((time.perf_counter() - started) * 1e3)
    out = {
        "bof_frame_ms_qvga": statistics.median(kernel_qvga),
        "bof_frame_mean_ms_qvga": statistics.fmean(kernel_qvga),
        "bof_frame_ms_vga": statistics.median(kernel_vga),
        "bof_numpy_ms_qvga": statistics.median(numpy_qvga),
        "octomap_insert_ms_qvga": statistics.median(octomap_qvga),
        "avoid_ms": statistics.median(avoid),
        "avoid_max_ms_cluttered": _time_avoid_cluttered(),
        "bof_state_kib": obstacle_map.prob.nbytes / 1024.0,
    }
    out["bof_vs_numpy"] = out["bof_numpy_ms_qvga"] / out["bof_frame_ms_qvga"]
    out["bof_vs_octomap"] = out["octomap_insert_ms_qvga"] / out["bof_frame_ms_qvga"]
    out.update(_time_render())
    return out
