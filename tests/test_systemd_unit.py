"""The shipped unit file: verified by systemd itself where it is installed, and its safety settings.

Beyond `systemd-analyze verify`, two checks keep the hardening honest: systemd's own exposure score
stays at or below 3.0 (so a removed setting shows up as a failing test, not as a silently weaker
vehicle), and the unit's SystemCallFilter= lines, loaded as a real seccomp filter, still let a Python
process compile and run the numba kernels, start a child process, lock files and use a tty (so a
tightened filter that would stop the daemon at boot shows up here, not on the vehicle).
"""

from __future__ import annotations

import ctypes.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "companiond.service"
ROOT = UNIT.parent.parent
MAX_EXPOSURE = 3.0
"""`systemd-analyze security` score the unit must not exceed (0 = locked down, 10 = exposed)."""

needs_systemd_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                           reason="systemd-analyze not installed")


def unit_with_executable(tmp_path: Path) -> Path:
    """A copy of the unit whose ExecStart= names an existing executable (verify checks that it exists)."""
    executable = tmp_path / "companiond"
    executable.write_text("#!/bin/sh\nexit 0\n")
    executable.chmod(0o755)
    unit = tmp_path / "companiond.service"
    unit.write_text(UNIT.read_text().replace("/opt/companiond/.venv/bin/companiond", str(executable)))
    return unit


def unit_settings(name: str) -> list[str]:
    """Every value of `name=` in the unit, in order (systemd merges repeated list settings in order)."""
    return re.findall(rf"^{re.escape(name)}=(.*)$", UNIT.read_text(), re.MULTILINE)


def test_unit_has_the_settings_the_daemon_relies_on() -> None:
    text = UNIT.read_text()
    for line in ("Type=notify", "Restart=on-failure", "RestartPreventExitStatus=78", "WatchdogSec=",
                 "SupplementaryGroups=dialout video", "DeviceAllow=char-ttyUSB rw", "DeviceAllow=char-ttyACM rw",
                 "DeviceAllow=char-usb_device rw", "CPUSchedulingPolicy=", "User=companiond"):
        assert re.search(rf"^{re.escape(line)}", text, re.MULTILINE), line
    assert not re.search(r"^PrivateDevices=yes", text, re.MULTILINE)  # it would hide the serial ports


def test_hardening_leaves_what_the_daemon_needs() -> None:
    """The settings that would break the daemon are absent, with the reason next to them in the unit."""
    text = UNIT.read_text()
    # numba's JIT maps pages writable, then executable: W^X enforcement would stop every kernel.
    assert not re.search(r"^MemoryDenyWriteExecute=(yes|true|1)", text, re.MULTILINE)
    assert re.search(r"^#.*MemoryDenyWriteExecute=.*NOT set", text, re.MULTILINE)
    # /proc/cpuinfo tells numba/LLVM which instructions the board has.
    assert not re.search(r"^ProcSubset=pid", text, re.MULTILINE)
    assert unit_settings("CapabilityBoundingSet") == [""]
    assert unit_settings("SystemCallFilter")[0] == "@system-service"
    assert unit_settings("SystemCallErrorNumber") == ["EPERM"]  # refuse, don't kill the flight software
    assert set(unit_settings("RestrictAddressFamilies")[0].split()) >= {"AF_UNIX", "AF_INET", "AF_INET6",
                                                                       "AF_NETLINK"}


@needs_systemd_analyze
def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    unit = unit_with_executable(tmp_path)
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "companiond.service" not in output, output  # any complaint about our unit names it


@needs_systemd_analyze
def test_systemd_analyze_security_rates_the_unit_at_most_3(tmp_path: Path) -> None:
    unit = unit_with_executable(tmp_path)
    result = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
                            capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    score = re.search(r"Overall exposure level for companiond\.service: (\d+(?:\.\d+)?)", output)
    if score is None and re.search(r"unrecognized option|unknown option|invalid option", output, re.IGNORECASE):
        pytest.skip("systemd-analyze security does not support --offline (systemd < 250)")
    assert score is not None, output
    assert float(score.group(1)) <= MAX_EXPOSURE, output


# --- the unit's system call filter on a real process ------------------------------------------------

