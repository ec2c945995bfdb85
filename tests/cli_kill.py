"""Test helper: start `simb generate` as a real process and SIGKILL it once some chunks are finished."""

from __future__ import annotations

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
