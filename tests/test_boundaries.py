"""Who may import whom: the on-board product never imports the simulator (DESIGN.md, safety principles).

`companiond run` is also checked at run time (tests/test_daemon.py: no `sim` module in sys.modules
after a run). This static check covers every module, including those a run does not happen to load.
The bench groups that need simulated scenes live in sim/bench and the demo in sim/demo.py;
`companiond bench` loads those groups by name, only for that subcommand.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PRODUCT = ("companiond", "drivers", "filters", "occupancy")


def imported_top_levels(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def product_modules() -> list[Path]:
    return sorted(p for package in PRODUCT for p in (ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("path", product_modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_product_code_never_imports_the_simulator(path):
    assert "sim" not in imported_top_levels(path), f"{path.relative_to(ROOT)} imports the simulator"


def test_the_pure_cores_import_no_asyncio_and_no_device_libraries():
    """filters/ and occupancy/ run the same on the vehicle, in replay and in benchmarks: no I/O."""
    forbidden = {"asyncio", "serial", "serial_asyncio", "zenoh", "socket", "companiond", "drivers"}
    offenders = {}
    for package in ("filters", "occupancy"):
        for path in (ROOT / package).rglob("*.py"):
            bad = imported_top_levels(path) & forbidden
            if bad:
                offenders[path.relative_to(ROOT).as_posix()] = sorted(bad)
    assert offenders == {}
