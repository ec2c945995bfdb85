"""An exclusive, crash-safe lock on a directory (dataset being generated, run being trained), naming its holder."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from kernels.simb_errors import SimbError

LOCK_FILE = ".simb.lock"
"""Written inside the locked directory; the kernel drops the lock when its process dies (SIGKILL included)."""

_HELD: set[str] = set()
"""Lock files this process holds: POSIX locks do not conflict within one process, so this set does."""

_SHARED: dict[str, list] = {}
"""Lock files this process holds shared (SharedDirLock): key -> [fd, holders, threading.Lock for the section]. One fd
per file and process: closing any descriptor of a file drops every POSIX lock this process holds on it."""

_SHARED_GUARD = threading.Lock()

_FDS: dict[str, int] = {}
"""The descriptor of each lock file this process holds exclusively (DirLock), to read its holder line from."""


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
        if key in _HELD or key in _SHARED:
            # Checked before opening the file: closing a second descriptor of it would drop the lock held here.
            raise SimbError(f"{str(self.path.parent)!r}: in use by another simb process ({_holder_here(key)}); wait for "
                            f"it to finish or stop it, then run again")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # BlockingIOError, or EACCES/EAGAIN from lockf where another process holds it
            holder = _read_holder(fd)
            os.close(fd)
            raise SimbError(f"{str(self.path.parent)!r}: in use by another simb process ({holder}); wait for it to "
                            f"finish or stop it, then run again") from None
        _write_holder(fd, self.purpose)
        self._fd, self._key = fd, key
        _HELD.add(key)
        _FDS[key] = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            _HELD.discard(self._key)
            _FDS.pop(self._key, None)
            os.close(self._fd)  # closing drops the lock; the file stays (removing it would race a new holder)
            self._fd = None

    def __enter__(self) -> "DirLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


_FLOCK = "hhqqii"
"""struct flock on 64-bit Linux: short l_type, l_whence; off_t l_start, l_len; pid_t l_pid; padding."""


def is_locked(directory: str | os.PathLike) -> bool:
    """Whether a process holds the lock of directory (a DirLock or a SharedDirLock), found without taking it: a probe
    that took the lock, however briefly, could make a process starting at that moment find the directory in use. On
    64-bit Linux it asks the kernel (F_GETLK) and writes nothing; elsewhere it takes the lock and drops it at once."""
    path = Path(directory) / LOCK_FILE
    if not path.exists():
        return False
    key = str(path.resolve())
    if key in _HELD or key in _SHARED:
        return True
    if sys.platform.startswith("linux") and struct.calcsize(_FLOCK) == 32:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        except FileNotFoundError:
            return False
        try:
            answer = fcntl.fcntl(fd, fcntl.F_GETLK, struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0, 0))
            return struct.unpack(_FLOCK, answer)[0] != fcntl.F_UNLCK
        finally:
            os.close(fd)
    try:
        DirLock(directory, "checking the lock").acquire().release()
    except SimbError:
        return True
    return False


class SharedDirLock:
    """`with SharedDirLock(path, "generating shard 1/4 of a dataset") as lock:` holds a shared lock on
    path/.simb.lock: any number of SharedDirLocks, in any processes on any hosts that share the file system (POSIX
    locks work over NFS), hold it together, while a DirLock on the same directory and a SharedDirLock exclude each
    other (SimbError naming the holder, as DirLock's). `with lock.section():` is an exclusive section among the
    shared holders (creating a dataset's files, completing its metadata): it waits up to `wait_s` seconds for another
    holder's section to end. The directory must exist.

    Byte-range locks on the one lock file: shared on byte 0, the section exclusive on byte 1; DirLock's exclusive
    lock covers the whole file, so it conflicts with both."""

    def __init__(self, directory: str | os.PathLike, purpose: str, wait_s: float = 600.0) -> None:
        self.path = Path(directory) / LOCK_FILE
        self.purpose = purpose
        self.wait_s = wait_s
        self._key: str | None = None

    def acquire(self) -> "SharedDirLock":
        key = str(self.path.resolve())
        with _SHARED_GUARD:
            if key in _HELD:
                raise SimbError(f"{str(self.path.parent)!r}: in use by another simb process ({_holder_here(key)}); "
                                f"wait for it to finish or stop it, then run again")
            if key in _SHARED:
                _SHARED[key][1] += 1
            else:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
                try:
                    fcntl.lockf(fd, fcntl.LOCK_SH | fcntl.LOCK_NB, 1, 0)
                except OSError:
                    holder = _read_holder(fd)
                    os.close(fd)
                    raise SimbError(f"{str(self.path.parent)!r}: in use by another simb process ({holder}); wait for "
                                    f"it to finish or stop it, then run again") from None
                _write_holder(fd, self.purpose)
                _SHARED[key] = [fd, 1, threading.Lock()]
        self._key = key
        return self

    def release(self) -> None:
        if self._key is None:
            return
        with _SHARED_GUARD:
            entry = _SHARED[self._key]
            entry[1] -= 1
            if entry[1] == 0:
                del _SHARED[self._key]
                os.close(entry[0])  # drops this process's locks on the file
        self._key = None

    @contextlib.contextmanager
    def section(self) -> Iterator[None]:
        if self._key is None:
            raise RuntimeError("SharedDirLock.section() needs the lock held")
        fd, _, in_process = _SHARED[self._key]
        deadline = time.monotonic() + self.wait_s
        if not in_process.acquire(timeout=self.wait_s):
            raise self._timeout()
        try:
            while True:
                try:
                    fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, 1)
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise self._timeout() from None
                    time.sleep(0.02)
            try:
                yield
            finally:
                fcntl.lockf(fd, fcntl.LOCK_UN, 1, 1)
        finally:
            in_process.release()

    def _timeout(self) -> SimbError:
        return SimbError(f"{str(self.path.parent)!r}: another simb process has held its setup step for over "
                         f"{self.wait_s:g} s (a hung process, or a file system without working locks); stop it, "
                         f"then run again")

    def __enter__(self) -> "SharedDirLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _write_holder(fd: int, purpose: str) -> None:
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "purpose": purpose,
              "since": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": " ".join(sys.argv)[:300]}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(holder).encode(), 0)


def _holder_here(key: str) -> str:
    """The holder line of a lock file this process holds, read through the descriptor it holds it with."""
    fd = _FDS.get(key, _SHARED.get(key, [None])[0])
    return _read_holder(fd) if fd is not None else f"pid {os.getpid()} on {socket.gethostname()}"


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return "holder unknown"
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid')} on {info.get('host')}, {info.get('purpose')} since {info.get('since')}"
