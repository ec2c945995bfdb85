"""scripts/study_lib.sh's commit: a stream commits its study folder's finished work, never another stream's run that
is still training (its config and metrics would be committed half-way, by whichever stream commits first)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def sh(cwd: Path, script: str) -> str:
    r = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def repo_with_readme(root: Path) -> None:
    """A git repository whose root commit holds results/README.md and the overview figure, as the findings expect."""
    sh(root, "git init -q && git config user.email t@t && git config user.name t")
    (root / "results").mkdir()
    (root / "results" / "README.md").write_text("# results\n")
    (root / "results" / "study_overview.png").write_bytes(b"old")
    sh(root, "git add -A && git commit -q -m root")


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
    assert sh(tmp_path, "git status --porcelain -- results") == ""
    # A pass with nothing new (every cell skipped) commits nothing and says nothing: a commit with nothing to commit
    # printed the whole `git status` into the queue's output.
    head = sh(tmp_path, "git rev-parse HEAD")
    assert sh(tmp_path, f". {lib} && commit results/E1/default 'pass over seed 0 done'") == ""
    assert sh(tmp_path, "git rev-parse HEAD") == head


def test_a_results_commit_regenerates_the_readme_tables_from_the_committed_files_alone(tmp_path):
    """A queue committed results without regenerating results/README.md, so any head it left (a session that ended
    between a queue commit and a hand-run `findings`) failed test_findings on a fresh clone. Now each results commit
    rebuilds the tables from a checkout of HEAD (never from runs still training in the working tree) and commits them;
    a README with uncommitted edits is left to whoever is editing it."""
    repo_with_readme(tmp_path)
    # The stand-in for `python -m agents_free_training.findings --root DIR`: lists the files it was given.
    stub = tmp_path / "findings_stub.sh"
    stub.write_text('#!/bin/bash\nroot=$4\n'
                    '(cd "$root" && find . -type f ! -name README.md ! -name study_overview.png | sort) > "$root/README.md"\n'
                    'echo png > "$root/study_overview.png"\n')
    stub.chmod(0o755)
    study = tmp_path / "results" / "E1" / "default"
    (study / "runs" / "a-s0").mkdir(parents=True)
    (study / "runs" / "a-s0" / "config.json").write_text("{}")
    (study / "runs" / "a-s0" / "results.json").write_text("{}")
    (study / "runs" / "b-s0").mkdir()
    (study / "runs" / "b-s0" / "config.json").write_text("{}")  # still training: never committed, never listed
    lib = ROOT / "scripts" / "study_lib.sh"
    sh(tmp_path, f"PY={stub} && . {lib} && commit results/E1/default 'cell a'")
    assert (tmp_path / "results" / "README.md").read_text() == \
        "./E1/default/runs/a-s0/config.json\n./E1/default/runs/a-s0/results.json\n"
    assert sh(tmp_path, "git log -1 --format=%s") == "results/README.md regenerated after: cell a\n"
    assert sh(tmp_path, "git status --porcelain -- results/README.md results/study_overview.png") == ""
    assert sh(tmp_path, "git worktree list").count("\n") == 1  # the checkout of HEAD is gone again

    (tmp_path / "results" / "README.md").write_text("prose being written\n")  # someone is editing it
    (study / "runs" / "b-s0" / "results.json").write_text("{}")
    r = subprocess.run(["bash", "-c", f"PY={stub} && . {lib} && commit results/E1/default 'cell b'"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "has uncommitted changes" in r.stderr, r.stderr
    assert (tmp_path / "results" / "README.md").read_text() == "prose being written\n"
    assert sh(tmp_path, "git log -1 --format=%s") == "cell b\n"


def test_a_refresh_whose_lock_cannot_be_taken_closes_the_lock_file(tmp_path):
    """refresh_findings opens the findings lock and flocks it; where flock fails it returns without refreshing, and
    must not leave the lock's descriptor open in the queue's shell (the defect: `exec {fd}>... && flock || return`
    returned with it still open, one more per commit)."""
    sh(tmp_path, "git init -q && git config user.email t@t && git config user.name t && "
                 "mkdir results && echo x > results/README.md && git add . && git commit -q -m root")
    lib = ROOT / "scripts" / "study_lib.sh"
    # Each list is written by a redirection in `ls`'s own process: a command substitution would count the parent's
    # end of its own pipe, which the parent holds both ends of for a moment after the fork (the count read 5 against
    # 4 now and then under load).
    sh(tmp_path, f". {lib} && flock() {{ return 1; }} && ls /proc/$$/fd > fds-before && "
                 "refresh_findings t && refresh_findings t && ls /proc/$$/fd > fds-after")
    before, after = ((tmp_path / name).read_text().split() for name in ("fds-before", "fds-after"))
    assert before == after, (before, after)


def scratch_queue(root: Path, fake_simb: str) -> str:
    """A scratch checkout at root (the repo's scripts/ and .gitignore, committed) and the command that runs its
    scaling queue over one tiny point with fake_simb standing in for simb's Python."""
    import shutil
    shutil.copytree(ROOT / "scripts", root / "scripts")
    shutil.copy(ROOT / ".gitignore", root / ".gitignore")
    sh(root, "git init -q && git config user.email t@t && git config user.name t && git add -A && "
             "git commit -q -m root")
    fake = root / "fake_python"
    fake.write_text(fake_simb)
    fake.chmod(0o755)
    return f"PY={fake} PARK_EVERY=0.2 bash scripts/scaling_queue.sh samples:visual-circular:0:2"


FAKE_SIMB = """#!/bin/bash
# A simb for the queue: sitting 1 trains to a checkpoint and is stopped; sitting 2 notes the checkpoint it finds and
# finishes. Reports and the queue's other Python calls do nothing.
case " $* " in *" --report-only "*|*" -c "*) exit 0 ;; esac
run=results/scaling/simb-samples/runs/simb-visual-circular-p1-bias-batch-steps-2-cpu-sweep-s0
mkdir -p "$run"
if [ "$FAKE_SITTING" = 1 ]; then
  echo '{}' > "$run/config.json"; echo '{"step": 1}' > "$run/metrics.jsonl"
  echo 'weights at step 1' > "$run/checkpoint.tmp" && mv "$run/checkpoint.tmp" "$run/checkpoint.pt"
  # the queue is stopped with the sitting, before it can tidy up: only the parking loop can have copied it by then
  for _ in $(seq 100); do [ -f "$run/checkpoint.parked.pt" ] && { echo yes > parked_while_training; break; }; sleep 0.1; done
  exit 137
fi
cat "$run/checkpoint.pt" > found 2>/dev/null || echo 'no checkpoint' > found
echo '{}' > "$run/results.json"
"""


def test_a_sitting_stopped_mid_run_hands_its_checkpoint_to_the_next(tmp_path):
    """A run's checkpoint.pt is ignored by git, and a sitting that stops mid-run hands the next one only what git does
    not ignore, so every point longer than a sitting started again from step 0 and never finished (the defect). The
    queue now parks the checkpoint under a name git does not ignore and puts it back; a commit never takes it. Two
    sittings in a scratch checkout (the repo's .gitignore and scripts/), with `git clean -X` between them as the
    fresh work tree."""
    queue = scratch_queue(tmp_path, FAKE_SIMB)
    run = "results/scaling/simb-samples/runs/simb-visual-circular-p1-bias-batch-steps-2-cpu-sweep-s0"

    sh(tmp_path, f"FAKE_SITTING=1 {queue}")
    assert (tmp_path / "parked_while_training").exists()
    assert (tmp_path / run / "checkpoint.parked.pt").read_text() == "weights at step 1\n"
    assert not [p for p in sh(tmp_path, "git ls-files").split() if "/runs/" in p]  # unfinished: nothing committed
    sh(tmp_path, "git clean -fdXq")  # the next sitting's work tree: every ignored file gone
    assert not (tmp_path / run / "checkpoint.pt").exists() and (tmp_path / run / "checkpoint.parked.pt").exists()

    sh(tmp_path, f"FAKE_SITTING=2 {queue}")
    assert (tmp_path / "found").read_text() == "weights at step 1\n"  # resumed, not trained from step 0
    tracked = sh(tmp_path, "git ls-files").split()
    assert f"{run}/results.json" in tracked and not [p for p in tracked if "checkpoint" in p], tracked
    assert not (tmp_path / run / "checkpoint.parked.pt").exists()  # a finished run's copy is dropped


def test_a_commit_never_takes_a_parked_checkpoint(tmp_path):
    """Even a finished run whose parked copy was not dropped yet (a stop between the two) commits without it."""
    sh(tmp_path, "git init -q && git config user.email t@t && git config user.name t && "
                 "git commit -q --allow-empty -m root")
    run = tmp_path / "results" / "E1" / "default" / "runs" / "cell-a-s0"
    run.mkdir(parents=True)
    for name in ("config.json", "results.json", "checkpoint.parked.pt"):
        (run / name).write_text("{}")
    sh(tmp_path, f". {ROOT / 'scripts' / 'study_lib.sh'} && commit results/E1/default 'cell a'")
    tracked = sh(tmp_path, "git ls-files").split()
    assert "results/E1/default/runs/cell-a-s0/results.json" in tracked and not [p for p in tracked if "parked" in p]


def test_two_queues_parking_one_study_folder_leave_one_whole_copy(tmp_path):
    """Two streams share a study folder (each parks every unfinished run in it); with one temporary name for both,
    one stream's rename took the file the other was still writing ("mv: cannot stat")."""
    run = tmp_path / "results" / "E1" / "default" / "runs" / "cell-a-s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    weights = bytes(range(256)) * (64 * 1024)  # 16 MiB: a copy long enough for the two to overlap
    lib = ROOT / "scripts" / "study_lib.sh"
    for attempt in range(3):
        (run / "checkpoint.pt").write_bytes(weights[attempt:])
        err = sh(tmp_path, f". {lib} && for i in 1 2 3 4; do (park_checkpoints results/E1/default; touch -d '-1 min' "
                           f"{run / 'checkpoint.parked.pt'}; park_checkpoints results/E1/default) 2>&1 & done; wait")
        assert err == "" and (run / "checkpoint.parked.pt").read_bytes() == weights[attempt:], err
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.parked.pt", "checkpoint.pt", "config.json"]


def test_a_copy_that_fails_while_parking_leaves_no_partial_file(tmp_path):
    """A full disk stops cp half-way: the half copy must not stay behind (it is ignored by git, so nobody would see
    it), and the last whole parked copy stays."""
    run = tmp_path / "results" / "E1" / "default" / "runs" / "cell-a-s0"
    run.mkdir(parents=True)
    for name, text in (("config.json", "{}"), ("checkpoint.parked.pt", "step 100"), ("checkpoint.pt", "step 200")):
        (run / name).write_text(text)
    os.utime(run / "checkpoint.parked.pt", (0, 0))
    bin_dir = tmp_path / "bin"  # a cp that writes half the file and fails, as on a full disk
    bin_dir.mkdir()
    (bin_dir / "cp").write_text('#!/bin/sh\nfor a; do dest=$a; done\necho half > "$dest"\nexit 1\n')
    (bin_dir / "cp").chmod(0o755)
    sh(tmp_path, f"PATH={bin_dir}:$PATH; . {ROOT / 'scripts' / 'study_lib.sh'} && park_checkpoints results/E1/default; "
                 "rm results/E1/default/runs/cell-a-s0/checkpoint.pt; unpark_checkpoints results/E1/default; true")
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.parked.pt", "config.json"]
    assert (run / "checkpoint.parked.pt").read_text() == "step 100"


def test_a_readme_edited_while_its_tables_are_rebuilt_keeps_the_edit(tmp_path):
    """refresh_findings checked for hand edits, rebuilt the tables in a checkout of HEAD (seconds), then copied that
    over the working README: prose saved in between was lost. The stand-in findings saves an edit while it runs."""
    repo_with_readme(tmp_path)
    stub = tmp_path / "findings_stub.sh"
    stub.write_text('#!/bin/bash\n[ "$2" = agents_free_training.findings ] || exit 0\n'
                    f'echo "prose saved meanwhile" > {tmp_path / "results" / "README.md"}\n'
                    'echo tables > "$4/README.md"\n')
    stub.chmod(0o755)
    run = tmp_path / "results" / "E1" / "default" / "runs" / "a-s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "results.json").write_text("{}")
    r = subprocess.run(["bash", "-c", f"PY={stub} && . {ROOT / 'scripts' / 'study_lib.sh'} && "
                        "commit results/E1/default 'cell a'"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "was edited while its tables were rebuilt" in r.stderr, r.stderr
    assert (tmp_path / "results" / "README.md").read_text() == "prose saved meanwhile\n"
    assert sh(tmp_path, "git log -1 --format=%s") == "cell a\n"  # the half-written prose is not committed


FAKE_SIMB_PASSES = """#!/bin/bash
# A simb for the queue: the first pass trains the point; a later pass finds it finished and, as an older simb does,
# writes the report of that one point over the study's. Each report call is counted.
out=results/scaling/simb-samples
case " $* " in *" --report-only "*) echo x >> reports; exit 0 ;; *" -c "*) exit 0 ;; esac
run=$out/runs/simb-visual-circular-p1-bias-batch-steps-2-cpu-sweep-s0
if [ -f "$run/results.json" ]; then
  echo "one point" > $out/report.md; echo "one point" > $out/summary.json; echo "new" > $out/scaling_new.png
  rm $out/scaling_old.png
  echo "scaling samples (local): 1 runs in 0 s: 0 trained, 1 done before, 0 running elsewhere, 0 failed"
  exit 0
fi
mkdir -p "$run"; echo '{}' > "$run/config.json"; echo '{"eval": {}}' > "$run/results.json"
echo "the whole study" > $out/report.md; echo "the whole study" > $out/summary.json; echo old > $out/scaling_old.png
echo "scaling samples (local): 1 runs in 9 s: 1 trained, 0 done before, 0 running elsewhere, 0 failed"
"""


def test_a_later_pass_over_a_finished_point_commits_and_rewrites_nothing(tmp_path):
    """Each sitting's queue passes over every finished point: it rebuilt the report, added a queue.log line and a
    second copy of the summary line to the point's log, and committed, one commit per point (and the report's float
    noise from another CPU), costing each stream minutes of a core per sitting. Then the pass left the report of
    its one point (written by the pinned simb) over the study's in the work tree."""
    queue = scratch_queue(tmp_path, FAKE_SIMB_PASSES)
    study = tmp_path / "results" / "scaling" / "simb-samples"
    logs = study / "logs"
    sh(tmp_path, queue)
    commits = sh(tmp_path, "git rev-list --count HEAD")
    before = {p.name: p.read_bytes() for p in logs.iterdir()}
    top = {p.name: p.read_bytes() for p in study.iterdir() if p.is_file()}
    assert set(top) == {"report.md", "summary.json", "scaling_old.png"}
    assert commits == "2\n" and (tmp_path / "reports").read_text() == "x\n"
    assert "1 trained" in before["queue.log"].decode()
    second = sh(tmp_path, queue)
    assert "samples visual-circular point 2 seed 0: done before" in second, second
    assert sh(tmp_path, "git rev-list --count HEAD") == commits  # no commit
    assert (tmp_path / "reports").read_text() == "x\n"  # no report rebuilt
    assert {p.name: p.read_bytes() for p in logs.iterdir()} == before  # logs as they were
    assert {p.name: p.read_bytes() for p in study.iterdir() if p.is_file()} == top  # the study's report too
    assert sh(tmp_path, "git status --porcelain -- results") == ""


FAKE_SIMB_ORDER = """#!/bin/bash
# A simb for the queue that notes each training call's cell, seed and budget, and trains nothing.
case " $* " in *" --report-only "*|*" -c "*) exit 0 ;; esac
args=" $* "; cell=${args#* --cells }; seed=${args#* --seeds }; budget=${args#* --budgets }
echo "${budget%% *} ${cell%% *} s${seed%% *}" >> calls
echo "scaling samples (local): 1 runs in 0 s: 1 trained, 0 done before, 0 running elsewhere, 0 failed"
"""


def test_the_queue_runs_every_cell_of_a_seed_before_the_next_seed(tmp_path):
    """Within a point the queue ran a cell's every seed before the next cell: SimB-Border's fixed_random x zeros at
    2,000 steps waited for visual x zeros' second seed (about 1.5 h of a core) before the two cells could be compared
    at all."""
    queue = scratch_queue(tmp_path, FAKE_SIMB_ORDER).replace("samples:visual-circular:0:2",
                                                              "samples:visual-zeros,fixed_random-zeros:0,1:2,3")
    sh(tmp_path, f"SIMB_STUDY_NO_COMMIT=1 {queue}")
    assert (tmp_path / "calls").read_text().splitlines() == [
        "2 visual-zeros s0", "2 fixed_random-zeros s0", "2 visual-zeros s1", "2 fixed_random-zeros s1",
        "3 visual-zeros s0", "3 fixed_random-zeros s0", "3 visual-zeros s1", "3 fixed_random-zeros s1"]


FAKE_SIMB_PLAN = """#!/bin/bash
# A simb whose --plan prints its two summary lines; any other call is a test failure.
case " $* " in *" --plan "*) echo "a run"; echo "2 runs: 2 to train; 4 steps left in 2"; echo "about 1.0 hours"; exit 0 ;;
  *) echo "called without --plan: $*" >> not_planned; exit 1 ;; esac
"""


def test_the_queue_in_plan_mode_prints_what_is_left_and_trains_and_writes_nothing(tmp_path):
    queue = scratch_queue(tmp_path, FAKE_SIMB_PLAN)
    out = sh(tmp_path, f"SCALING_PLAN=1 {queue}")
    assert out == "simb samples:visual-circular:0:2: 2 runs: 2 to train; 4 steps left in 2 about 1.0 hours\n", out
    assert not (tmp_path / "not_planned").exists() and not (tmp_path / "results").exists()
