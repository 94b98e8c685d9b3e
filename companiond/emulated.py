"""The emulated backends: the daemon starts `companiond-sim devices` and connects to its ptys (and
the camera's unix socket).

One emulator process serves every device whose backend is "emulated", sharing one motion source,
as the real devices share one vehicle. It is a separate process, as the flight controller is a
separate computer: it keeps its own schedules and failsafes, and the daemon reaches it only
through the wire protocols. It runs in its own session, so a Ctrl-C in the terminal (SIGINT to the
whole foreground process group) reaches only the daemon, which lands the vehicle first and then
stops the devices. Its stdin is a pipe from the daemon: when the daemon dies, however it dies, the
pipe closes and the emulator stops and removes its links.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
from pathlib import Path

from companiond.config import Config

log = logging.getLogger(__name__)


class EmulatorError(Exception):
    """The emulator could not be started or stopped running (local)."""


class EmulatedDevices:
    """`async with EmulatedDevices(config) as devices:`; `devices.ports["fc"]` is the path to open."""

    def __init__(self, config: Config):
        self._config = config
        runtime = Path(config.daemon.runtime_dir)
        self.ports: dict[str, str] = {}
        if config.fc.backend == "emulated":
            self.ports["fc"] = str(runtime / "fc")
        if config.px4flow.backend == "emulated":
            self.ports["px4flow"] = str(runtime / "px4flow")
        if config.camera.backend == "emulated":
            self.ports["camera"] = str(runtime / "camera")
        self._process: asyncio.subprocess.Process | None = None
        self.t0_monotonic_s: float | None = None
        """When the emulator's time line (and a scripted motion) started, on time.monotonic()."""

    @property
    def needed(self) -> bool:
        return bool(self.ports)

    def _arguments(self) -> list[str]:
        config = self._config
        emulator = config.emulator
        args = [sys.executable, "-m", "sim", "devices", "--seed", str(emulator.seed), "--motion", emulator.motion,
                "--battery-v", str(emulator.battery_v), "--imu-rate-hz", str(config.fc.imu_rate_hz),
                "--px4flow-rate-hz", str(config.px4flow.expected_rate_hz),
                "--px4flow-messages", emulator.px4flow_messages, "--control-stdin"]
        if "fc" in self.ports:
            args += ["--fc-link", self.ports["fc"]]
            if config.fc.params.command_timeout_ms is not None:
                args += ["--command-timeout-ms", str(int(config.fc.params.command_timeout_ms))]
        if "px4flow" in self.ports:
            args += ["--px4flow-link", self.ports["px4flow"]]
        if "camera" in self.ports:
            camera = config.camera
            args += ["--camera-link", self.ports["camera"], "--camera-width", str(camera.width),
                     "--camera-rate-hz", str(camera.fps)]
            if not camera.colour:
                args.append("--no-camera-colour")
            if emulator.scene:
                args += ["--scene", emulator.scene]
        return args

    async def __aenter__(self) -> EmulatedDevices:
        if not self.needed:
            return self
        self._process = await asyncio.create_subprocess_exec(
            *self._arguments(), stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, start_new_session=True)
        assert self._process.stdout is not None
        try:
            line = await asyncio.wait_for(self._process.stdout.readline(), self._config.emulator.start_timeout_s)
            ready = json.loads(line) if line else {}
            if not isinstance(ready, dict) or ready.get("event") != "ready":
                code = await asyncio.wait_for(self._process.wait(), 1.0) if not line else None
                raise ValueError(f"exited with code {code}" if code is not None else line)
        except (TimeoutError, ValueError) as exc:
            await self._stop()
            raise EmulatorError(f"device emulator did not start: {exc}") from None
        except BaseException:  # cancelled during start-up: nothing opened stays open
            await self._stop()
            raise
        self.t0_monotonic_s = ready.get("t0_monotonic_s")
        for name, port in ready["ports"].items():
            log.info("emulated %s on %s -> %s (motion: %s)", name, port["link"], port.get("pty", "unix socket"),
                     ready["motion"])
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self._stop()

    async def control(self, command: dict[str, object]) -> None:
        """Send one fault-injection or RC command to the emulator (sim/cli.py: arm, disarm, battery,
        camera, stop); its answer comes back as an event on the emulator's stdout (the debug log)."""
        if self._process is None or self._process.stdin is None:
            raise EmulatorError("no emulator is running")
        self._process.stdin.write((json.dumps(command) + "\n").encode())
        await self._process.stdin.drain()

    async def run(self) -> None:
        """Relay the emulator's events to the log; raises when the emulator exits (like unplugged devices)."""
        assert self._process is not None and self._process.stdout is not None
        while line := await self._process.stdout.readline():
            log.debug("emulator: %s", line.decode(errors="replace").rstrip())
        code = await self._process.wait()
        raise EmulatorError(f"device emulator exited with code {code}")

    async def _stop(self) -> None:
        """Close its stdin (it stops and removes its links), then terminate, then kill."""
        process = self._process
        if process is None or process.returncode is not None:
            return
        if process.stdin is not None:
            process.stdin.close()
        try:
            await asyncio.wait_for(process.wait(), 1.0)
            return
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.terminate()
        try:
            await asyncio.wait_for(process.wait(), 1.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
