"""A realistic closed-loop flight of one scene: rendered depth -> map -> avoidance -> vehicle, at 30 Hz.

sim/avoidance_run.py is the harness of the behaviour tests: ideal attitude, a constant bias, a
crisp camera. This one is for the scenario suite, where a flattering simulation would hide the
failures the suite is for (docs/scenarios.md):

- the map and the avoidance are built by the product's one factory (companiond.perception) from
  `Config()` defaults: what is tested is what flies;
- the velocity estimate carries a correlated error in H (an Ornstein-Uhlenbeck process per axis,
  0.03 m/s standard deviation with a 2 s correlation time: the paper's Table II against motion
  capture, and slow, not white) plus white noise; the yaw rate and the ground distance are noisy;
  roll and pitch reach the map as estimates (true + noise) while the camera renders at the TRUE
  attitude;
- the vehicle follows the reference velocity with the controller's lag (first order, 0.18 s:
  1 / K_d = 0.13 s of the near-hovering law plus the attitude loop) and acceleration limits
  (3 m/s^2 horizontally, below g tan(30 deg), conservative; 2 m/s^2 vertically), the yaw rate
  likewise, integrated at `substeps` per frame; it tilts to accelerate (pitch = -atan(a_x / g),
  roll = atan(a_y / g) in H) and the camera tilts with it;
- the depth has noise growing with d^2, random invalid pixels, returns up to the sensor's physical
  range (the map, not the simulator, decides what to trust), and edge dropouts: a pixel whose
  4-neighbour differs by more than `edge_jump_m` returns nothing, as structured light does at
  depth discontinuities (a thin pole loses its rims).

Any exception from the map or the avoidance ends that flight as a failure with the error recorded;
it does not stop a suite. No wall-clock sleeps: simulated time only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from companiond.config import Config
from companiond.perception import build_avoidance
from occupancy.avoidance import Avoidance
from occupancy.geometry import DepthCamera
from sim.depth_camera import DepthRenderer, World
from sim.scene import (
    BODY_HALF_HEIGHT_M,
    Scene,
    box_table,
    clearances_m,
    ned_from_scene,
    scene_from_ned,
    scene_obstacles,
    world_epochs,
    yaw_ned_from_scene,
)
from sim.scripted_operator import ScriptedOperator

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True, slots=True)
class Realism:
    """The imperfections flown; the defaults are the suite's. Units in the names."""

    rate_hz: float = 30.0
    substeps: int = 10
    velocity_error_sigma_mps: float = 0.03
    """Standard deviation of the estimate's correlated error per axis of H: the paper's Table II against
    motion capture (0.031 / 0.023 m/s); the project's estimator shows 0.011-0.016 m/s on its simulated
    bench (docs/estimation.md)."""
    velocity_error_tau_s: float = 2.0
    """Correlation time of that error (the flow and the sonar correct the estimate continuously)."""
    velocity_bias_mps: tuple[float, float] = (0.0, 0.0)
    """On top: a bias per axis of H with this range of magnitude and a sign drawn once per flight (HARSH)."""
    bias_period_s: tuple[float, float] = (20.0, 60.0)
    """The bias's magnitude swings between its two bounds with a period drawn from this range, per axis."""
    velocity_noise_mps: float = 0.01
    velocity_sigma_mps: float = 0.015
    """What the estimator would report as its velocity standard deviation (docs/estimation.md)."""
    yaw_rate_noise_radps: float = 0.01
    height_noise_m: float = 0.01
    attitude_noise_rad: float = math.radians(0.5)
    depth_noise_m_per_m2: float = 0.0025
    invalid_fraction: float = 0.02
    sensor_max_range_m: float = 6.0
    edge_jump_m: float = 0.2
    velocity_tau_s: float = 0.18
    max_accel_h_mps2: float = 3.0
    max_accel_v_mps2: float = 2.0
    yaw_tau_s: float = 0.1
    max_yaw_rate_radps: float = 1.5
    stall_speed_mps: float = 0.05
    """A stall: the vehicle slower than this horizontally while the operator commands more than this
    horizontally (bobbing up and down in front of a beam is no progress either)."""
    tilt: bool = True
    """The camera tilts with the vehicle's acceleration (False: always level)."""


IDEAL = Realism(velocity_error_sigma_mps=0.0, velocity_noise_mps=0.0, velocity_sigma_mps=0.0, yaw_rate_noise_radps=0.0,
                height_noise_m=0.0, attitude_noise_rad=0.0, depth_noise_m_per_m2=0.0, invalid_fraction=0.0,
                sensor_max_range_m=0.0, edge_jump_m=math.inf, velocity_tau_s=0.1, max_accel_h_mps2=100.0,
                max_accel_v_mps2=100.0, yaw_tau_s=0.02, max_yaw_rate_radps=10.0, tilt=False)
