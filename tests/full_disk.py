"""Test helper: a small filesystem of its own (a tmpfs, root only) to fill up, for the full-disk cases."""

from __future__ import annotations

import contextlib
import shutil
import subprocess
from pathlib import Path

import pytest


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    """A small tmpfs at path (root only); skips the test where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(mnt: Path, leave_bytes: int) -> Path:
    """Fill the filesystem at mnt until leave_bytes are free; returns the filler file (unlink it to make room)."""
    filler = mnt / "filler"
    left = shutil.disk_usage(mnt).free - leave_bytes
    with open(filler, "wb") as f:
        while left > 0:
            left -= f.write(b"\1" * min(left, 1 << 20))
    return filler
