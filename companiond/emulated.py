"""The emulated flight-controller backend: the daemon starts `companiond-sim fc` and connects to its pty.

The emulator is a separate process, as the real board is a separate computer: it keeps its own
500 Hz schedule and its own failsafes, and the daemon reaches it only through the serial protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
from pathlib import Path

from companiond.config import FcConfig

log = logging.getLogger(__name__)


class EmulatorError(Exception):
    """The emulator could not be started or stopped running (local)."""


class EmulatedFc:
    """`async with EmulatedFc(...) as fc:` starts the emulator; `fc.port` is the path to open."""

    def __init__(self, config: FcConfig, runtime_dir: str):
        self._config = config
        self.port = str(Path(runtime_dir) / "fc")
        self._process: asyncio.subprocess.Process | None = None

    async def __aenter__(self) -> EmulatedFc:
        emulator = self._config.emulator
        params = self._config.params
        args = [sys.executable, "-m", "sim", "fc", "--link", self.port, "--seed", str(emulator.seed),
                "--battery-v", str(emulator.battery_v), "--imu-rate-hz", str(self._config.imu_rate_hz)]
        if params.command_timeout_ms is not None:
            args += ["--command-timeout-ms", str(int(params.command_timeout_ms))]
        self._process = await asyncio.create_subprocess_exec(*args, stdout=asyncio.subprocess.PIPE)
        try:
            line = await asyncio.wait_for(self._process.stdout.readline(), emulator.start_timeout_s)
            ready = json.loads(line)
            if ready.get("event") != "ready":
                raise ValueError(line)
        except (TimeoutError, ValueError) as exc:
            await self._stop()
            raise EmulatorError(f"flight-controller emulator did not start: {exc!r}") from None
        log.info("emulated flight controller on %s -> %s", self.port, ready["pty"])
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self._stop()

    async def run(self) -> None:
        """Relay the emulator's events to the log; raises when the emulator exits (like an unplugged FC)."""
        assert self._process is not None and self._process.stdout is not None
        while line := await self._process.stdout.readline():
            log.debug("emulator: %s", line.decode(errors="replace").rstrip())
        code = await self._process.wait()
        raise EmulatorError(f"flight-controller emulator exited with code {code}")

    async def _stop(self) -> None:
        process = self._process
        if process is None or process.returncode is not None:
            return
        process.terminate()
        try:
            await asyncio.wait_for(process.wait(), 1.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
