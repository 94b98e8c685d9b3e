"""systemd's notify protocol without a dependency: one datagram per message to $NOTIFY_SOCKET."""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY/WATCHDOG/STOPPING/STATUS; does nothing when not started by systemd."""

    def __init__(self, socket_path: str | None = None, watchdog_usec: str | None = None,
                 watchdog_pid: str | None = None):
        self._address = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET")
        if self._address and self._address.startswith("@"):
            self._address = "\0" + self._address[1:]  # abstract namespace
        self._socket: socket.socket | None = None
        if self._address:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.watchdog_interval_s = self._watchdog_interval(
            watchdog_usec if watchdog_usec is not None else os.environ.get("WATCHDOG_USEC"),
            watchdog_pid if watchdog_pid is not None else os.environ.get("WATCHDOG_PID"),
        )
        self.errors = 0

    @staticmethod
    def _watchdog_interval(usec: str | None, pid: str | None) -> float | None:
        """Half of systemd's watchdog timeout, or None when no watchdog is set for this process."""
        if not usec:
            return None
        if pid and pid.isdigit() and int(pid) != os.getpid():
            return None
        try:
            value = int(usec)
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
            return None
        return value / 2e6 if value > 0 else None

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def send(self, *lines: str) -> None:
        if self._socket is None or self._address is None:
            return
        try:
            self._socket.sendto("\n".join(lines).encode(), self._address)
        except OSError as exc:
            self.errors += 1  # systemd went away or the socket is full: never fatal
            if self.errors == 1:
                log.warning("systemd notification failed: %s", exc)

    def ready(self, status: str) -> None:
        self.send("READY=1", f"STATUS={status}")

    def watchdog(self) -> None:
        self.send("WATCHDOG=1")

    def stopping(self, status: str = "stopping") -> None:
        self.send("STOPPING=1", f"STATUS={status}")

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
