"""Exclusive ownership of a folder by one process: an flock(2) on a lock file, held while the process works there.

The kernel drops the lock when its holder dies, kill -9 included, so a lock file left behind never blocks anyone: a
folder is owned exactly while its owner runs. The file names its holder (pid, host, program) for the messages of
whoever is refused. Readers only look (held_by): they never create a lock file or clear anything.
"""
from __future__ import annotations

import errno
import fcntl
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path


class OwnedElsewhere(RuntimeError):
    """Another process holds the lock; `holder` says who (as its lock file names it), when known."""

    def __init__(self, message: str, holder: str = ""):
        super().__init__(message)
        self.holder = holder


@dataclass
class OwnerLock:
    """An exclusive flock on `path`, taken by acquire() and kept until release() (or the process ends)."""

    path: Path
    fd: int | None = None

    def acquire(self, what: str, wait_s: float = 1.0) -> "OwnerLock":
        """Take the lock; raises OwnedElsewhere naming `what` and the holder when another process keeps it. A
        reader's look (held_by) takes a shared lock for a moment: that is waited out, up to wait_s."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    os.close(fd)
                    raise
                if time.monotonic() >= deadline:
                    holder = _read_holder(self.path)
                    os.close(fd)
                    raise OwnedElsewhere(f"{what} is in use by {holder or 'another process'}", holder) from None
                time.sleep(0.01)
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} ({Path(sys.argv[0]).name})\n".encode())
        self.fd = fd
        return self

    def release(self):
        """Give the lock up (the file stays: removing it would race with the next owner's open)."""
        if self.fd is not None:
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    @property
    def held(self) -> bool:
        return self.fd is not None


def held_by(path: Path) -> str | None:
    """Who holds the lock on `path` now ("pid 12 on host (domed)", or "another process"); None when nobody does
    (no lock file, or its owner has gone). Only looks: the file is opened read-only and never created."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return _read_holder(path) or "another process"
        raise
    finally:
        os.close(fd)    # (closing drops the shared lock at once)
    return None


def _read_holder(path: Path) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return ""
