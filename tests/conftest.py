"""Shared fixtures: the emulated flight controller as a real process on a real pty."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest


@dataclass
class EmulatorProcess:
    process: subprocess.Popen[str]
    port: str
    ready: dict
    events: list[dict] = field(default_factory=list)

    def stop(self) -> list[dict]:
        """Terminate and return every event it printed (the last is "stopped")."""
        if self.process.poll() is None:
            self.process.terminate()
        out, _ = self.process.communicate(timeout=10)
        self.events += [json.loads(line) for line in out.splitlines() if line.strip()]
        return self.events


@pytest.fixture
def start_emulator(tmp_path: Path) -> Iterator[Callable[..., EmulatorProcess]]:
    started: list[EmulatorProcess] = []

    def start(*args: str) -> EmulatorProcess:
        port = str(tmp_path / f"fc{len(started)}")
        process = subprocess.Popen([sys.executable, "-m", "sim", "fc", "--link", port, *args],
                                   stdout=subprocess.PIPE, text=True)
        ready = json.loads(process.stdout.readline())
        assert ready["event"] == "ready" and ready["ports"]["fc"]["link"] == port
        emulator = EmulatorProcess(process, port, ready)
        started.append(emulator)
        return emulator

    yield start
    for emulator in started:
        if emulator.process.poll() is None:
            emulator.process.kill()
            emulator.process.wait()
