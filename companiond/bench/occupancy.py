"""Obstacle filter and avoidance: per-frame cost against the NumPy reference and OctoMap, one run.

A 2 s sequence in a room of boxes is rendered first (sim/depth_camera.py): the vehicle flies at
0.5 m/s while turning at 0.3 rad/s, so the frames include re-centrings of the grid. A frame is
predict (motion over 1/30 s) + measurement update; the kernel figure is the median over the
sequence, `bof_frame_mean_ms_qvga` the mean (re-centrings included). The NumPy reference
(occupancy/reference.py) does the same work on the same frames. OctoMap (pyoctomap) inserts the
same frame's valid points at 0.1 m into a persistent tree, the obstacle memory a user would pick
instead. `avoid_ms` is one avoidance step (21)-(22) on the resulting map.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from filters.frames import rot_z
from occupancy import reference as ref
from occupancy.avoidance import Avoidance, OperatorCommand
from occupancy.geometry import DepthCamera
from occupancy.map import ObstacleMap, warm_up
from sim.depth_camera import Box, DepthRenderer, World

TARGETS = {"bof_frame_ms_qvga": ("<=", 1.0), "bof_frame_ms_vga": ("<=", 3.0), "bof_vs_numpy": (">=", 20.0),
           "bof_vs_octomap": (">=", 40.0), "avoid_ms": ("<=", 2.0)}
FRAMES = 60
RATE_HZ = 30.0
ROOM = World((Box((2.5, -3.0, -3.0), (2.7, 3.0, 0.0)), Box((-3.0, 2.0, -3.0), (3.0, 2.2, 0.0)),
              Box((1.2, -0.8, -3.0), (1.5, -0.5, 0.0)), Box((1.6, 0.3, -1.2), (1.9, 1.0, -0.7))), floor_z_m=0.0)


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
    """The reference pipeline: pool, measure, block statistics, update, decay, and re-centring."""
    m = ObstacleMap(camera=camera)
    s, grid, region = m.settings, m.grid_camera, m.region
    prob = m.prob.astype(np.float64)
    rays = grid.rays_c()
    factor = camera.width // grid.width
    offset, heading = np.zeros(3), 0.0
    survival = s.survival_per_s ** (1.0 / RATE_HZ)
    centres = region.centres_h()  # constant: not part of the per-frame work
    times = []
    for depth, _, _ in frames:
        started = time.perf_counter()
        offset += rot_z(heading) @ np.array([0.5, 0.0, 0.0]) / RATE_HZ
        heading += 0.3 / RATE_HZ
        blind = np.hypot(centres[..., 0] - offset[0], centres[..., 1] - offset[1]) < m._blind_rho  # noqa: SLF001
        prob = np.where(blind, prob, np.clip(survival * prob, s.eps, 1 - s.eps))
        if math.hypot(offset[0], offset[1]) > s.recentre_m:
            prob = ref.recentre(prob, region, *offset, heading, s.prior, s.eps, s.recentre_nearest)
            offset, heading = np.zeros(3), 0.0
        tiles = depth.reshape(grid.height, factor, grid.width, factor).swapaxes(1, 2).reshape(grid.height, grid.width, -1)
        pooled = np.where(tiles > 0, tiles, 65535).min(axis=2)
        pooled = np.where(pooled == 65535, 0, pooled).astype(np.uint16)
        R_hc, t_h = camera.pose_h(0.0, 0.0)
        R_gh = rot_z(heading)
        R_gc, t_g = R_gh @ R_hc, R_gh @ t_h + offset
        hits = ref.measure(pooled, rays, R_gc, t_g, region, grid.range_min_m, grid.range_max_m,
                           1.0 - s.floor_margin_m + offset[2], -math.inf)
        block_min, block_valid = ref.block_statistics(pooled, s.block_px)
        prob, _, _ = ref.bof_update(prob, hits, block_min, block_valid, R_gc.T, t_g, region, grid.fx, grid.fy,
                                    grid.cx, grid.cy, grid.range_min_m, s.block_px, m._ring_threshold,  # noqa: SLF001
                                    s.p_detect, s.p_false_alarm, s.eps, s.min_valid_fraction, s.free_margin_m)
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


def run() -> dict[str, float]:
    qvga, vga = DepthCamera.xtion(320), DepthCamera.xtion(640)
    frames_qvga, frames_vga = _sequence(qvga), _sequence(vga)
    warm_up()  # compile or load every kernel before timing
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
        "bof_state_kib": obstacle_map.prob.nbytes / 1024.0,
    }
    out["bof_vs_numpy"] = out["bof_numpy_ms_qvga"] / out["bof_frame_ms_qvga"]
    out["bof_vs_octomap"] = out["octomap_insert_ms_qvga"] / out["bof_frame_ms_qvga"]
    return out
