"""Atomic writes' temporary files: which names are one, and clearing those a killed writer left."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from envs.atomic_files import atomic_write_text, is_temp_of, remove_stale_temps

ROOT = Path(__file__).resolve().parents[1]


def test_temporary_names_are_told_from_other_files(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr("os.replace", lambda src, dst: seen.append(Path(src).name))
    atomic_write_text(tmp_path / "checkpoint.pt", "x")
    assert is_temp_of(r"checkpoint\.pt", seen[0])  # the name atomic_write really uses
    assert is_temp_of(r"meta\.json", "meta.json.tmp")  # an older simb's
    for other in ("checkpoint.pt", "checkpoint.pt.tmp.bak", "checkpoint.pt.12.xyz.tmp", "checkpoint.pt.12.0123abcd",
                  "my-checkpoint.pt.12.0123abcd.tmp", "checkpoint.ptx.12.0123abcd.tmp"):
        assert not is_temp_of(r"checkpoint\.pt", other), other


def test_only_the_named_files_temporaries_are_removed(tmp_path):
    names = ["results.json.77.0123abcd.tmp", "checkpoint.pt.9.deadbeef.tmp", "config.json.tmp",  # stale: go
             "notes.77.0123abcd.tmp", "results.json", "results.json.bak"]  # not theirs: stay
    for n in names:
        (tmp_path / n).write_text(n)
    (tmp_path / "sub.json.1.00000000.tmp").mkdir()  # a directory is never removed
    gone = remove_stale_temps(tmp_path, r"results\.json|checkpoint\.pt|config\.json")
    assert gone == sorted(names[:3])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[3:] + ["sub.json.1.00000000.tmp"])
    assert remove_stale_temps(tmp_path / "missing", "x") == []


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_a_killed_writers_temporary_file_under_results_is_ignored_by_git():
    """The queues commit a study's folder with `git add`: a run's checkpoint.pt.<pid>.<hex>.tmp, left by a kill,
    would have gone in with it."""
    for path in ("results/scaling/s/runs/r/checkpoint.pt.123.0123abcd.tmp", "results/E1/default/report.md.5.00ff00ff.tmp"):
        assert subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT).returncode == 0, path
    assert subprocess.run(["git", "check-ignore", "-q", "--no-index", "results/E1/default/report.md"],
                          cwd=ROOT).returncode == 1
