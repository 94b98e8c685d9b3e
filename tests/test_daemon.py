"""The daemon as systemd runs it: a real process, a real notify socket, the emulated FC on a pty."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def write_config(tmp_path: Path, fc_section: str) -> Path:
    path = tmp_path / "companiond.toml"
    path.write_text(f"""
[daemon]
status_period_s = 0.2
shutdown_timeout_s = 1.0
runtime_dir = "{tmp_path / 'run'}"

{fc_section}
""")
    return path


def start_daemon(config: Path, notify_path: str | None = None, watchdog_usec: int | None = None, *extra: str):
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    if notify_path:
        env["NOTIFY_SOCKET"] = notify_path
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    return subprocess.Popen([sys.executable, "-m", "companiond", "run", "--config", str(config), *extra],
                            env=env, stderr=subprocess.PIPE, text=True, cwd=ROOT)


class NotifyListener:
    def __init__(self, path: str):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.messages: list[str] = []

    def wait_for(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                message = self.sock.recv(4096).decode()
            except TimeoutError:
                break
            self.messages.append(message)
            if message.startswith(prefix):
                return message
        raise AssertionError(f"no {prefix!r} within {timeout_s} s; got {self.messages}")

    def drain(self) -> list[str]:
        self.sock.settimeout(0.2)
        try:
            while True:
                self.messages.append(self.sock.recv(4096).decode())
        except TimeoutError:
            return self.messages


@pytest.mark.slow
def test_sigterm_stops_cleanly_with_the_fc_disarmed_and_notifies_in_order(tmp_path, start_emulator):
    emulator = start_emulator("--start-armed", "--command-timeout-ms", "2000")
    config = write_config(tmp_path, f'[fc]\nbackend = "serial"\nport = "{emulator.port}"\n'
                                    "[fc.params]\ncommand_timeout_ms = 2000\n")
    listener = NotifyListener(str(tmp_path / "notify"))
    daemon = start_daemon(config, listener.path, watchdog_usec=200_000)
    try:
        ready = listener.wait_for("READY=1", 30.0)
        assert "STATUS=fc=connected" in ready
        listener.wait_for("WATCHDOG=1", 2.0)
        listener.wait_for("STATUS=", 2.0)
        started = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        code = daemon.wait(timeout=5.0)
        elapsed = time.monotonic() - started
    finally:
        if daemon.poll() is None:
            daemon.kill()
    stderr = daemon.stderr.read()
    messages = listener.drain()
    assert code == 0, stderr
    assert elapsed < 2.0
    kinds = [m.split("=", 1)[0] for m in messages]
    assert kinds[0] == "READY"
    assert "STOPPING" in kinds and "WATCHDOG" in kinds
    assert all(kind != "WATCHDOG" and kind != "READY" for kind in kinds[kinds.index("STOPPING"):])
    events = emulator.stop()
    disarms = [e for e in events if e["event"] == "disarmed"]
    assert disarms and disarms[0]["reason"] == "land"  # commanded by the daemon, not the FC's timeout
    assert events[-1]["event"] == "stopped" and events[-1]["armed"] is False
    assert "flight controller disarmed" in stderr


@pytest.mark.slow
def test_emulated_backend_runs_out_of_the_box_and_stops_after_duration(tmp_path):
    config = write_config(tmp_path, '[fc]\nbackend = "emulated"\n')
    daemon = start_daemon(config, None, None, "--duration-s", "2")
    code = daemon.wait(timeout=30)
    stderr = daemon.stderr.read()
    assert code == 0, stderr
    assert "ready: fc=connected" in stderr and "exit 0: stopped: duration of 2 s elapsed" in stderr
    assert "imu=49" in stderr or "imu=50" in stderr  # a status line reported ~500 Hz


@pytest.mark.slow
def test_losing_the_fc_is_a_critical_failure_for_systemd_to_restart(tmp_path, start_emulator):
    emulator = start_emulator()
    config = write_config(tmp_path, f'[fc]\nbackend = "serial"\nport = "{emulator.port}"\n')
    listener = NotifyListener(str(tmp_path / "notify"))
    daemon = start_daemon(config, listener.path, watchdog_usec=200_000)
    try:
        listener.wait_for("READY=1", 30.0)
        emulator.process.kill()
        code = daemon.wait(timeout=5.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert code == 1
    assert "critical task failed: FcLinkLost" in daemon.stderr.read()
    assert any(m.startswith("STOPPING=1") for m in listener.drain())


def test_missing_serial_port_fails_with_the_path(tmp_path):
    config = write_config(tmp_path, f'[fc]\nbackend = "serial"\nport = "{tmp_path / "ttyUSB7"}"\n')
    daemon = start_daemon(config)
    code = daemon.wait(timeout=30)
    assert code == 1
    assert "cannot open flight-controller port" in daemon.stderr.read()


def test_silent_fc_fails_the_handshake(tmp_path):
    from sim.pty_port import PtyPort

    with PtyPort() as port:
        config = write_config(tmp_path, f'[fc]\nbackend = "serial"\nport = "{port.path}"\nhandshake_timeout_s = 0.3\n')
        daemon = start_daemon(config)
        code = daemon.wait(timeout=30)
    assert code == 1 and "no HelloAck" in daemon.stderr.read()
