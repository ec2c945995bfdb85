"""envs.dir_lock.is_locked: whether a directory's lock is held, asked without taking it (so without racing a holder)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from envs.dir_lock import LOCK_FILE, DirLock, SharedDirLock, is_locked

ROOT = Path(__file__).resolve().parents[1]


def hold(directory: Path, kind: str) -> subprocess.Popen:
    """Another process holding directory's lock (DirLock or SharedDirLock) until killed."""
    code = (f"import sys, time; from envs.dir_lock import {kind}; {kind}(sys.argv[1], 'training').acquire(); "
            "print('held', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(directory)], env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("kind", ["DirLock", "SharedDirLock"])
def test_a_lock_held_by_another_process_is_seen_without_touching_the_file(tmp_path, kind):
    assert not is_locked(tmp_path) and not (tmp_path / LOCK_FILE).exists()  # no lock file: nothing held, none made
    proc = hold(tmp_path, kind)
    try:
        stat = (tmp_path / LOCK_FILE).stat()
        assert is_locked(tmp_path)
        assert (tmp_path / LOCK_FILE).stat().st_mtime_ns == stat.st_mtime_ns  # the holder's line is left as it was
        # Asking does not take the lock: the holder's own lock stays the only one (a second DirLock still fails).
        if kind == "DirLock":
            with pytest.raises(Exception, match="in use by another simb process"):
                DirLock(tmp_path, "probe").acquire()
    finally:
        proc.kill()
        proc.wait()
    assert not is_locked(tmp_path)  # SIGKILL drops it; the lock file stays behind, unheld


def test_a_lock_this_process_holds_counts_as_held(tmp_path):
    with DirLock(tmp_path, "training"):
        assert is_locked(tmp_path)
    assert not is_locked(tmp_path)
    with SharedDirLock(tmp_path, "generating"):
        assert is_locked(tmp_path)
    assert not is_locked(tmp_path)
