"""The shipped unit file: verified by systemd itself where it is installed, and its safety settings."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "companiond.service"


def test_unit_has_the_settings_the_daemon_relies_on():
    text = UNIT.read_text()
    for line in ("Type=notify", "Restart=on-failure", "RestartPreventExitStatus=78", "WatchdogSec=",
                 "SupplementaryGroups=dialout video", "DeviceAllow=char-ttyUSB rw", "DeviceAllow=char-ttyACM rw",
                 "CPUSchedulingPolicy=", "User=companiond"):
        assert re.search(rf"^{re.escape(line)}", text, re.MULTILINE), line
    assert not re.search(r"^PrivateDevices=yes", text, re.MULTILINE)  # it would hide the serial ports


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    executable = tmp_path / "companiond"
    executable.write_text("#!/bin/sh\nexit 0\n")
    executable.chmod(0o755)
    unit = tmp_path / "companiond.service"
    unit.write_text(UNIT.read_text().replace("/opt/companiond/.venv/bin/companiond", str(executable)))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "companiond.service" not in output, output  # any complaint about our unit names it