"""Every imperfection off (perfect estimates, a crisp camera, a near-instant response, level camera): not a
test of the promise, a way to tell a failure of the method from a failure of its robustness."""

HARSH = Realism(velocity_bias_mps=(0.02, 0.05))
"""The default plus a velocity bias that keeps its sign for the whole flight (0.02-0.05 m/s per axis):
twenty times the paper's mean error, a stress test of how long memory beside the vehicle stays true."""

DRIFT_FREE = Realism(velocity_error_sigma_mps=0.0)
"""The default without the velocity estimate's correlated error (its white noise stays): whatever the map
remembers stays where the surface is. A failure under the default that is gone here is the estimate's drift
moving memory, not a rule of the avoidance (docs/occupancy.md, What remains)."""


def drop_edges(depth_mm: np.ndarray, jump_m: float) -> np.ndarray:
    """The frame with every pixel that differs from a valid 4-neighbour by more than jump_m set to 0 (no return)."""
    d = depth_mm.astype(np.int32)
    valid = d > 0
    jump = np.zeros(d.shape, dtype=bool)
    if not math.isfinite(jump_m):
        return depth_mm
    limit = round(jump_m * 1000.0)
    across = (np.abs(d[:, 1:] - d[:, :-1]) > limit) & valid[:, 1:] & valid[:, :-1]
    jump[:, 1:] |= across
    jump[:, :-1] |= across
    down = (np.abs(d[1:] - d[:-1]) > limit) & valid[1:] & valid[:-1]
    jump[1:] |= down
    jump[:-1] |= down
    out = depth_mm.copy()
    out[jump] = 0
    return out


class Vehicle:
    """True state in NED; follows the reference in H with the controller's lag and limits. Python floats: fast."""

    def __init__(self, position_ned: np.ndarray, yaw_rad: float, realism: Realism) -> None:
        self.p = [float(v) for v in position_ned]
        self.p[2] = min(self.p[2], -BODY_HALF_HEIGHT_M)  # resting on the floor at least
        self.v = [0.0, 0.0, 0.0]
        self.yaw, self.yaw_rate = yaw_rad, 0.0
        self.accel_h = (0.0, 0.0)
        self.r = realism

    def step(self, ref_h: tuple[float, float, float], yaw_rate_ref: float, h: float) -> None:
        r = self.r
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ref = (c * ref_h[0] - s * ref_h[1], s * ref_h[0] + c * ref_h[1], ref_h[2])
        ax, ay, az = ((ref[i] - self.v[i]) / r.velocity_tau_s for i in range(3))
        horizontal = math.hypot(ax, ay)
        if horizontal > r.max_accel_h_mps2:
            ax, ay = ax * r.max_accel_h_mps2 / horizontal, ay * r.max_accel_h_mps2 / horizontal
        az = min(max(az, -r.max_accel_v_mps2), r.max_accel_v_mps2)
        for i, a in enumerate((ax, ay, az)):
            self.v[i] += a * h
            self.p[i] += self.v[i] * h
        if self.p[2] > -BODY_HALF_HEIGHT_M:  # the floor holds the vehicle up (NED z down)
            self.p[2], self.v[2] = -BODY_HALF_HEIGHT_M, min(self.v[2], 0.0)
        self.accel_h = (c * ax + s * ay, -s * ax + c * ay)
        rate = self.yaw_rate + (yaw_rate_ref - self.yaw_rate) * min(1.0, h / r.yaw_tau_s)
        self.yaw_rate = min(max(rate, -r.max_yaw_rate_radps), r.max_yaw_rate_radps)
        self.yaw += self.yaw_rate * h

    def tilt(self) -> tuple[float, float]:
        """(roll, pitch) the vehicle holds to produce its horizontal acceleration in H."""
        if not self.r.tilt:
            return 0.0, 0.0
        return math.atan(self.accel_h[1] / GRAVITY_MPS2), -math.atan(self.accel_h[0] / GRAVITY_MPS2)


