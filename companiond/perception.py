"""The perception loop: every depth frame updates the obstacle map and re-runs the avoidance.

`build_obstacle_map` / `build_avoidance` are the one factory of the obstacle state and the
avoidance from the configuration: the daemon, the demo, the bench, the replay and the scenario
harness all build them here, from `[camera]`, `[occupancy]` and `[avoidance]`, so a setting in the
file is the setting flown everywhere.

`perception_step` is the pure core of one step (predict with the estimated motion since the last
step, update with the frame at the estimated attitude and ground distance, avoidance on the
operator's command); `PerceptionInput` is everything it reads, captured on the event loop, which is
what the flight log records and what `companiond replay` feeds back. `PerceptionLoop` is the thin
asyncio edge: it takes the newest frame, runs the step in its own worker thread (the kernels are
nogil; the map and the avoidance are only ever touched by that thread), and hands the reference
velocity back to the loop. Without frames (camera lost or disabled) it still steps every
`hold_period_s`: the map ages and moves with the vehicle and the avoidance keeps the vehicle off
what it remembers.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from companiond.clock import Clock, within
from companiond.config import Config
from companiond.control import VelocityReference
from companiond.threads import demote_this_thread
from drivers.xtion.frames import DepthFrame
from drivers.xtion.latest import LatestSlot
from filters.estimator import VehicleState
from occupancy.avoidance import Avoidance, AvoidanceResult, OperatorCommand
from occupancy.map import ObstacleMap, UpdateStats

log = logging.getLogger(__name__)

Vector3 = tuple[float, float, float]
MAX_STEP_S = 0.5
"""A longer pause between steps (the loop was starved) is integrated as this much: the map's motion
over it is guesswork anyway, and one huge step would sweep remembered obstacles across the grid."""


def build_obstacle_map(config: Config) -> ObstacleMap:
    """The bin-occupancy filter over S for the configured camera, region and filter settings; the body
    whose footprint it marks free is the one the avoidance keeps clear ([avoidance] body_*), and what
    its erosion calls unknown and occupied is what the avoidance does ([avoidance] known_min, p_min)."""
    avoid = config.avoidance
    settings = replace(config.occupancy.to_settings(), body_radius_m=avoid.body_radius_m,
                       body_half_height_m=avoid.body_half_height_m, known_erosion_min_known=avoid.known_min,
                       known_erosion_p_occupied=avoid.p_min)
    return ObstacleMap(config.occupancy.to_region(), config.camera.to_camera(), settings)


def build_avoidance(config: Config) -> Avoidance:
    """A fresh obstacle map and the avoidance that reads it (`avoidance.map`)."""
    return Avoidance(build_obstacle_map(config), config.avoidance.to_settings())


@dataclass(frozen=True, slots=True)
class PerceptionInput:
    """What one step reads; all of it captured on the event loop at the step's start."""

    t_s: float
    """Daemon clock: the frame's receipt, or the hold step's time."""
    dt_s: float
    """Since the previous step (0 for the first), capped at MAX_STEP_S."""
    frame: DepthFrame | None
    """None: a hold step (no new frame within hold_period_s)."""
    velocity_h_mps: Vector3
    """The estimate (H, z down) the map is moved with."""
    velocity_sigma_mps: float
    """Its horizontal 1-sigma (the map's spread on re-centring)."""
    yaw_rate_radps: float
    roll_rad: float
    pitch_rad: float
    ground_distance_m: float
    command: OperatorCommand

    @staticmethod
    def capture(t_s: float, dt_s: float, frame: DepthFrame | None, state: VehicleState,
                command: OperatorCommand) -> PerceptionInput:
        sigma_x, sigma_y = state.velocity_sigma_h_mps[0], state.velocity_sigma_h_mps[1]
        # NaN stays NaN (max() would drop it by argument order, min/max clamps would keep it): problem() sees it
        sigma = math.nan if math.isnan(sigma_x) or math.isnan(sigma_y) else max(sigma_x, sigma_y)
        dt = min(max(dt_s, 0.0), MAX_STEP_S) if not math.isnan(dt_s) else math.nan
        return PerceptionInput(t_s, dt, frame, state.velocity_h_mps, sigma, state.yaw_rate_radps, state.roll_rad,
                               state.pitch_rad, state.ground_distance_m, command)

    def problem(self) -> str:
        """Why the step cannot be taken ("" when it can): a non-finite estimate or command."""
        values = (*self.velocity_h_mps, self.velocity_sigma_mps, self.yaw_rate_radps, self.roll_rad, self.pitch_rad,
                  *self.command.velocity_h_mps, self.command.yaw_rate_radps)
        if not all(math.isfinite(v) for v in values):
            return "non-finite estimate or command"
        if not (math.isfinite(self.dt_s) and self.dt_s >= 0.0):
            return f"step length {self.dt_s!r} s (a non-finite clock reading)"
        if math.isnan(self.ground_distance_m):
            return "ground distance is NaN"
        return ""


