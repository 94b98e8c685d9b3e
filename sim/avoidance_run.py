"""Closed-loop flights of the obstacle filter and the avoidance through rendered depth frames.

Each frame (30 Hz): render the depth the camera sees at the true pose, move the map with the
*estimated* velocity (truth plus a bias and noise), update it with the frame, run the avoidance on
the operator's command, and let the vehicle follow the output with a first-order lag (the velocity
controller). Used by the behaviour tests and the occupancy benchmark; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from filters.frames import rot_z
from occupancy.avoidance import Avoidance, AvoidanceResult, AvoidanceSettings, OperatorCommand
from occupancy.geometry import DepthCamera
from occupancy.map import BofSettings, ObstacleMap
from sim.depth_camera import DepthRenderer, World

CommandFn = Callable[[float, np.ndarray, float], OperatorCommand]
"""(time, position_ned, yaw) -> the operator's command."""


@dataclass
class Flight:
    t_s: np.ndarray
    position_ned_m: np.ndarray
    yaw_rad: np.ndarray
    velocity_h_mps: np.ndarray
    results: list[AvoidanceResult]
    clearance_m: np.ndarray
    """Horizontal distance from the vehicle to the nearest box overlapping S_R's height band."""
    obstacle_map: ObstacleMap


def clearance(world: World, position: np.ndarray, z_band: tuple[float, float]) -> float:
    """Horizontal distance from `position` to the nearest box overlapping the height band (rotated boxes too)."""
    best = math.inf
    for box in world.boxes:
        if box.max_ned_m[2] < position[2] + z_band[0] or box.min_ned_m[2] > position[2] + z_band[1]:
            continue
        best = min(best, box.horizontal_distance_m(float(position[0]), float(position[1])))
    return best


def fly(world: World, command: CommandFn, duration_s: float, start_ned_m=(0.0, 0.0, -1.0), yaw_rad: float = 0.0,
        camera: DepthCamera = DepthCamera.xtion(320), rate_hz: float = 30.0,
        velocity_bias_h_mps=(0.0, 0.0, 0.0), velocity_noise_mps: float = 0.01, lag_s: float = 0.1,
        noise_m_per_m2: float = 0.002, invalid_fraction: float = 0.01, bof: BofSettings = BofSettings(),
        avoid: AvoidanceSettings = AvoidanceSettings(),
        frame_override: Callable[[int, np.ndarray], np.ndarray] | None = None, seed: int = 0,
        on_frame: Callable[[float], None] | None = None,
        on_map: Callable[[float, np.ndarray, ObstacleMap], None] | None = None) -> Flight:
    """Fly `duration_s` of simulated time; `on_frame(t_s)` (if given) is called after every frame (progress),
    `on_map(t_s, position_ned_m, obstacle_map)` too (what the map holds frame by frame, not only at the end)."""
    rng = np.random.default_rng(seed)
    renderer = DepthRenderer(camera, world, noise_m_per_m2, invalid_fraction, seed)
    obstacle_map = ObstacleMap(camera=camera, settings=bof)
    avoidance = Avoidance(obstacle_map, avoid)
    dt = 1.0 / rate_hz
    position = np.asarray(start_ned_m, dtype=float).copy()
    yaw = yaw_rad
    velocity_h = np.zeros(3)
    yaw_rate = 0.0
    region = obstacle_map.region
    band = (region.restricted_z_min_m, region.restricted_z_max_m)
    steps = round(duration_s * rate_hz)
    out_t, out_p, out_yaw, out_v, results, gaps = [], [], [], [], [], []
    for n in range(steps):
        t = n * dt
        estimate = velocity_h + np.asarray(velocity_bias_h_mps) + rng.normal(0.0, velocity_noise_mps, 3)
        obstacle_map.predict(tuple(estimate), yaw_rate, dt, velocity_noise_mps)
        depth = renderer.render(position, yaw)
        if frame_override is not None:
            depth = frame_override(n, depth)
        height = (world.floor_z_m - position[2]) if world.floor_z_m is not None else math.inf
        obstacle_map.update(depth, 0.0, 0.0, height)
        result = avoidance.step(command(t, position, yaw - avoidance.look.offset_rad), dt, height)
        target = np.asarray(result.velocity_h_mps)
        velocity_h = velocity_h + (target - velocity_h) * min(1.0, dt / lag_s)
        yaw_rate = result.yaw_rate_radps
        position = position + rot_z(yaw) @ velocity_h * dt
        yaw += yaw_rate * dt
        out_t.append(t)
        out_p.append(position.copy())
        out_yaw.append(yaw)
        out_v.append(velocity_h.copy())
        results.append(result)
        gaps.append(clearance(world, position, band))
        if on_frame is not None:
            on_frame(t)
        if on_map is not None:
            on_map(t, position, obstacle_map)
    return Flight(np.array(out_t), np.array(out_p), np.array(out_yaw), np.array(out_v), results, np.array(gaps),
                  obstacle_map)


def constant(velocity_h_mps=(0.5, 0.0, 0.0), yaw_rate_radps: float = 0.0) -> CommandFn:
    return lambda t, position, yaw: OperatorCommand(tuple(velocity_h_mps), yaw_rate_radps)
