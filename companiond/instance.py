"""One daemon per runtime directory: a pid file held under flock for the process's lifetime.

Two daemons with the same configuration would fight over the emulator's links and the serial
ports. The lock is taken before anything is opened; the second instance exits at once with
EXIT_BUSY and the first is not disturbed. The kernel drops a flock when its holder dies, however it
dies, so a pid file left by a killed daemon never blocks the next start. Holding the lock also
means every device link found in the directory is stale (its emulator died with SIGKILL): they are
removed before the emulator is started again.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

PID_FILE = "companiond.pid"
DEVICE_LINKS = ("fc", "px4flow", "camera")
"""Names the emulated devices publish their ptys (or sockets) under, in the runtime directory."""


class InstanceBusy(Exception):
    """Another daemon holds the runtime directory (local: a second instance was started)."""


class RuntimeDirError(Exception):
    """The runtime directory cannot be created or written (configuration: daemon.runtime_dir)."""


class InstanceLock:
    """`with InstanceLock(path):` holds `path/companiond.pid` for this process."""

    def __init__(self, runtime_dir: str | os.PathLike[str]):
        self.runtime_dir = Path(runtime_dir)
        self.path = self.runtime_dir / PID_FILE
        self._fd: int | None = None
        self.removed_links: list[str] = []

    def acquire(self) -> None:
        try:
            self.runtime_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise RuntimeDirError(f"daemon.runtime_dir: cannot use {str(self.runtime_dir)!r}: "
                                  f"{exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
                raise RuntimeDirError(f"daemon.runtime_dir: cannot lock {str(self.path)!r}: {exc.strerror}") from None
            who = f"pid {holder}" if holder else "another process"
            raise InstanceBusy(f"another companiond ({who}) is running with runtime_dir "
                               f"{str(self.runtime_dir)!r}") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        self._remove_stale_links()

    def _remove_stale_links(self) -> None:
        for name in DEVICE_LINKS:
            link = self.runtime_dir / name
            if link.is_symlink():
                with contextlib.suppress(FileNotFoundError):
                    link.unlink()
                    self.removed_links.append(name)

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> InstanceLock:
        self.acquire()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
