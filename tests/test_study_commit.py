"""scripts/study_lib.sh's commit: a stream commits its study folder's finished work, never another stream's run that
is still training (its config and metrics would be committed half-way, by whichever stream commits first)."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def sh(cwd: Path, script: str) -> str:
    r = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_commit_leaves_out_runs_without_results(tmp_path):
    sh(tmp_path, "git init -q && git config user.email t@t && git config user.name t && "
                 "git commit -q --allow-empty -m root")
    study = tmp_path / "results" / "E1/default"
    for run, finished in (("cell-a-s0", True), ("cell-b-s0", False)):
        (study / "runs" / run).mkdir(parents=True)
        (study / "jobs" / run).mkdir(parents=True)
        (study / "runs" / run / "config.json").write_text("{}")
        (study / "runs" / run / "metrics.jsonl").write_text('{"step": 50}\n')
        (study / "jobs" / run / "task.log").write_text("started\n")
        if finished:
            (study / "runs" / run / "results.json").write_text("{}")
    nested = study / "runs" / "bf16" / "cell-c-s0"  # a folder of runs is not an unfinished run
    nested.mkdir(parents=True)
    (nested / "config.json").write_text("{}")
    (nested / "results.json").write_text("{}")
    (study / "logs").mkdir()
    (study / "logs" / "queue.log").write_text(f"{tmp_path}/x: done\n")
    (study / "report.md").write_text("# E1\n")
    lib = ROOT / "scripts" / "study_lib.sh"
    sh(tmp_path, f". {lib} && commit results/E1/default 'cell a'")
    tracked = sh(tmp_path, "git ls-files").split()
    assert "results/E1/default/runs/cell-a-s0/results.json" in tracked
    assert "results/E1/default/jobs/cell-a-s0/task.log" in tracked
    assert "results/E1/default/report.md" in tracked and "results/E1/default/logs/queue.log" in tracked
    assert not [p for p in tracked if "cell-b" in p], tracked
    assert "results/E1/default/runs/bf16/cell-c-s0/results.json" in tracked, tracked
    assert str(tmp_path) not in (study / "logs" / "queue.log").read_text()

    (study / "runs" / "cell-b-s0" / "results.json").write_text("{}")  # cell b finishes: the next commit takes it
    sh(tmp_path, f". {lib} && commit results/E1/default 'cell b'")
    tracked = sh(tmp_path, "git ls-files").split()
    assert {"results/E1/default/runs/cell-b-s0/metrics.jsonl", "results/E1/default/jobs/cell-b-s0/task.log"} \
        <= set(tracked)
    assert sh(tmp_path, "git status --porcelain") == ""
    # A pass with nothing new (every cell skipped) commits nothing and says nothing: a commit with nothing to commit
    # printed the whole `git status` into the queue's output.
    head = sh(tmp_path, "git rev-parse HEAD")
    assert sh(tmp_path, f". {lib} && commit results/E1/default 'pass over seed 0 done'") == ""
    assert sh(tmp_path, "git rev-parse HEAD") == head
