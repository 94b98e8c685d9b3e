"""The perception loop (companiond/perception.py): what one step does with a frame, a hold and a bad input;
the asyncio edge around it; and the determinism the flight-log replay depends on.

Frames are rendered by the project's renderer (sim/depth_camera.py) through the Xtion's QVGA mode;
the map and the avoidance are the ones the daemon builds from the default configuration. The loop
runs on a FakeClock: time moves only when the test moves it, so hold periods are exact; the step
itself runs in the loop's worker thread, and the test waits for its output to come back.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import struct
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest

from companiond.clock import FakeClock
from companiond.config import Config
from companiond.control import VelocityReference
from companiond.perception import (
    MAX_STEP_S,
    PerceptionInput,
    PerceptionLoop,
    PerceptionOutput,
    build_avoidance,
    perception_step,
)
from drivers.xtion.frames import DepthFrame, read_only
from drivers.xtion.latest import LatestSlot
from filters.estimator import VehicleState
from occupancy.avoidance import Avoidance, OperatorCommand
from occupancy.avoidance import warm_up as warm_up_avoidance
from occupancy.geometry import DepthCamera
from occupancy.map import warm_up as warm_up_map
from sim.depth_camera import Box, DepthRenderer, World, wall_ahead
from sim.depth_camera import warm_up as warm_up_renderer

CONFIG = Config()
CAMERA = DepthCamera.xtion(320)
FRAME_S = 1.0 / 30.0
AHEAD = OperatorCommand((0.5, 0.0, 0.0), 0.0)
"""The operator pushes forward at 0.5 m/s."""
STILL = OperatorCommand((0.0, 0.0, 0.0), 0.0)
CEILING = Box((-20.0, -20.0, -2.8), (20.0, 20.0, -2.6))
"""A room's ceiling: without one the avoidance may climb over a wall it cannot pass."""
GUARD_S = 10.0
"""Real-time guard on waits that a bug would otherwise turn into a hang (never reached when passing)."""


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    warm_up_map()
    warm_up_avoidance()
    warm_up_renderer()


def vehicle(velocity_h_mps: tuple[float, float, float] = (0.0, 0.0, 0.0), *, roll_rad: float = 0.0,
            pitch_rad: float = 0.0, yaw_rate_radps: float = 0.0, ground_distance_m: float = 1.0,
            sigma_h_mps: tuple[float, float, float] = (0.01, 0.01, 0.01)) -> VehicleState:
    return VehicleState(0.0, velocity_h_mps, sigma_h_mps, ground_distance_m, roll_rad, pitch_rad, yaw_rate_radps,
                        False, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def render(world: World, position_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0), yaw_rad: float = 0.0,
           noise_m_per_m2: float = 0.0, seed: int = 0) -> np.ndarray:
    return read_only(DepthRenderer(CAMERA, world, noise_m_per_m2, 0.0, seed).render(np.array(position_ned_m),
                                                                                     yaw_rad))


def frame(depth: np.ndarray, index: int, t_rx_s: float | None = None) -> DepthFrame:
    return DepthFrame(depth, index * 33_333, index * FRAME_S if t_rx_s is None else t_rx_s, index)


def see(avoidance: Avoidance, depth: np.ndarray, count: int, command: OperatorCommand = STILL,
        state: VehicleState | None = None) -> list[PerceptionOutput]:
    """`count` frame steps of the same depth image, 30 Hz, the vehicle still."""
    return [perception_step(avoidance, PerceptionInput.capture(i * FRAME_S, FRAME_S if i else 0.0,
                                                               frame(depth, i), state or vehicle(), command))
            for i in range(count)]


def nearest_ahead_m(avoidance: Avoidance) -> float:
    """The nearest occupied bin ahead of the vehicle (H), within half a metre of its course."""
    occupied = avoidance.map.occupancy_h(0.5)
    ahead = occupied[(np.abs(occupied[:, 1]) < 0.5) & (occupied[:, 0] > 0.0)]
    return float(ahead[:, 0].min())


