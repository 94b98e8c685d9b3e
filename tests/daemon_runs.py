"""The daemon as a subprocess for the tests: a configuration file in tmp_path, and a run of it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def write_config(tmp_path: Path, sections: str, status_period_s: float = 0.2) -> Path:
    """companiond.toml in tmp_path: [daemon] with its runtime directory there, then `sections`."""
    path = tmp_path / "companiond.toml"
    path.write_text(f"""
[daemon]
status_period_s = {status_period_s}
shutdown_timeout_s = 1.0
runtime_dir = "{tmp_path / 'run'}"

{sections}
""")
    return path


def run_daemon(config: Path, seconds: float) -> str:
    """`companiond run` for `seconds` after READY; its stderr (exit 0 asserted)."""
    done = subprocess.run([sys.executable, "-m", "companiond", "run", "--config", str(config), "--duration-s",
                           str(seconds)], cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr
    return done.stderr
