"""The whole daemon on emulated devices: the perception loop's latency and the flight log's share of
the daemon's CPU, measured inside the unmodified daemon.

One run of `Daemon.run` in this process (uvloop when installed, as `companiond run`), for FLIGHT_S
after READY: the emulated FC flying the teleoperated profile, the emulated PX4Flow, and the emulated
camera rendering the 1.2 m door scene at 30 Hz QVGA (a child process, as always: its CPU is not the
daemon's), the operator's command 0.3 m/s ahead, the flight log at its defaults (every depth frame,
zstd level 1) in a temporary directory.

- `daemon_depth_to_reference_ms_p50/_p99`: the perception loop's own receipt-to-reference latencies.
- `daemon_perception_hz`: depth steps per second.
- `log_cpu_share`: the recorder's CPU (the callers' building and enqueueing, timed on their threads,
  plus the writer thread's CPU) over the daemon process's CPU in the same span (target <= 0.10).
- `log_cpu_share_callers`, `log_cpu_share_writer`: its two parts (informational).
- `daemon_cpu_share_of_core`: the daemon process's CPU over the span, in cores (informational).
- `log_mb_per_hour`: the file's growth at these rates.
- `daemon_full_collection_ms`: one full garbage collection in flight (it holds the GIL): the daemon
  freezes what start-up made, so this is what the flight keeps, not the 30-40 ms of all objects.
- `daemon_imu_arrival_ms_p99`: IMU samples' receipt on the daemon's clock minus their due time on the
  emulator's timeline (CLOCK_MONOTONIC is shared): the emulator's own lateness, the pty, and the
  daemon's loop, together. Informational: on this 2-core machine the emulator competes for the CPU.
"""

from __future__ import annotations

import asyncio
import gc
import tempfile
import time
from pathlib import Path

import numpy as np

from companiond.config_files import parse_config
from companiond.daemon import Daemon
from drivers.fc.messages import ImuSample

TARGETS = {"log_cpu_share": ("<=", 0.10), "daemon_depth_to_reference_ms_p99": ("<=", 5.0)}
FLIGHT_S = 12.0
SCENE = Path(__file__).resolve().parents[2] / "scenarios" / "door_1_2_0deg.toml"


def _config(directory: str):
    return parse_config({
        "daemon": {"runtime_dir": f"{directory}/run", "log_level": "warning"},
        "fc": {"backend": "emulated"}, "px4flow": {"backend": "emulated"}, "camera": {"backend": "emulated"},
        "emulator": {"motion": "teleoperated", "scene": str(SCENE)},
        "perception": {"command_velocity_mps": [0.3, 0.0, 0.0]},
        "flight_log": {"directory": f"{directory}/logs"},
    }, "<bench>")


async def _fly(daemon: Daemon) -> dict[str, float]:
    arrivals: list[float] = []
    measured: dict[str, float] = {}

    async def observe() -> None:
        while daemon.link is None or not daemon.accepting_commands:
            await asyncio.sleep(0.05)
        t0 = daemon.emulator.t0_monotonic_s if daemon.emulator is not None else None

        def on_imu(sample: ImuSample) -> None:
            if t0 is not None:
                arrivals.append((sample.t_rx_s - (t0 + sample.t_fc_us * 1e-6)) * 1e3)

        daemon.link.add_imu_listener(on_imu)
        await asyncio.sleep(2.0)  # the map fills, the first plans
        recorder = daemon.recorder
        assert recorder is not None
        cpu0, caller0, writer0 = time.process_time(), recorder.caller_cpu_s, recorder.writer.stats().worker_cpu_s
        bytes0, frames0, arrivals[:] = recorder.writer.stats().bytes_written, daemon.perception.stats.frames, []
        started = time.monotonic()
        await asyncio.sleep(FLIGHT_S - 2.5)
        span = time.monotonic() - started
        stats = recorder.writer.stats()
        frames = daemon.perception.stats.frames - frames0
        latency = daemon.perception.latency_ms()[-frames:]
        process_cpu_s = time.process_time() - cpu0
        measured.update({
            "daemon_depth_to_reference_ms_p50": float(np.percentile(latency, 50)),
            "daemon_depth_to_reference_ms_p99": float(np.percentile(latency, 99)),
            "daemon_perception_hz": frames / span,
            "log_cpu_share": ((recorder.caller_cpu_s - caller0) + (stats.worker_cpu_s - writer0)) / process_cpu_s,
            "log_cpu_share_callers": (recorder.caller_cpu_s - caller0) / process_cpu_s,
            "log_cpu_share_writer": (stats.worker_cpu_s - writer0) / process_cpu_s,
            "daemon_cpu_share_of_core": process_cpu_s / span,
            "log_mb_per_hour": (stats.bytes_written - bytes0) / span * 3600 / 1e6,
            "daemon_imu_arrival_ms_p99": float(np.percentile(arrivals, 99)),
        })
        collection_started = time.perf_counter()
        gc.collect()  # what a full collection would pause the flight for (start-up's objects are frozen)
        measured["daemon_full_collection_ms"] = (time.perf_counter() - collection_started) * 1e3

    watcher = asyncio.create_task(observe())
    report = await daemon.run(duration_s=FLIGHT_S)
    await watcher
    if report.exit_code != 0:
        raise RuntimeError(f"the daemon failed: {report.reason}")
    return measured


def run() -> dict[str, float]:
    from companiond.cli import _new_event_loop

    with tempfile.TemporaryDirectory(prefix="companiond-bench-daemon-") as directory:
        daemon = Daemon(_config(directory))
        loop = _new_event_loop()
        try:
            return loop.run_until_complete(_fly(daemon))
        finally:
            loop.close()
