"""The daemon as systemd runs it: a real process, a real notify socket, the emulated FC on a pty."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.daemon_runs import write_config

ROOT = Path(__file__).resolve().parent.parent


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


def test_sigterm_stops_cleanly_with_the_fc_disarmed_and_notifies_in_order(tmp_path, start_emulator):
    # Event-driven: the FC is armed (by its pilot switch) only once the daemon is READY, so nothing
    # depends on how long a cold kernel compile takes.
    emulator = start_emulator("--command-timeout-ms", "2000")
    config = write_config(tmp_path, f'[fc]\nbackend = "serial"\nport = "{emulator.port}"\n'
                                    "[fc.params]\ncommand_timeout_ms = 2000\n")
    listener = NotifyListener(str(tmp_path / "notify"))
    daemon = start_daemon(config, listener.path, watchdog_usec=200_000)
    try:
        ready = listener.wait_for("READY=1", 60.0)
        assert "STATUS=fc=connected" in ready
        emulator.command(command="arm")
        emulator.wait_for("armed")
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
    assert "failsafe" not in [e["event"] for e in events]  # the daemon's commands kept the FC's timer fed
    disarms = [e for e in events if e["event"] == "disarmed"]
    assert disarms and disarms[0]["reason"] == "land"  # commanded by the daemon, not the FC's timeout
    assert events[-1]["event"] == "stopped" and events[-1]["armed"] is False
    assert "flight controller disarmed" in stderr
    assert "stopping" in stderr and "fc=connected" not in stderr.split("stopping", 1)[1]  # no status line after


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
        listener.wait_for("READY=1", 60.0)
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


# ---------------------------------------------------------------- signals, instances, boundaries


class DaemonProcess:
    """A daemon in its own session (so a group signal reaches it and its children, not pytest)."""

    def __init__(self, config: Path, *extra: str, env: dict[str, str] | None = None):
        environment = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
        environment.update(env or {})
        self.process = subprocess.Popen([sys.executable, "-m", "companiond", "run", "--config", str(config), *extra],
                                        env=environment, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                        start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.lines.append(line)

    def wait_for_line(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines):
                return
            if self.process.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"no line with {text!r} within {timeout_s} s:\n{self.stderr}")

    def wait(self, timeout_s: float) -> int:
        try:
            code = self.process.wait(timeout=timeout_s)
        finally:
            if self.process.poll() is None:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
        self._reader.join(timeout=2.0)
        return code

    @property
    def stderr(self) -> str:
        return "".join(self.lines)


def emulated_config(tmp_path: Path) -> Path:
    return write_config(tmp_path, '[fc]\nbackend = "emulated"\n[px4flow]\nbackend = "emulated"\n')


def test_ctrl_c_to_the_process_group_is_a_staged_stop_with_exit_0(tmp_path):
    daemon = DaemonProcess(emulated_config(tmp_path))
    daemon.wait_for_line("ready: fc=connected", 60.0)
    os.killpg(daemon.process.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    code = daemon.wait(5.0)
    assert code == 0, daemon.stderr
    assert "stopping (SIGINT)" in daemon.stderr and "flight controller disarmed" in daemon.stderr
    assert "could not command the safe state" not in daemon.stderr
    assert not (tmp_path / "run" / "fc").exists()  # the emulator stopped after the safe state, cleanly


def test_a_stop_during_a_cold_compile_ends_the_start_up_at_once(tmp_path):
    daemon = DaemonProcess(emulated_config(tmp_path), env={"NUMBA_CACHE_DIR": str(tmp_path / "cold-cache")})
    daemon.wait_for_line("starting (pid", 30.0)
    time.sleep(0.5)  # compiling now: cold, that takes far longer than the test waits
    started = time.monotonic()
    daemon.process.send_signal(signal.SIGTERM)
    code = daemon.wait(5.0)
    assert code == 0, daemon.stderr
    assert time.monotonic() - started < 3.0
    assert "stopped during start-up: SIGTERM" in daemon.stderr
    assert "ready:" not in daemon.stderr and not (tmp_path / "run" / "fc").exists()  # nothing was opened


def test_a_second_instance_with_the_same_runtime_dir_exits_at_once_and_the_first_runs_on(tmp_path):
    config = emulated_config(tmp_path)
    first = DaemonProcess(config, "--duration-s", "4")
    first.wait_for_line("ready: fc=connected", 60.0)
    second = DaemonProcess(config)
    assert second.wait(30.0) == 75, second.stderr
    assert "another companiond (pid" in second.stderr and "is running with runtime_dir" in second.stderr
    assert first.wait(30.0) == 0, first.stderr
    status_lines = [line for line in first.lines if " fc=connected imu=" in line]
    assert status_lines and all(" lost=0 " in line for line in status_lines), first.stderr


def test_a_second_daemon_on_the_same_serial_port_exits_at_once_and_the_first_is_not_disturbed(tmp_path, start_emulator):
    emulator = start_emulator()
    fc = f'[fc]\nbackend = "serial"\nport = "{emulator.port}"\n[px4flow]\nbackend = "disabled"\n'
    (tmp_path / "a.toml").write_text(f'[daemon]\nruntime_dir = "{tmp_path / "a"}"\nstatus_period_s = 0.2\n{fc}')
    (tmp_path / "b.toml").write_text(f'[daemon]\nruntime_dir = "{tmp_path / "b"}"\n{fc}')
    first = DaemonProcess(tmp_path / "a.toml", "--duration-s", "4")
    first.wait_for_line("ready: fc=connected", 60.0)
    second = DaemonProcess(tmp_path / "b.toml")
    assert second.wait(30.0) == 75, second.stderr
    assert "is in use by another process" in second.stderr
    assert first.wait(30.0) == 0, first.stderr
    status_lines = [line for line in first.lines if " fc=connected imu=" in line]
    assert status_lines and all(" lost=0 crc=0 " in line for line in status_lines), first.stderr


def test_stale_device_links_left_by_a_killed_emulator_are_removed_at_start(tmp_path):
    runtime = tmp_path / "run"
    runtime.mkdir()
    (runtime / "fc").symlink_to("/dev/pts/9999")
    (runtime / "px4flow").symlink_to("/dev/pts/9998")
    daemon = DaemonProcess(emulated_config(tmp_path), "--duration-s", "0.5")
    assert daemon.wait(60.0) == 0, daemon.stderr
    assert "removed stale device links" in daemon.stderr and "fc, px4flow" in daemon.stderr


def test_an_unusable_runtime_dir_is_a_configuration_error_naming_the_key(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    config = tmp_path / "c.toml"
    config.write_text(f'[daemon]\nruntime_dir = "{blocker}"\n[fc]\nbackend = "emulated"\n')
    daemon = DaemonProcess(config)
    assert daemon.wait(30.0) == 78
    assert "config error: daemon.runtime_dir" in daemon.stderr and "Traceback" not in daemon.stderr


def test_running_the_daemon_never_loads_simulator_code(tmp_path):
    config = emulated_config(tmp_path)
    probe = ("import json, sys\n"
             "from companiond.cli import main\n"
             f"code = main(['run', '--config', {str(config)!r}, '--duration-s', '0.5'])\n"
             "sim = sorted(m for m in sys.modules if m == 'sim' or m.startswith('sim.'))\n"
             "print(json.dumps({'code': code, 'sim': sim}))\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=90)
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome == {"code": 0, "sim": []}, result.stderr


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def test_when_the_daemon_is_killed_its_emulator_stops_and_removes_its_links(tmp_path):
    daemon = DaemonProcess(emulated_config(tmp_path))
    daemon.wait_for_line("ready: fc=connected", 60.0)
    link = tmp_path / "run" / "fc"
    assert link.is_symlink() and _processes_mentioning(str(link))
    os.kill(daemon.process.pid, signal.SIGKILL)  # no staged stop: the emulator learns it from its stdin
    daemon.wait(5.0)
    deadline = time.monotonic() + 5.0
    while (link.is_symlink() or _processes_mentioning(str(link))) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not link.is_symlink() and not _processes_mentioning(str(link))
