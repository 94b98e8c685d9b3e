"""Worker threads demoted below the event loop (companiond/threads.py): nicer, and out of SCHED_RR."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any

import pytest

from companiond.threads import MAX_NICE, demote_this_thread

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux thread priorities")


def in_a_thread(work: Callable[[], Any]) -> Any:
    """`work()` in a new thread (what it does to its own thread's priority dies with the thread)."""
    result: list[Any] = []
    worker = threading.Thread(target=lambda: result.append(work()))
    worker.start()
    worker.join()
    return result[0]


def _own_priority() -> tuple[int, int]:
    tid = threading.get_native_id()
    return os.getpriority(os.PRIO_PROCESS, tid), os.sched_getscheduler(tid)


def test_the_thread_runs_nicer_and_the_rest_of_the_process_does_not() -> None:
    def work() -> tuple[int, str, int]:
        before = _own_priority()[0]
        return before, demote_this_thread(5), _own_priority()[0]

    loop_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    before, problem, after = in_a_thread(work)
    assert problem == "" and after == min(MAX_NICE, before + 5)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == loop_nice  # the caller's own thread


def test_nothing_asked_changes_nothing() -> None:
    assert in_a_thread(lambda: (demote_this_thread(0), _own_priority()))[0] == ""


def test_a_real_time_thread_becomes_an_ordinary_one() -> None:
    def work() -> tuple[str, int]:
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_RR, os.sched_param(1))
        except PermissionError:
            return "skip", -1
        return demote_this_thread(10), _own_priority()[1]

    problem, policy = in_a_thread(work)
    if problem == "skip":
        pytest.skip("this process may not make a thread real-time (as systemd does for the daemon)")
    assert problem == "" and policy == os.SCHED_OTHER


def test_a_refusal_is_said_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    def refused(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refused)
    assert in_a_thread(lambda: demote_this_thread(10)) == "PermissionError: Operation not permitted"


def test_the_perception_worker_is_demoted_or_says_why(monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    from companiond.clock import FakeClock
    from companiond.config import Config
    from companiond.perception import PerceptionLoop

    def loop() -> PerceptionLoop:
        return PerceptionLoop(Config(), FakeClock(0.0), lambda: None, lambda: None, lambda _: None)  # type: ignore

    perception = loop()
    try:
        nice, policy = perception._executor.submit(_own_priority).result()
        loop_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert nice == min(MAX_NICE, loop_nice + Config().perception.worker_nice) and policy == os.SCHED_OTHER
    finally:
        perception.close()
    monkeypatch.setattr("companiond.perception.demote_this_thread", lambda _: "PermissionError: no")
    perception = loop()
    try:
        perception._executor.submit(int).result()
    finally:
        perception.close()
    assert "perception worker keeps the event loop's priority (PermissionError: no)" in caplog.text
