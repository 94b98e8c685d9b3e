"""Numba kernels compiled before the daemon reports READY.

Each entry names a module with a `warm_up()` function that calls its kernels once on small inputs
(from numba's on-disk cache this takes milliseconds; cold, a few seconds in all).
"""

from __future__ import annotations

import importlib
import logging
import time

log = logging.getLogger(__name__)

KERNEL_MODULES: tuple[str, ...] = ("filters.estimator", "occupancy.map", "occupancy.avoidance")


def warm_up_kernels(modules: tuple[str, ...] = KERNEL_MODULES) -> float:
    """Compile (or load from cache) every registered kernel; returns the seconds it took."""
    started = time.perf_counter()
    for name in modules:
        importlib.import_module(name).warm_up()
    elapsed = time.perf_counter() - started
    log.info("%d kernel module(s) ready in %.3f s", len(modules), elapsed)
    return elapsed