def syscall_groups() -> dict[str, list[str]]:
    """systemd's named groups (`@system-service`, ...) as this systemd defines them, members unexpanded."""
    listing = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True, text=True, timeout=60,
                             check=True).stdout
    groups: dict[str, list[str]] = {}
    current: str | None = None
    for line in listing.splitlines():
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        if not line[0].isspace() and entry.startswith("@"):
            current = entry
            groups[current] = []
        elif current is not None:
            groups[current].append(entry)
    return groups


def expand(entries: list[str], groups: dict[str, list[str]]) -> set[str]:
    """System call names of a list of names and @groups, groups expanded recursively."""
    names: set[str] = set()
    pending, seen = list(entries), set()
    while pending:
        entry = pending.pop()
        if entry.startswith("@"):
            if entry not in seen:
                seen.add(entry)
                pending += groups[entry]
        else:
            names.add(entry)
    return names


def unit_allow_list() -> set[str]:
    """What systemd loads for the unit's SystemCallFilter= lines: the first line starts an allow-list
    (which always includes @default), `~` lines remove from it, plain lines add to it."""
    groups = syscall_groups()
    lines = unit_settings("SystemCallFilter")
    assert lines and not lines[0].startswith("~"), "the unit is expected to use an allow-list"
    allowed = expand(["@default"], groups)
    for line in lines:
        deny = line.startswith("~")
        names = expand(line.removeprefix("~").split(), groups)
        allowed = allowed - names if deny else allowed | names
    return allowed


# Runs in a fresh interpreter: loads the filter through libseccomp (as systemd does, as the very last
# step before exec), then execs the workload with the filter in force.
LOADER = r"""
import ctypes, os, sys
names, errno, library = sys.argv[1].split(), int(sys.argv[2]), sys.argv[3]
lib = ctypes.CDLL(library, use_errno=True)
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint, ctypes.c_void_p]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
ctx = lib.seccomp_init(0x00050000 | errno)  # SCMP_ACT_ERRNO(errno)
for name in names:
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0 and lib.seccomp_rule_add_array(ctx, 0x7FFF0000, nr, 0, None) != 0:  # SCMP_ACT_ALLOW
        sys.exit(f"cannot allow {name}")
if lib.seccomp_load(ctx) != 0:
    sys.exit(77)
os.execv(sys.executable, [sys.executable, "-c", sys.argv[4]])
"""

WORKLOAD = r"""
import errno, fcntl, os, pty, subprocess, sys, tempfile, termios, tty
try:
    os.sched_setaffinity(0, os.sched_getaffinity(0))
except PermissionError:
    pass
else:
    sys.exit("the filter is not in force: sched_setaffinity (@resources) was allowed")
import threading
from companiond.kernels import warm_up_kernels
from companiond.threads import demote_this_thread
warm_up_kernels()
demoted = []
worker = threading.Thread(target=lambda: demoted.append(demote_this_thread(10)))
worker.start()
worker.join()
assert demoted == [""], demoted  # the perception worker's demotion is allowed by the filter
assert subprocess.run([sys.executable, "-c", "print('child')"], capture_output=True, text=True,
                      check=True).stdout == "child\n"
with tempfile.TemporaryFile() as f:
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
controller, terminal = pty.openpty()
tty.setraw(terminal)
termios.tcgetattr(terminal)
fcntl.flock(terminal, fcntl.LOCK_EX | fcntl.LOCK_NB)
os.write(controller, b"x")
assert os.read(terminal, 1) == b"x"
print("workload ok")
"""


@needs_systemd_analyze
@pytest.mark.slow
def test_kernels_child_process_flock_and_tty_work_under_the_units_syscall_filter() -> None:
    library = ctypes.util.find_library("seccomp")
    if library is None:
        pytest.skip("libseccomp not installed")
    errno_name = unit_settings("SystemCallErrorNumber")[0]
    errno_value = {"EPERM": 1, "EACCES": 13, "ENOSYS": 38}[errno_name]
    result = subprocess.run([sys.executable, "-c", LOADER, " ".join(sorted(unit_allow_list())), str(errno_value),
                             library, WORKLOAD], capture_output=True, text=True, timeout=300, cwd=ROOT)
    if result.returncode == 77:
        pytest.skip("this machine does not allow loading a seccomp filter")
    assert result.returncode == 0 and "workload ok" in result.stdout, result.stdout + result.stderr
