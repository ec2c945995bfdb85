"""An exclusive, crash-safe lock on a directory (dataset being generated, run being trained), naming its holder."""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from .simb_errors import SimbError

LOCK_FILE = ".simb.lock"
"""Written inside the locked directory; the kernel drops the lock when its process dies (SIGKILL included)."""

_HELD: set[str] = set()
"""Lock files this process holds: POSIX locks do not conflict within one process, so this set does."""


class DirLock:
    """`with DirLock(path, "training"):` holds an exclusive lock on path/.simb.lock, or raises SimbError naming the
    process that holds it. The directory must exist. A second DirLock on the same directory fails in this process
    as in any other.

    A POSIX record lock (fcntl.lockf), not flock: forked children (DataLoader or generator workers) do not inherit
    it, so a SIGKILLed holder frees the directory at once instead of when its orphaned workers exit."""

    def __init__(self, directory: str | os.PathLike, purpose: str) -> None:
        self.path = Path(directory) / LOCK_FILE
        self.purpose = purpose
        self._fd: int | None = None

    def acquire(self) -> "DirLock":
        key = str(self.path.resolve())
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            if key in _HELD:
                raise BlockingIOError
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # BlockingIOError, or EACCES/EAGAIN from lockf where another process holds it
            holder = _read_holder(fd)
            os.close(fd)
            raise SimbError(f"{str(self.path.parent)!r}: in use by another simb process ({holder}); wait for it to "
                            f"finish or stop it, then run again") from None
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "purpose": self.purpose,
                  "since": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        self._fd, self._key = fd, key
        _HELD.add(key)
        return self

    def release(self) -> None:
        if self._fd is not None:
            _HELD.discard(self._key)
            os.close(self._fd)  # closing drops the lock; the file stays (removing it would race a new holder)
            self._fd = None

    def __enter__(self) -> "DirLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return "holder unknown"
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid')} on {info.get('host')}, {info.get('purpose')} since {info.get('since')}"
