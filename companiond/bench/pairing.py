"""A figure and its baseline, measured alternately in the same run: the ratio survives a noisy machine."""

from __future__ import annotations

import statistics
from collections.abc import Callable


def paired_medians(ours: Callable[[], float], baseline: Callable[[], float], repeats: int) -> tuple[float, float]:
    """Medians of `repeats` alternating runs of each rate, after one warm-up run of both (caches, imports).

    Alternating rather than all of one then all of the other, so a burst of load from another
    process on the shared cores lands on both sides alike.
    """
    ours(), baseline()
    ours_rates, baseline_rates = [], []
    for _ in range(repeats):
        ours_rates.append(ours())
        baseline_rates.append(baseline())
    return statistics.median(ours_rates), statistics.median(baseline_rates)