@dataclass(frozen=True, slots=True)
class PerceptionOutput:
    reference: VelocityReference
    """What the command loop flies next."""
    result: AvoidanceResult | None
    """None when the step was refused (then the reference is zero: hold)."""
    update: UpdateStats | None
    """None on a hold step or a refused one."""
    collision_probability: float
    refused: str = ""
    """Why the step was refused ("" when it ran)."""
    map_depth_mm: np.ndarray | None = field(default=None, compare=False, repr=False)
    """The frame as the map read it (`ObstacleMap.pooled`: min-pooled to the grid's resolution),
    read-only; None on a hold step or a refused one. What the flight log records for the replay."""


HOLD = VelocityReference()


def perception_step(avoidance: Avoidance, step: PerceptionInput) -> PerceptionOutput:
    """One step of the paper's section V on the map `avoidance.map` (mutated). A refused step (see
    PerceptionInput.problem) leaves the map untouched and holds."""
    problem = step.problem()
    obstacle_map = avoidance.map
    if problem:
        return PerceptionOutput(HOLD, None, None, obstacle_map.collision_probability(), problem)
    obstacle_map.predict(step.velocity_h_mps, step.yaw_rate_radps, step.dt_s, step.velocity_sigma_mps)
    update = map_depth = None
    if step.frame is not None:
        map_depth = obstacle_map.pooled(step.frame.depth_mm)
        update = obstacle_map.update(map_depth, step.roll_rad, step.pitch_rad, step.ground_distance_m)
        map_depth.flags.writeable = False  # only now: the kernels are compiled for writeable arrays
    result = avoidance.step(step.command, step.dt_s, step.ground_distance_m)
    return PerceptionOutput(VelocityReference(result.velocity_h_mps, result.yaw_rate_radps), result, update,
                            obstacle_map.collision_probability(), map_depth_mm=map_depth)


@dataclass
class PerceptionStats:
    steps: int = 0
    frames: int = 0
    """Steps with a depth frame."""
    holds: int = 0
    """Steps without one (camera lost, disabled, or late)."""
    refused: int = 0
    rejected_frames: int = 0
    """Frames of the wrong size or type (counted, not used)."""


LATENCY_WINDOW = 1024


