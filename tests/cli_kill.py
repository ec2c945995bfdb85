"""Test helpers: SIGKILL a real process (`simb generate` once some chunks are finished, or any once a file exists)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def kill_generate_mid_run(args: list[str], out: Path, after_chunks: int = 2, timeout_s: float = 120) -> list[int]:
    """Run `simb generate ARGS --out OUT`, SIGKILL it once `after_chunks` chunk markers exist (or the timeout
    passes), and return the finished chunks' indices."""
    p = subprocess.Popen([sys.executable, "-m", "agents_free_training.cli", *args, "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + timeout_s
        while time.time() < deadline and len(list((out / "chunks").glob("*.json"))) < after_chunks:
            time.sleep(0.01)
    finally:
        p.kill()
        p.wait()
    return sorted(int(q.name[:6]) for q in (out / "chunks").glob("*.json"))


def sigkill_when_exists(proc: subprocess.Popen, path: Path, what: str, timeout_s: float = 120) -> None:
    """SIGKILL proc once path exists; fails the test if proc exits first or path does not appear in timeout_s
    seconds (what: the event path marks, for the message)."""
    try:
        deadline = time.monotonic() + timeout_s
        while not path.exists():
            assert proc.poll() is None, f"the process exited ({proc.returncode}) before {what}"
            assert time.monotonic() < deadline, f"no {what} in {timeout_s:.0f} s"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
