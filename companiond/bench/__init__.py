"""`companiond bench`: speed figures measured against baselines in the same run.

Each group is a module with `run() -> dict[str, float]`; the keys are stable (later issues add
theirs) and ratios compare against a baseline measured in the same process moments apart, so a
noisy shared machine shifts both sides alike. Medians of repeated runs, never single timings.
Groups that need simulated scenes (rendered depth, simulated flights) live in sim/bench and are
imported by name here only when asked for: the on-board daemon never loads the simulator.
"""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Sequence

GROUPS: dict[str, str] = {
    "fc": "companiond.bench.fc",
    "estimator": "sim.bench.estimator",
    "occupancy": "sim.bench.occupancy",
    "px4flow": "companiond.bench.px4flow",
    "perception": "sim.bench.perception",
    "daemon": "sim.bench.daemon",
}


def main(only: Sequence[str] | None = None, as_json: bool = False) -> int:
    names = list(only) if only else list(GROUPS)
    unknown = [name for name in names if name not in GROUPS]
    if unknown:
        print(f"companiond bench: unknown group(s) {', '.join(unknown)}; known: {', '.join(GROUPS)}", file=sys.stderr)
        return 2
    results: dict[str, float] = {}
    targets: dict[str, tuple[str, float]] = {}
    notes: list[str] = []
    for name in names:
        module = importlib.import_module(GROUPS[name])
        figures = module.run()
        results.update(figures)
        targets.update(getattr(module, "TARGETS", {}))
        if hasattr(module, "table_ii"):
            notes.append(module.table_ii(figures))
    if as_json:
        print(json.dumps(results, sort_keys=True))
        return 0
    width = max(len(key) for key in results)
    for key, value in results.items():
        line = f"{key:<{width}}  {_format(value):>14}"
        if key in targets:
            op, bound = targets[key]
            met = value >= bound if op == ">=" else value <= bound
            line += f"   target {op} {_format(bound)}: {'met' if met else 'MISSED'}"
        print(line)
    for note in notes:
        print()
        print(note)
    return 0


def _format(value: float) -> str:
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"
