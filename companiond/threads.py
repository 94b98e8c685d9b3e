"""Worker threads that give way to the event loop, where the 500 Hz IMU path runs.

On a two-core board the event loop, the perception worker (2-4 ms of numba a frame, GIL released)
and the flight log's writer compete for the cores. The kernel's scheduler does not know that the
loop's next IMU frame matters more: a worker demoted to run nicer than the loop lets the loop's
wake-up preempt it. Measured in `companiond bench --only perception` here: the IMU lateness added
by depth processing went from 0.4-1.3 ms (p99) to 0.05-0.25 ms with the worker at nice +10, the
frame-to-reference latency unchanged.

Linux keeps a nice value and a scheduling policy per thread (the TID works where the calls take a
PID). Under systemd the unit runs every thread SCHED_RR (nice does not apply to real-time threads),
so a demoted thread also becomes an ordinary SCHED_OTHER one; the unit allows these two calls
(systemd/companiond.service).
"""

from __future__ import annotations

import os
import threading

MAX_NICE = 19


def demote_this_thread(nice_increment: int) -> str:
    """Run the calling thread below the event loop: `nice_increment` nicer than it is (at most 19) and,
    if it runs real-time (SCHED_RR/FIFO, as under the unit), as an ordinary thread. Raising one's own
    nice value and leaving a real-time policy need no privilege.

    Returns "" when done (or nothing was asked), else why not: the thread then keeps the daemon's
    priority, which works, only with the IMU later when the cores are busy.
    """
    if nice_increment <= 0:
        return ""
    if not hasattr(os, "sched_setscheduler"):
        return "thread priorities are not supported on this system"
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(MAX_NICE, os.getpriority(os.PRIO_PROCESS, tid) + nice_increment))
        if os.sched_getscheduler(tid) in (os.SCHED_RR, os.SCHED_FIFO):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        return f"{type(exc).__name__}: {exc.strerror or exc}"
    return ""


__all__ = ["MAX_NICE", "demote_this_thread"]