class VelocityError:
    """The estimator's slow velocity error in H: an Ornstein-Uhlenbeck process per axis (started in its
    stationary distribution), plus sign_k (mid + amp sin(2 pi t / T_k + phase_k)) where a bias is set."""

    def __init__(self, rng: np.random.Generator, realism: Realism) -> None:
        self.rng, self.sigma, self.tau = rng, realism.velocity_error_sigma_mps, realism.velocity_error_tau_s
        self.value = rng.normal(0.0, self.sigma, 3) if self.sigma > 0.0 else np.zeros(3)
        lo, hi = realism.velocity_bias_mps
        self.mid, self.amp = (lo + hi) / 2.0, (hi - lo) / 2.0
        self.sign = rng.choice([-1.0, 1.0], 3)
        self.omega = 2.0 * math.pi / rng.uniform(*realism.bias_period_s, 3)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, 3)

    def step(self, t_s: float, dt_s: float) -> np.ndarray:
        """The error at t_s, dt_s after the previous call."""
        if self.sigma > 0.0:
            keep = math.exp(-dt_s / self.tau)
            self.value = keep * self.value + self.sigma * math.sqrt(1.0 - keep * keep) * self.rng.normal(0.0, 1.0, 3)
        return self.value + self.sign * (self.mid + self.amp * np.sin(self.omega * t_s + self.phase))


@dataclass
class FlightResult:
    """One flight's metrics (docs/scenarios.md). Positions in the scene frame (x forward, y left, z up)."""

    scene: str
    seed: int
    with_obstacles: bool
    completed: bool
    time_s: float | None
    """When the last waypoint was reached (and the vehicle landed, if the scene lands); None if not completed."""
    flown_s: float
    min_clearance_m: float
    """Minimum over the flight of the clearance to every box and the ceiling (the issue's definition)."""
    min_clearance_at_s: float
    min_clearance_at_m: tuple[float, float, float]
    min_floor_m: float | None
    """Lowest height of the body's bottom over the floor between takeoff and landing; 0 = it touched."""
    longest_stall_s: float
    waypoints_reached: int
    error: str | None
    final_position_m: tuple[float, float, float]
    frames: int
    wall_s: float
    wall_parts_s: dict[str, float] = field(default_factory=dict)
    """Wall time spent rendering, in the map (predict + update), in the avoidance, elsewhere."""
    trace: dict[str, np.ndarray] | None = None

    @property
    def collided(self) -> bool:
        return self.min_clearance_m < 0.0

    @property
    def floor_contact(self) -> bool:
        return self.min_floor_m is not None and self.min_floor_m <= 1e-9


def depth_renderer(camera: DepthCamera, realism: Realism, world: World, seed: int) -> DepthRenderer:
    """The harness's depth camera: the daemon's camera seeing out to the realism's sensor range (the map
    still drops what lies beyond its own), with the realism's depth noise and invalid pixels."""
    sensor = replace(camera, range_max_m=max(realism.sensor_max_range_m, camera.range_max_m))
    return DepthRenderer(sensor, world, realism.depth_noise_m_per_m2, realism.invalid_fraction, seed)


