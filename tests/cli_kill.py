"""Test helpers: SIGKILL a real process (`simb generate` as it marks a chosen chunk finished, or any once a file exists)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path


# Runs `simb` in a child whose os.replace SIGKILLs it as it is about to rename its n-th file whose name fully matches
# a pattern into place. A poller that killed once N chunk markers existed lost the race on a loaded machine when it
# woke after the rest were written.
_DIE_AT_RENAME = """
import os, re, signal, sys
from pathlib import Path
real, seen, pattern, at = os.replace, [0], re.compile(sys.argv[1]), int(sys.argv[2])
def replace(src, dst, *a, **k):
    if pattern.fullmatch(Path(dst).name):
        seen[0] += 1
        if seen[0] == at:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
from agents_free_training.cli import main
sys.exit(main(sys.argv[3:]))
"""


def kill_simb_at_rename(args: list[str], name_pattern: str, n: int, timeout_s: float = 300) -> None:
    """Run `simb ARGS` and SIGKILL it as it is about to rename its n-th file named like name_pattern (a regex) into
    place: the temporary file written, the rename not done."""
    p = subprocess.run([sys.executable, "-c", _DIE_AT_RENAME, name_pattern, str(n), *map(str, args)],
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=timeout_s)
    assert p.returncode == -signal.SIGKILL, f"simb was not killed (exit {p.returncode}): {p.stderr[-2000:]}"


def kill_generate_mid_run(args: list[str], out: Path, after_chunks: int = 2) -> list[int]:
    """Run `simb generate ARGS --out OUT` and SIGKILL it as it is about to mark chunk number after_chunks + 1
    finished (its data written, its marker not), so exactly after_chunks chunks are marked; return the finished
    chunks' indices."""
    kill_simb_at_rename([*args, "--out", out], r"\d{6}\.json", after_chunks + 1)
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
