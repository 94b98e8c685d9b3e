"""Shared fixtures: the emulated flight controller as a real process on a real pty."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest


@dataclass
class EmulatorProcess:
    """`companiond-sim fc` with its stdin control channel; its events are read as they come."""

    process: subprocess.Popen[str]
    port: str
    ready: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)
    _incoming: queue.Queue[dict[str, Any] | None] = field(default_factory=queue.Queue)

    def __post_init__(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.strip():
                self._incoming.put(json.loads(line))
        self._incoming.put(None)

    def _drain(self, timeout_s: float = 0.0) -> dict[str, Any] | None:
        try:
            event = self._incoming.get(timeout=timeout_s) if timeout_s > 0 else self._incoming.get_nowait()
        except queue.Empty:
            return None
        if event is not None:
            self.events.append(event)
        return event

    def command(self, **request: Any) -> None:
        """Send one control command (arm, disarm, battery, stop) on the emulator's stdin."""
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()

    def wait_for(self, name: str, timeout_s: float = 10.0) -> dict[str, Any]:
        """The first event called `name` (already received or still to come)."""
        seen = next((e for e in self.events if e["event"] == name), None)
        deadline = time.monotonic() + timeout_s
        while seen is None and time.monotonic() < deadline:
            event = self._drain(deadline - time.monotonic())
            if event is not None and event["event"] == name:
                seen = event
        if seen is None:
            raise AssertionError(f"emulator sent no {name!r} within {timeout_s} s; events: {self.events}")
        return seen

    def stop(self) -> list[dict[str, Any]]:
        """End its stdin (it stops) and return every event it printed (the last is "stopped")."""
        if self.process.poll() is None and self.process.stdin is not None:
            self.process.stdin.close()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        while self._drain(1.0) is not None:
            pass
        return self.events


@pytest.fixture
def start_emulator(tmp_path: Path) -> Iterator[Callable[..., EmulatorProcess]]:
    started: list[EmulatorProcess] = []

    def start(*args: str) -> EmulatorProcess:
        port = str(tmp_path / f"fc{len(started)}")
        process = subprocess.Popen([sys.executable, "-m", "sim", "fc", "--link", port, "--control-stdin", *args],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert process.stdout is not None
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