def fly_scene(scene: Scene, seed: int, with_obstacles: bool = True, config: Config | None = None,
              realism: Realism = Realism(), record: bool = False,
              on_frame: Callable[[float, Vehicle, Avoidance], None] | None = None) -> FlightResult:
    """Fly `scene` (its obstacles, or only its room) until done or duration_s; `record` keeps a trace.

    `on_frame(t_s, vehicle, avoidance)`, if given, is called after every frame: progress, plots, or a
    look at the map next to the truth when a flight needs explaining.
    """
    started = time.perf_counter()
    config = config if config is not None else Config()
    camera = config.camera.to_camera()
    avoidance = build_avoidance(config)
    obstacle_map = avoidance.map
    obstacles = scene_obstacles(scene, with_obstacles)
    renderers = [(t0, depth_renderer(camera, realism, world, seed * 1000 + i))
                 for i, (t0, world) in enumerate(world_epochs(obstacles))]
    table = box_table(obstacles)
    rng = np.random.default_rng(seed)  # the same disturbances with and without obstacles
    velocity_error = VelocityError(rng, realism)
    vehicle = Vehicle(ned_from_scene(scene.start.position_m), yaw_ned_from_scene(scene.start.yaw_rad), realism)
    operator = ScriptedOperator(scene.operator, vehicle.yaw)
    dt, substeps = 1.0 / realism.rate_hz, realism.substeps
    h = dt / substeps
    min_clear, min_at_s, min_at = math.inf, 0.0, np.zeros(3)
    min_floor: float | None = None
    stall, longest_stall = 0.0, 0.0
    error: str | None = None
    parts = dict.fromkeys(("render", "map", "avoidance"), 0.0)
    rows: list[list[float]] = []
    previous_p, previous_yaw = np.array(vehicle.p), vehicle.yaw
    steps = math.ceil(scene.duration_s * realism.rate_hz)
    n = 0
    for n in range(steps):
        t = n * dt
        p = np.array(vehicle.p)
        height = -p[2]
        tick = time.perf_counter()
        renderer = next(r for t0, r in reversed(renderers) if t0 <= t)
        roll, pitch = vehicle.tilt()
        depth = drop_edges(renderer.render(p, vehicle.yaw, roll, pitch), realism.edge_jump_m)
        parts["render"] += time.perf_counter() - tick
        mid = (vehicle.yaw + previous_yaw) / 2.0
        c, s = math.cos(mid), math.sin(mid)
        moved = (p - previous_p) / dt
        velocity = np.array([c * moved[0] + s * moved[1], -s * moved[0] + c * moved[1], moved[2]])
        velocity += velocity_error.step(t, dt) + rng.normal(0.0, realism.velocity_noise_mps, 3)
        yaw_rate = (vehicle.yaw - previous_yaw) / dt + rng.normal(0.0, realism.yaw_rate_noise_radps)
        noise = rng.normal(0.0, 1.0, 3)
        ground = height + realism.height_noise_m * noise[0]
        roll_est = roll + realism.attitude_noise_rad * noise[1]  # the estimator's attitude, into the map
        pitch_est = pitch + realism.attitude_noise_rad * noise[2]
        # The operator flies in its own frame: the vehicle's yaw less the look's offset (occupancy/look.py).
        command = operator.command(t, p, vehicle.yaw - avoidance.look.offset_rad)
        if operator.phase == "done":
            break
        tock = time.perf_counter()
        try:
            if n:
                obstacle_map.predict((float(velocity[0]), float(velocity[1]), float(velocity[2])), yaw_rate, dt,
                                     realism.velocity_sigma_mps)
            obstacle_map.update(depth, roll_est, pitch_est, ground)
            tick = time.perf_counter()
            parts["map"] += tick - tock
            result = avoidance.step(command, dt, ground)
            parts["avoidance"] += time.perf_counter() - tick
        except Exception as exc:  # the product failed: this flight fails, the suite goes on
            error = f"{type(exc).__name__} at t = {t:.2f} s: {exc}"
            break
        previous_p, previous_yaw = p, vehicle.yaw
        for k in range(substeps):
            vehicle.step(result.velocity_h_mps, result.yaw_rate_radps, h)
            q = np.array(vehicle.p)
            gaps = clearances_m(table, q)[table[:, 8] <= t + (k + 1) * h]
            if gaps.size and gaps.min() < min_clear:
                min_clear, min_at_s, min_at = float(gaps.min()), t + (k + 1) * h, q
        if operator.phase == "transit":  # the floor is only an obstacle between takeoff and landing
            floor_gap = -vehicle.p[2] - BODY_HALF_HEIGHT_M
            min_floor = floor_gap if min_floor is None else min(min_floor, floor_gap)
        commanded = math.hypot(command.velocity_h_mps[0], command.velocity_h_mps[1]) > realism.stall_speed_mps
        stall = stall + dt if commanded and math.hypot(vehicle.v[0], vehicle.v[1]) < realism.stall_speed_mps else 0.0
        longest_stall = max(longest_stall, stall)
        if record:
            rows.append([t, *scene_from_ned(np.array(vehicle.p)), -vehicle.yaw, *command.velocity_h_mps,
                         *result.velocity_h_mps, *vehicle.v, min_clear])
        if on_frame is not None:
            on_frame(t, vehicle, avoidance)
    wall = time.perf_counter() - started
    parts["other"] = wall - sum(parts.values())
    completed = operator.phase == "done" and error is None
    columns = ("t_s", "x_m", "y_m", "z_m", "yaw_rad", "cmd_x", "cmd_y", "cmd_z", "ref_x", "ref_y", "ref_z",
               "v_n", "v_e", "v_d", "min_clearance_m")
    trace = {name: np.array([row[i] for row in rows]) for i, name in enumerate(columns)} if record else None
    at = scene_from_ned(min_at)
    end = scene_from_ned(np.array(vehicle.p))
    return FlightResult(scene.name, seed, with_obstacles, completed, operator.done_s if completed else None,
                        n * dt, min_clear, min_at_s, (float(at[0]), float(at[1]), float(at[2])), min_floor,
                        longest_stall, len(operator.reached_s), error, (float(end[0]), float(end[1]), float(end[2])),
                        n + 1, wall, parts, trace)
