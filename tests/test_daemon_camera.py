"""The daemon's camera task with each backend: the real OpenNI2 code path on its Dummy device, and no
camera at all. In both the perception loop runs, and the daemon flies on: a camera is restartable."""

from __future__ import annotations

import gc
import re
from pathlib import Path

import pytest

from tests.daemon_runs import run_daemon, write_config

ROOT = Path(__file__).resolve().parent.parent


def _run(tmp_path: Path, camera: str, seconds: float = 4.0) -> str:
    config = write_config(tmp_path, f"""[fc]
backend = "emulated"
[px4flow]
backend = "emulated"
[camera]
{camera}
[flight_log]
enabled = false""", status_period_s=0.5)
    return run_daemon(config, seconds)


def _last_health(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if " map: frames=" in line]
    assert lines, stderr
    return lines[-1]


def test_the_daemon_maps_from_openni2s_dummy_device(tmp_path):
    pytest.importorskip("openni", reason="needs the openni bindings")
    from drivers.xtion.openni2_camera import find_runtime
    from drivers.xtion.source import CameraError

    try:
        runtime = find_runtime()
    except CameraError as exc:
        pytest.skip(f"no OpenNI2 runtime: {exc}")
    if not any(runtime.drivers.glob("libDummyDevice.so*")):
        pytest.skip("no Dummy driver in the OpenNI2 runtime")
    stderr = _run(tmp_path, 'backend = "openni2"\nuri = "Dummy"\ncolour = true')
    health = _last_health(stderr)
    frames = int(re.search(r"map: frames=(\d+)", health).group(1))
    depth = int(re.search(r"camera=up depth=(\d+)", health).group(1))
    assert depth >= 60 and frames >= 60, health  # 30 Hz for the seconds after READY
    assert "rejected=0" in health and "camera=running/0r" in health


def test_without_a_camera_the_map_still_steps_and_the_daemon_flies_on(tmp_path):
    stderr = _run(tmp_path, 'backend = "disabled"', seconds=2.0)
    health = _last_health(stderr)
    assert "camera=disabled" in health and "map: frames=0" in health
    holds = int(re.search(r"holds=(\d+)", health).group(1))
    assert holds >= 10  # every hold_period_s (0.1 s)


def test_a_camera_that_cannot_open_is_retried_and_does_not_stop_the_daemon(tmp_path):
    stderr = _run(tmp_path, 'backend = "openni2"\nuri = "no-such-device"\nopenni2_dir = "/nonexistent"', seconds=2.0)
    health = _last_health(stderr)
    assert "camera=down" in health and re.search(r"camera=backoff/\d+r", health), health
    assert "task camera failed" in stderr


def test_a_reference_the_perception_loop_stopped_renewing_is_not_flown():
    import asyncio

    from companiond.clock import FakeClock
    from companiond.config import Config
    from companiond.control import VelocityReference
    from companiond.daemon import REFERENCE_STALE_S, Daemon

    async def scenario() -> None:
        clock = FakeClock(100.0)
        daemon = Daemon(Config(), clock)
        try:
            daemon.accepting_commands = True
            forward = VelocityReference((0.4, 0.0, 0.0), 0.0)
            daemon._set_reference(forward)
            assert daemon._fresh_reference() == forward
            await clock.advance(REFERENCE_STALE_S + 0.01)
            assert daemon._fresh_reference() == VelocityReference() and daemon.stale_references == 1
            daemon._set_reference(forward)
            assert daemon._fresh_reference() == forward
            daemon.accepting_commands = False  # stopping: the reference is no longer replaced
            daemon._set_reference(VelocityReference((1.0, 0.0, 0.0), 0.0))
            assert daemon.reference == forward
        finally:
            daemon.perception.close()

    asyncio.run(scenario())


def test_an_unplugged_camera_is_reopened_and_the_map_keeps_stepping_meanwhile(tmp_path):
    """The emulator's camera stops sending (as unplugged) for 2 s: the camera task raises CameraLost after
    stale_timeout_s and is restarted with backoff, the perception loop holds (the map ages and moves),
    the health line says camera=down; frames resume and the map is fed again. (And the daemon froze
    its start-up objects: a full collection never pauses the flight for tens of milliseconds.)"""
    import asyncio

    from companiond.config_files import parse_config
    from companiond.daemon import Daemon

    config = parse_config({
        "daemon": {"runtime_dir": str(tmp_path / "run"), "status_period_s": 0.5},
        "supervisor": {"backoff_initial_s": 0.2, "backoff_max_s": 0.5},
        "fc": {"backend": "emulated"}, "px4flow": {"backend": "emulated"},
        "camera": {"backend": "emulated", "stale_timeout_s": 0.5}, "flight_log": {"enabled": False},
    })

    async def scenario() -> dict[str, object]:
        daemon = Daemon(config)
        run = asyncio.create_task(daemon.run(duration_s=9.0))
        while daemon.perception.stats.frames < 30:
            assert not run.done(), "the daemon stopped before streaming"
            await asyncio.sleep(0.05)
        assert daemon.emulator is not None
        await daemon.emulator.control({"command": "camera", "on": False})
        await asyncio.sleep(0.3)
        frames_at_unplug, holds_at_unplug = daemon.perception.stats.frames, daemon.perception.stats.holds
        await asyncio.sleep(1.7)
        seen = {"frames_while_unplugged": daemon.perception.stats.frames - frames_at_unplug,
                "holds_while_unplugged": daemon.perception.stats.holds - holds_at_unplug,
                "health_while_unplugged": daemon.health_line()}
        await daemon.emulator.control({"command": "camera", "on": True})
        await asyncio.sleep(2.0)
        seen["frames_after"] = daemon.perception.stats.frames - frames_at_unplug
        seen["restarts"] = daemon.supervisor.tasks["camera"].restarts
        # what start-up made is frozen: a full collection in flight scans only what the flight keeps
        seen["frozen"], seen["tracked"] = gc.get_freeze_count(), len(gc.get_objects())
        report = await run
        seen["exit"] = report.exit_code
        return seen

    try:
        seen = asyncio.run(scenario())
    finally:
        gc.unfreeze()  # the freeze is the process's: the rest of this test session collects as before
    assert seen["exit"] == 0
    assert seen["frozen"] > 50_000 and seen["tracked"] < seen["frozen"] / 5, seen
    assert seen["frames_while_unplugged"] <= 2 and seen["holds_while_unplugged"] >= 10, seen
    assert re.search(r"camera=(down|silent)", seen["health_while_unplugged"]), seen
    assert seen["restarts"] >= 1 and seen["frames_after"] >= 30, seen