class PerceptionLoop:
    """The daemon's perception task: `await run()` (critical); `frames` is set by the camera task."""

    def __init__(self, config: Config, clock: Clock, state: Callable[[], VehicleState],
                 command: Callable[[], OperatorCommand], on_reference: Callable[[VelocityReference], None],
                 on_input: Callable[[PerceptionInput], None] | None = None,
                 on_output: Callable[[PerceptionInput, PerceptionOutput], None] | None = None):
        """on_input is called on the loop right after the step's inputs are captured, before anything else
        can run (the flight log's order is the order the estimator and the map saw their inputs);
        on_output when the step's reference is in force."""
        self.avoidance = build_avoidance(config)
        self._camera = config.camera.to_camera()
        self._hold_period_s = config.perception.hold_period_s
        self._clock = clock
        self._state = state
        self._command = command
        self._on_reference = on_reference
        self._on_input = on_input
        self._on_output = on_output
        self.frames: LatestSlot[DepthFrame] | None = None
        """The camera's slot while it streams; None while it is down."""
        self.stats = PerceptionStats()
        self._latency_ms = np.full(LATENCY_WINDOW, np.nan)
        self._worker_nice = config.perception.worker_nice
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception",
                                            initializer=self._demote_worker)
        self._last_t_s: float | None = None
        self.last_output: PerceptionOutput | None = None
        self.last_frame_rx_s = -math.inf
        """When the newest frame a step used was received (daemon clock)."""

    def _demote_worker(self) -> None:
        """In the worker thread, as it starts: below the event loop (companiond/threads.py)."""
        problem = demote_this_thread(self._worker_nice)
        if problem:
            log.warning("perception worker keeps the event loop's priority (%s): the IMU may wait behind "
                        "depth frames when the cores are busy", problem)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    def set_recorder(self, on_input: Callable[[PerceptionInput], None] | None,
                     on_output: Callable[[PerceptionInput, PerceptionOutput], None] | None) -> None:
        """Replace the step callbacks (between steps: the loop reads them once per step)."""
        self._on_input, self._on_output = on_input, on_output

    def _usable(self, frame: DepthFrame) -> bool:
        c, depth = self._camera, frame.depth_mm
        if depth.shape == (c.height, c.width) and depth.dtype == np.uint16:
            return True
        if not self.stats.rejected_frames:
            log.error("depth frame %s %s refused: the map is set up for %dx%d uint16", depth.dtype, depth.shape,
                      c.width, c.height)
        self.stats.rejected_frames += 1
        return False

    async def _next_frame(self) -> DepthFrame | None:
        slot = self.frames
        if slot is None:
            await self._clock.sleep(self._hold_period_s)
            return None
        try:
            return await within(self._clock, slot.get(), self._hold_period_s)
        except TimeoutError:
            return None

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            frame = await self._next_frame()
            if frame is not None and not self._usable(frame):
                frame = None
            now_s = self._clock.monotonic_s()
            t_s = frame.t_rx_s if frame is not None else now_s
            dt_s = 0.0 if self._last_t_s is None else t_s - self._last_t_s
            self._last_t_s = t_s
            step = PerceptionInput.capture(t_s, dt_s, frame, self._state(), self._command())
            if self._on_input is not None:
                self._on_input(step)
            output = await loop.run_in_executor(self._executor, perception_step, self.avoidance, step)
            self._on_reference(output.reference)
            self._count(step, output)
            if self._on_output is not None:
                self._on_output(step, output)

    def _count(self, step: PerceptionInput, output: PerceptionOutput) -> None:
        stats = self.stats
        stats.steps += 1
        self.last_output = output
        if output.refused:
            if not stats.refused:
                log.error("perception step refused: %s (holding)", output.refused)
            stats.refused += 1
        if step.frame is None:
            stats.holds += 1
            return
        self.last_frame_rx_s = step.frame.t_rx_s
        self._latency_ms[stats.frames % LATENCY_WINDOW] = (self._clock.monotonic_s() - step.frame.t_rx_s) * 1e3
        stats.frames += 1

    def latency_ms(self) -> np.ndarray:
        """The receipt-to-reference latencies of the last LATENCY_WINDOW frame steps (milliseconds), oldest
        first (the benches take the newest as the tail)."""
        frames = self.stats.frames
        if frames <= LATENCY_WINDOW:
            return self._latency_ms[:frames].copy()
        start = frames % LATENCY_WINDOW
        return np.concatenate((self._latency_ms[start:], self._latency_ms[:start]))

    def summary(self) -> str:
        stats, latency = self.stats, self.latency_ms()
        lat = (f"{np.percentile(latency, 50):.1f}/{np.percentile(latency, 99):.1f}ms" if len(latency) else "-")
        collision = "?" if self.last_output is None else f"{self.last_output.collision_probability:.2f}"
        return (f"map: frames={stats.frames} holds={stats.holds} refused={stats.refused + stats.rejected_frames} "
                f"latency(p50/p99)={lat} pc={collision}")
