"""systemd notifications on a real datagram socket."""

from __future__ import annotations

import os
import socket

from companiond.sdnotify import Notifier


def _receiver(path: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(1.0)
    return sock


def test_messages_arrive_as_datagrams(tmp_path):
    path = str(tmp_path / "notify")
    receiver = _receiver(path)
    notifier = Notifier(socket_path=path, watchdog_usec="", watchdog_pid="")
    notifier.ready("all good")
    notifier.watchdog()
    notifier.stopping()
    got = [receiver.recv(4096).decode() for _ in range(3)]
    assert got == ["READY=1\nSTATUS=all good", "WATCHDOG=1", "STOPPING=1\nSTATUS=stopping"]


def test_abstract_namespace_address():
    name = f"companiond-test-{os.getpid()}"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind("\0" + name)
    receiver.settimeout(1.0)
    Notifier(socket_path="@" + name).status("hello")
    assert receiver.recv(100) == b"STATUS=hello"


def test_without_systemd_nothing_is_sent_and_nothing_fails():
    notifier = Notifier(socket_path="", watchdog_usec="", watchdog_pid="")
    assert not notifier.enabled
    notifier.ready("x")
    notifier.watchdog()


def test_watchdog_interval_is_half_the_timeout_and_only_for_this_pid():
    assert Notifier(socket_path="", watchdog_usec="2000000", watchdog_pid=str(os.getpid())).watchdog_interval_s == 1.0
    assert Notifier(socket_path="", watchdog_usec="2000000", watchdog_pid="1").watchdog_interval_s is None
    assert Notifier(socket_path="", watchdog_usec="garbage", watchdog_pid="").watchdog_interval_s is None


def test_a_vanished_socket_is_counted_not_raised(tmp_path):
    notifier = Notifier(socket_path=str(tmp_path / "gone"))
    notifier.ready("x")
    notifier.watchdog()
    assert notifier.errors == 2