# ---------------------------------------------------------------- PerceptionInput


@pytest.mark.parametrize("width", [320, 640])
def test_the_pooled_frame_updates_the_map_as_the_camera_frame_does(width: int) -> None:
    """The flight log keeps each frame as the map read it (ObstacleMap.pooled): updating with that is the
    same update, bit for bit, at QVGA (pooled 2x2) and VGA (4x4), holes (0) and far returns included."""
    rng = np.random.default_rng(width)
    config = Config.model_validate({"camera": {"width": width, "height": width * 3 // 4}})
    camera_fed, pooled_fed = build_avoidance(config).map, build_avoidance(config).map
    height = width * 3 // 4
    for i in range(12):
        depth = rng.integers(400, 6000, size=(height, width), dtype=np.uint16)
        depth[rng.random((height, width)) < 0.2] = 0  # no return
        depth[: height // 3 + i, : width // 4] = 1500 + 10 * i  # a wall near, moving
        depth = read_only(depth)
        pooled = camera_fed.pooled(depth)
        assert pooled.shape == (camera_fed.grid_camera.height, camera_fed.grid_camera.width)
        assert pooled_fed.pooled(pooled) is pooled  # already at the grid's resolution: as it is
        stats = []
        for obstacle_map, image in ((camera_fed, depth), (pooled_fed, pooled)):
            obstacle_map.predict((0.2, 0.05, 0.0), 0.1, FRAME_S, 0.02)
            stats.append(obstacle_map.update(image, 0.01 * i, -0.02, 1.0))
        assert stats[0] == stats[1], i
        for array in ("prob", "known", "odometry", "pose"):
            assert np.array_equal(getattr(camera_fed, array), getattr(pooled_fed, array)), (i, array)
    with pytest.raises(ValueError, match="uint16"):
        camera_fed.pooled(np.zeros((height + 2, width), dtype=np.uint16))


def test_capture_takes_the_estimate_and_caps_the_step() -> None:
    state = vehicle((0.1, -0.2, 0.05), roll_rad=0.01, pitch_rad=-0.02, yaw_rate_radps=0.3, ground_distance_m=1.3,
                    sigma_h_mps=(0.02, 0.05, 9.0))
    step = PerceptionInput.capture(12.5, 0.04, None, state, AHEAD)
    assert step == PerceptionInput(12.5, 0.04, None, (0.1, -0.2, 0.05), 0.05, 0.3, 0.01, -0.02, 1.3, AHEAD)
    assert step.problem() == ""
    assert PerceptionInput.capture(0.0, -0.3, None, state, AHEAD).dt_s == 0.0  # a step back in time: none
    assert PerceptionInput.capture(0.0, 7.0, None, state, AHEAD).dt_s == MAX_STEP_S  # a starved loop


_GOOD = dict(velocity_h_mps=(0.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0, yaw_rate_radps=0.0, ground_distance_m=1.0,
             sigma_h_mps=(0.01, 0.01, 0.01))
BAD_INPUTS: dict[str, tuple[dict[str, Any], OperatorCommand]] = {
    "NaN roll": ({"roll_rad": math.nan}, AHEAD),
    "inf pitch": ({"pitch_rad": math.inf}, AHEAD),
    "inf velocity": ({"velocity_h_mps": (math.inf, 0.0, 0.0)}, AHEAD),
    "NaN vertical velocity": ({"velocity_h_mps": (0.0, 0.0, math.nan)}, AHEAD),
    "NaN yaw rate": ({"yaw_rate_radps": math.nan}, AHEAD),
    "inf velocity sigma": ({"sigma_h_mps": (0.01, math.inf, 0.01)}, AHEAD),
    "NaN ground distance": ({"ground_distance_m": math.nan}, AHEAD),
    "NaN command": ({}, OperatorCommand((math.nan, 0.0, 0.0), 0.0)),
    "inf command": ({}, OperatorCommand((0.0, -math.inf, 0.0), 0.0)),
    "NaN command yaw rate": ({}, OperatorCommand((0.5, 0.0, 0.0), math.nan)),
}


@pytest.mark.parametrize(("overrides", "command"), BAD_INPUTS.values(), ids=BAD_INPUTS.keys())
def test_a_non_finite_input_is_a_problem(overrides: dict[str, Any], command: OperatorCommand) -> None:
    step = PerceptionInput.capture(0.0, 0.1, None, vehicle(**{**_GOOD, **overrides}), command)
    assert step.problem() != ""


def test_a_nan_lateral_velocity_sigma_is_a_problem() -> None:
    step = PerceptionInput.capture(0.0, 0.1, None, vehicle(sigma_h_mps=(0.01, math.nan, 0.01)), AHEAD)
    assert step.problem() != ""


def test_a_nan_step_length_is_refused_not_raised() -> None:
    step = PerceptionInput.capture(0.0, math.nan, None, vehicle(), AHEAD)
    output = perception_step(build_avoidance(CONFIG), step)
    assert output.refused != "" and output.reference == VelocityReference()


def test_an_unknown_ground_distance_is_not_a_problem() -> None:
    # no range reading (infinite: nothing below within range) is normal: the avoidance then sees no floor
    assert PerceptionInput.capture(0.0, 0.1, None, vehicle(ground_distance_m=math.inf), AHEAD).problem() == ""


# ---------------------------------------------------------------- perception_step


def test_a_wall_close_ahead_holds_the_operators_push() -> None:
    avoidance = build_avoidance(CONFIG)
    outputs = see(avoidance, render(World((wall_ahead(0.8),))), 15, AHEAD)
    for output in outputs:
        assert output.refused == "" and output.result is not None and output.update is not None
        assert output.reference.velocity_h_mps[0] <= AHEAD.velocity_h_mps[0]  # never faster toward it
        assert output.reference == VelocityReference(output.result.velocity_h_mps, output.result.yaw_rate_radps)
    assert outputs[-1].update.detections > 0  # type: ignore[union-attr]
    assert all(o.reference.velocity_h_mps[0] <= 0.02 for o in outputs[5:])  # after a few frames: no closer
    assert outputs[-1].result.blocked  # type: ignore[union-attr]
    assert nearest_ahead_m(avoidance) == pytest.approx(0.8, abs=0.1)


def test_flying_at_a_wall_slows_and_stops_short_of_it() -> None:
    # Closed loop: the vehicle flies the reference exactly; the frames are rendered where it is.
    avoidance = build_avoidance(CONFIG)
    renderer = DepthRenderer(CAMERA, World((wall_ahead(2.0, (-2.6, 0.0)), CEILING)), 0.0015, 0.0, 1)
    position, velocity = np.array([0.0, 0.0, -1.0]), (0.0, 0.0, 0.0)
    forward = []
    for i in range(110):
        depth = read_only(renderer.render(position, 0.0))
        step = PerceptionInput.capture(i * FRAME_S, FRAME_S if i else 0.0, frame(depth, i), vehicle(velocity), AHEAD)
        velocity = perception_step(avoidance, step).reference.velocity_h_mps
        forward.append(velocity[0])
        position = position + np.asarray(velocity) * FRAME_S
    assert max(forward) <= AHEAD.velocity_h_mps[0]
    assert forward[0] > 0.3  # free space seen ahead: it does fly toward the wall
    assert position[0] > 0.8  # and gets well on the way
    assert 2.0 - position[0] >= 0.40  # but stops outside the body and its margin
    assert all(abs(v) < 0.02 for v in forward[-10:])  # stopped, however long the operator pushes


@pytest.mark.parametrize(("overrides", "command"), BAD_INPUTS.values(), ids=BAD_INPUTS.keys())
def test_a_refused_step_holds_and_leaves_the_map_untouched(overrides: dict[str, Any],
                                                           command: OperatorCommand) -> None:
    avoidance = build_avoidance(CONFIG)
    depth = render(World((wall_ahead(1.5),)))
    see(avoidance, depth, 3, AHEAD)
    m = avoidance.map
    before = (m.prob.copy(), m.known.copy(), m.odometry.copy(), m.pose.copy(), m.collision_probability())
    bad = PerceptionInput.capture(3 * FRAME_S, FRAME_S, frame(depth, 3), vehicle(**{**_GOOD, **overrides}), command)
    output = perception_step(avoidance, bad)
    assert output.refused != ""
    assert output.reference == VelocityReference((0.0, 0.0, 0.0), 0.0)
    assert output.result is None and output.update is None
    assert output.collision_probability == before[4]
    after = (m.prob, m.known, m.odometry, m.pose)
    for was, now in zip(before, after, strict=False):
        assert np.array_equal(was, now)
    # and the next good step runs as before
    good = perception_step(avoidance, PerceptionInput.capture(4 * FRAME_S, FRAME_S, frame(depth, 4), vehicle(), AHEAD))
    assert good.refused == "" and good.result is not None


def test_hold_steps_age_and_move_the_map() -> None:
    avoidance = build_avoidance(CONFIG)
    see(avoidance, render(World((wall_ahead(1.5),))), 12)
    m = avoidance.map
    wall_m, known = nearest_ahead_m(avoidance), float(m.known.sum())
    odometry = m.odometry.copy()
    for j in range(5):  # no frames for 0.5 s, the estimate says 0.4 m/s forward
        output = perception_step(avoidance, PerceptionInput.capture(1.0 + 0.1 * j, 0.1, None, vehicle((0.4, 0.0, 0.0)),
                                                                    STILL))
        assert output.update is None and output.result is not None and output.refused == ""
        assert float(m.known.sum()) < known  # knowledge ages without a frame to renew it
        known = float(m.known.sum())
    assert nearest_ahead_m(avoidance) == pytest.approx(wall_m - 0.2, abs=1e-6)  # moved with the vehicle
    assert m.odometry[0] - odometry[0] == pytest.approx(0.2, abs=1e-9)


def test_hold_steps_keep_the_vehicle_off_what_it_remembers() -> None:
    avoidance = build_avoidance(CONFIG)
    see(avoidance, render(World((wall_ahead(0.8),))), 10, AHEAD)
    for j in range(20):  # the camera is lost for 2 s; the operator keeps pushing toward the wall
        output = perception_step(avoidance, PerceptionInput.capture(1.0 + 0.1 * j, 0.1, None, vehicle(), AHEAD))
        assert output.result is not None and output.update is None
        assert output.reference.velocity_h_mps[0] <= 0.02, j


def test_hold_steps_on_an_empty_map_do_not_fly_into_the_unknown_at_full_speed() -> None:
    # Never seen anything: unknown is not free, so the push ahead is not flown as commanded.
    avoidance = build_avoidance(CONFIG)
    outputs = [perception_step(avoidance, PerceptionInput.capture(0.1 * j, 0.1 if j else 0.0, None, vehicle(), AHEAD))
               for j in range(10)]
    assert all(o.reference.velocity_h_mps[0] < AHEAD.velocity_h_mps[0] for o in outputs)


# ---------------------------------------------------------------- PerceptionLoop on a fake clock


class Recorder:
    """The loop's three callbacks, recording what they were given and in which order."""

    def __init__(self) -> None:
        self.events: list[tuple[str, Any]] = []
        self.inputs: list[PerceptionInput] = []
        self.outputs: list[tuple[PerceptionInput, PerceptionOutput]] = []
        self.references: list[VelocityReference] = []

    def on_input(self, step: PerceptionInput) -> None:
        self.events.append(("input", step))
        self.inputs.append(step)

    def on_reference(self, reference: VelocityReference) -> None:
        self.events.append(("reference", reference))
        self.references.append(reference)

    def on_output(self, step: PerceptionInput, output: PerceptionOutput) -> None:
        self.events.append(("output", (step, output)))
        self.outputs.append((step, output))


async def until(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + GUARD_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.001)


@contextlib.asynccontextmanager
async def running(clock: FakeClock, state: Callable[[], VehicleState] = vehicle,
                  command: Callable[[], OperatorCommand] = lambda: AHEAD):
    recorder = Recorder()
    loop = PerceptionLoop(CONFIG, clock, state, command, recorder.on_reference, recorder.on_input, recorder.on_output)
    task = asyncio.create_task(loop.run(), name="perception")
    try:
        yield loop, recorder
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        loop.close()


async def step_once(clock: FakeClock, loop: PerceptionLoop, recorder: Recorder, advance_s: float = 0.0) -> None:
    """Wait until the loop waits on the clock, move the clock, and wait for the step's output."""
    count = len(recorder.outputs)
    await until(lambda: clock.sleepers == 1, "the loop to wait")
    if advance_s:
        await clock.advance(advance_s)
    await until(lambda: len(recorder.outputs) > count, "the step's output")
    assert len(recorder.outputs) == count + 1


def test_without_a_camera_the_loop_holds_every_hold_period() -> None:
    clock = FakeClock(start_s=50.0)

    async def main() -> None:
        async with running(clock) as (loop, recorder):
            await until(lambda: clock.sleepers == 1, "the first wait")
            await clock.advance(0.09)
            await asyncio.sleep(0.01)
            assert recorder.inputs == []  # not yet a hold period
            await step_once(clock, loop, recorder, 0.01)
            for _ in range(4):
                await step_once(clock, loop, recorder, CONFIG.perception.hold_period_s)
            assert [step.t_s for step in recorder.inputs] == pytest.approx([50.1, 50.2, 50.3, 50.4, 50.5])
            assert [step.dt_s for step in recorder.inputs] == pytest.approx([0.0, 0.1, 0.1, 0.1, 0.1])
            assert all(step.frame is None for step in recorder.inputs)
            stats = loop.stats
            assert (stats.steps, stats.frames, stats.holds, stats.refused, stats.rejected_frames) == (5, 0, 5, 0, 0)
            assert len(loop.latency_ms()) == 0
            assert all(output.update is None and output.result is not None for _, output in recorder.outputs)

    asyncio.run(main())


def test_each_frame_is_one_step_with_its_callbacks_in_order() -> None:
    clock = FakeClock(start_s=10.0)
    depth = render(World((wall_ahead(1.5),)))

    async def main() -> None:
        async with running(clock) as (loop, recorder):
            slot: LatestSlot[DepthFrame] = LatestSlot()
            loop.frames = slot
            sent = []
            for i in range(6):
                await until(lambda: clock.sleepers == 1, "the loop to wait for a frame")
                sent.append(frame(depth, i, t_rx_s=clock.monotonic_s() - 0.004))  # received 4 ms ago
                slot.put(sent[-1])
                await step_once(clock, loop, recorder)
                await clock.advance(FRAME_S)
            assert [step.frame for step in recorder.inputs] == sent  # each frame, once, in order
            assert [step.t_s for step in recorder.inputs] == [f.t_rx_s for f in sent]
            assert recorder.inputs[0].dt_s == 0.0
            assert [step.dt_s for step in recorder.inputs[1:]] == pytest.approx([FRAME_S] * 5)
            assert loop.stats.frames == 6 and loop.stats.steps == 6 and loop.stats.holds == 0
            latency = loop.latency_ms()
            assert len(latency) == 6 and latency == pytest.approx([4.0] * 6)  # on the loop's clock
            # input, reference, output for each step; the output's step is the input's object
            assert [kind for kind, _ in recorder.events] == ["input", "reference", "output"] * 6
            for i in range(6):
                (_, step), (_, reference), (_, (step_out, output)) = recorder.events[3 * i: 3 * i + 3]
                assert step_out is step
                assert reference is output.reference and output.update is not None
            assert recorder.references == [output.reference for _, output in recorder.outputs]
            assert loop.last_output is recorder.outputs[-1][1]

    asyncio.run(main())


def test_a_silent_camera_still_gets_hold_steps_between_frames() -> None:
    clock = FakeClock()
    depth = render(World((wall_ahead(1.5),)))

    async def main() -> None:
        async with running(clock) as (loop, recorder):
            slot: LatestSlot[DepthFrame] = LatestSlot()
            loop.frames = slot
            await until(lambda: clock.sleepers == 1, "the loop to wait for a frame")
            slot.put(frame(depth, 0, clock.monotonic_s()))
            await step_once(clock, loop, recorder)
            for _ in range(3):  # the camera goes quiet: one hold step per hold period
                await step_once(clock, loop, recorder, CONFIG.perception.hold_period_s)
            slot.put(frame(depth, 1, clock.monotonic_s()))
            await step_once(clock, loop, recorder)
            assert [step.frame is not None for step in recorder.inputs] == [True, False, False, False, True]
            assert [step.t_s for step in recorder.inputs] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.3])
            assert (loop.stats.frames, loop.stats.holds) == (2, 3) and len(loop.latency_ms()) == 2

    asyncio.run(main())


def test_a_frame_of_the_wrong_shape_or_type_is_counted_and_not_used() -> None:
    clock = FakeClock()
    depth = render(World((wall_ahead(1.5),)))
    wrong = [frame(read_only(np.zeros((120, 160), np.uint16)), 0, 0.0),
             frame(read_only(np.zeros((240, 320), np.float32)), 1, 0.0),
             frame(read_only(np.zeros((480, 640), np.uint16)), 2, 0.0)]

    async def main() -> None:
        async with running(clock) as (loop, recorder):
            slot: LatestSlot[DepthFrame] = LatestSlot()
            loop.frames = slot
            for bad in wrong:
                await until(lambda: clock.sleepers == 1, "the loop to wait for a frame")
                slot.put(bad)
                await step_once(clock, loop, recorder)
            prob = loop.avoidance.map.prob.copy()
            slot.put(frame(depth, 3, 0.0))
            await step_once(clock, loop, recorder)
            assert loop.stats.rejected_frames == 3
            assert [step.frame is None for step in recorder.inputs] == [True, True, True, False]
            assert [output.update is None for _, output in recorder.outputs] == [True, True, True, False]
            assert (loop.stats.frames, loop.stats.holds, loop.stats.steps) == (1, 3, 4)
            assert len(loop.latency_ms()) == 1
            assert not np.array_equal(prob, loop.avoidance.map.prob)  # the good frame is used
            assert "refused=3" in loop.summary()

    asyncio.run(main())


def test_a_refused_step_in_the_loop_holds_and_is_counted() -> None:
    clock = FakeClock()
    states = iter([vehicle(), vehicle(roll_rad=math.nan), vehicle()])

    async def main() -> None:
        async with running(clock, state=lambda: next(states)) as (loop, recorder):
            for _ in range(3):
                await step_once(clock, loop, recorder, CONFIG.perception.hold_period_s)
            assert [output.refused != "" for _, output in recorder.outputs] == [False, True, False]
            assert recorder.references[1] == VelocityReference()
            assert loop.stats.refused == 1 and loop.stats.steps == 3

    asyncio.run(main())


def test_close_stops_the_worker_thread() -> None:
    clock = FakeClock()

    def workers() -> set[threading.Thread]:
        return {t for t in threading.enumerate() if t.name.startswith("perception")}

    async def main() -> None:
        before = workers()
        recorder = Recorder()
        loop = PerceptionLoop(CONFIG, clock, vehicle, lambda: AHEAD, recorder.on_reference)
        task = asyncio.create_task(loop.run())
        await until(lambda: clock.sleepers == 1, "the loop to wait")
        await clock.advance(CONFIG.perception.hold_period_s)
        await until(lambda: len(recorder.references) == 1, "a step")
        started = workers() - before
        assert len(started) == 1  # its one worker, where the map lives
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        loop.close()
        assert not any(t.is_alive() for t in started)

    asyncio.run(main())


def test_the_latencies_come_oldest_first_and_the_newest_are_the_tail() -> None:
    """The benches read the newest frames' latencies as the tail of latency_ms(), past the ring's wrap too."""
    from companiond.perception import LATENCY_WINDOW, PerceptionOutput

    async def main() -> None:
        clock = FakeClock(100.0)
        loop = PerceptionLoop(CONFIG, clock, vehicle, lambda: AHEAD, lambda reference: None)
        try:
            output = PerceptionOutput(VelocityReference(), None, None, 0.0)
            for k in range(LATENCY_WINDOW + 300):  # frame k took k microseconds from receipt
                step = PerceptionInput.capture(100.0, 0.0, frame(np.zeros((240, 320), np.uint16), k, 100.0 - k * 1e-6),
                                               vehicle(), AHEAD)
                loop._count(step, output)
            latency = loop.latency_ms()
            assert len(latency) == LATENCY_WINDOW
            np.testing.assert_allclose(latency, np.arange(300, LATENCY_WINDOW + 300) * 1e-3, atol=1e-6)
        finally:
            loop.close()

    asyncio.run(main())


# ---------------------------------------------------------------- determinism (the replay)


def _bits(value: Any) -> Any:
    """A form of `value` equal only for bit-identical numbers (NaN equal to itself, -0.0 not to 0.0)."""
    if isinstance(value, float | np.floating):
        return struct.pack("<d", float(value))
    if isinstance(value, np.ndarray):
        return value.dtype.str, value.shape, value.tobytes()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return tuple((f.name, _bits(getattr(value, f.name))) for f in dataclasses.fields(value))
    if isinstance(value, tuple | list):
        return tuple(_bits(v) for v in value)
    return value


def test_the_same_inputs_give_bit_identical_outputs_and_maps() -> None:
    """What `companiond replay` relies on: a flight's recorded inputs, fed to a fresh avoidance, give the
    flight's outputs again, bit for bit. The flight is closed loop (the vehicle flies each reference,
    so the look turns it and the avoidance searches, climbs and re-plans) at a wall with a box in front,
    with noisy frames, a lost camera (hold steps) and a bad estimate (a refused step)."""
    world = World((wall_ahead(2.0, (-2.6, 0.0)), Box((0.9, 0.3, -2.0), (1.3, 0.7, 0.0)), CEILING))
    renderer = DepthRenderer(CAMERA, world, 0.002, 0.01, 7)
    flown, replayed, from_pooled = build_avoidance(CONFIG), build_avoidance(CONFIG), build_avoidance(CONFIG)
    position, yaw, t_s, reference = np.array([0.0, 0.0, -1.0]), 0.0, 0.0, VelocityReference()
    seen: set[str] = set()
    refused, holds = 0, 0
    # the daemon steps in its worker thread, the replay in the caller's: the thread must not matter
    with ThreadPoolExecutor(max_workers=1) as worker:
        for i in range(80):
            dt = 0.0 if i == 0 else FRAME_S
            v, yaw_rate = reference.velocity_h_mps, reference.yaw_rate_radps
            position = position + np.array([math.cos(yaw) * v[0] - math.sin(yaw) * v[1],
                                            math.sin(yaw) * v[0] + math.cos(yaw) * v[1], v[2]]) * dt
            yaw, t_s = yaw + yaw_rate * dt, t_s + dt
            roll, pitch = 0.02 * math.sin(i / 3), -0.03
            depth = read_only(renderer.render(position, yaw, roll, pitch))
            state = vehicle(v, roll_rad=math.nan if i == 55 else roll, pitch_rad=pitch, yaw_rate_radps=yaw_rate,
                            ground_distance_m=-position[2], sigma_h_mps=(0.02, 0.03, 0.05))
            command = OperatorCommand((0.5, 0.15 if (i // 10) % 2 else -0.1, 0.0), 0.2 if 25 <= i < 35 else 0.0)
            step = PerceptionInput.capture(t_s, dt, None if 45 <= i < 50 else frame(depth, i, t_s), state, command)
            a = worker.submit(perception_step, flown, step).result()
            b = perception_step(replayed, step)
            # what the flight log keeps of the frame: the map's pooled copy of it (a.map_depth_mm)
            pooled = step if a.map_depth_mm is None or step.frame is None else dataclasses.replace(
                step, frame=dataclasses.replace(step.frame, depth_mm=np.array(a.map_depth_mm)))
            c = perception_step(from_pooled, pooled)
            for other, other_avoidance in ((b, replayed), (c, from_pooled)):
                for name in ("reference", "update", "collision_probability", "refused"):
                    assert _bits(getattr(a, name)) == _bits(getattr(other, name)), (i, name)
                assert (a.result is None) == (other.result is None), i
                if a.result is not None and other.result is not None:
                    for field in dataclasses.fields(a.result):
                        assert _bits(getattr(a.result, field.name)) == _bits(getattr(other.result, field.name)), \
                            (i, field.name)
                for array in ("prob", "known", "odometry", "pose"):
                    assert np.array_equal(getattr(flown.map, array), getattr(other_avoidance.map, array)), (i, array)
            if a.result is not None:
                seen.add(a.result.look)
            assert (a.map_depth_mm is None) == (step.frame is None or a.refused != ""), i
            refused += a.refused != ""
            holds += a.update is None and not a.refused
            if not a.refused:
                reference = a.reference
    assert {"", "lead", "search"} <= seen  # the flight did exercise the look and the search
    assert (refused, holds) == (1, 5)


_NO_COMPILE_IN_FLIGHT = """
import numpy as np
from companiond.config import Config
from companiond.kernels import warm_up_kernels
from companiond.perception import PerceptionInput, build_avoidance, perception_step
from drivers.xtion.frames import DepthFrame, read_only
from filters.estimator import VehicleState
from occupancy import _avoid_kernels, _kernels, _register_kernels
from occupancy.avoidance import OperatorCommand

def signatures():
    return {(module.__name__, name): len(kernel.signatures) for module in (_kernels, _avoid_kernels, _register_kernels)
            for name, kernel in vars(module).items() if hasattr(kernel, "signatures")}

warm_up_kernels()
before = signatures()
state = VehicleState(0.0, (0.2, 0.0, 0.0), (0.01, 0.01, 0.01), 1.0, 0.01, -0.02, 0.1, False, (0.0,) * 3, (0.0,) * 3)
for width in (320, 640):
    config = Config.model_validate({"camera": {"width": width, "height": width * 3 // 4}})
    avoidance = build_avoidance(config)
    for i in range(4):
        depth = read_only(np.random.default_rng(i).integers(0, 5000, (width * 3 // 4, width), dtype=np.uint16))
        frame = None if i == 2 else DepthFrame(depth, i * 33333, i / 30, i)  # a hold step too
        perception_step(avoidance, PerceptionInput.capture(i / 30, 1 / 30 if i else 0.0, frame, state,
                                                           OperatorCommand((0.4, 0.1, 0.0), 0.1)))
print({key: (before.get(key, 0), count) for key, count in signatures().items() if count != before.get(key, 0)})
"""


def test_no_kernel_compiles_in_flight_after_the_warm_up() -> None:
    """A numba compile holds the GIL (300 ms for one kernel, cold): in flight it would stall the 500 Hz IMU
    and the daemon would lose the FC. After warm_up_kernels, the daemon's steps (read-only frames from
    the driver, QVGA and VGA, hold steps) must find every kernel compiled for their argument types."""
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run([sys.executable, "-c", _NO_COMPILE_IN_FLIGHT], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "{}", done.stdout
