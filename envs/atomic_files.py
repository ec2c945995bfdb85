"""Atomic file writes: a kill or a full disk leaves the old file or the new one, never half of one. A SIGKILL between
the write and the rename leaves the temporary file: remove_stale_temps clears them for a writer holding the lock."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> None:
    """Call write(tmp) for a temporary sibling of `path`, then rename it over `path`; on failure remove it.

    The temporary name is this process's and this call's own: two processes writing one file at once (two studies
    rebuilding one report) each rename a whole file of their own, and the last one wins. With one shared name, one
    process's rename took the other's half-written or renamed file, and the other died on FileNotFoundError."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")  # TEMP_TAIL matches it
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


TEMP_TAIL = r"(?:\.\d+\.[0-9a-f]{8})?\.tmp"
"""What atomic_write appends to a name for its temporary file, as a regular expression: `.<pid>.<8 hex>.tmp` (an
older simb wrote a plain `.tmp`)."""


def is_temp_of(name_pattern: str, file_name: str) -> bool:
    """Whether file_name is atomic_write's temporary file of a name that fully matches name_pattern (a regex)."""
    return re.fullmatch(f"(?:{name_pattern}){TEMP_TAIL}", file_name) is not None


def remove_stale_temps(directory: str | os.PathLike, name_pattern: str) -> list[str]:
    """Delete atomic_write's temporary files, in directory, of the names fully matching name_pattern (a regex), and
    return their names. Only for a caller holding the lock that every writer of those names holds: a temporary file
    there is then one that a killed writer left, never one being written."""
    d, gone = Path(directory), []
    for p in d.iterdir() if d.is_dir() else ():
        if is_temp_of(name_pattern, p.name) and p.is_file() and not p.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                gone.append(p.name)
    return sorted(gone)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write_json(path: str | os.PathLike, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
"""No space left on the device, and a disk quota exceeded: the same to a user."""


def is_disk_full(e: BaseException) -> bool:
    """Whether an error is a full disk: an OSError with its errno, or the error of a library that reports it only in
    its text (torch's memory-mapped storages raise RuntimeError '... No space left on device (28)'; HDF5 names
    'errno = 28')."""
    if isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS:
        return True
    text = str(e)
    return isinstance(e, (OSError, RuntimeError)) and any(
        os.strerror(n) in text or f"errno = {n}," in text for n in DISK_FULL_ERRNOS)
