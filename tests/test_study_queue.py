"""scripts/study_queue.sh, the background study runner, on one tiny cell run twice, and scripts/precise_bn_followup.sh
on the run it trained (no commits)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CELL = "simb-fixed_random-zeros-p1-bias"


def test_a_second_pass_keeps_the_first_pass_log_and_skips_the_finished_cell(tmp_path):
    """Several streams pass over one cell list; a later pass over a finished cell skips it, keeping the log of the pass
    that trained it and not paying Python start-up and a report rebuild for nothing."""
    out = tmp_path / "E3"
    env = {**os.environ, "PY": sys.executable, "SIMB_STUDY_NO_COMMIT": "1", "STUDY_CELLS": CELL,
           "STUDY_OUT": str(out), "STUDY_FLAGS": f"--protocol tiny --steps 2 --data-root {tmp_path / 'data'}"}
    for k in range(2):
        r = subprocess.run(["bash", str(ROOT / "scripts" / "study_queue.sh"), "E3:0"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        if k == 0:  # what a warning line looks like: the source file by absolute path (cut before committing)
            with open(out / "logs" / f"{CELL}-s0.log", "a") as f:
                f.write(f"{ROOT}/agents_free_training/plots.py:59: UserWarning: Tight layout not applied.\n")
                # A traceback through the standard library names the Python installation (the defect: these
                # lines reached committed logs as /root/.pyenv/versions/...).
                f.write(f'  File "{sys.base_prefix}/lib/statistics.py", line 922, in stdev\n')
    log = (out / "logs" / f"{CELL}-s0.log").read_text()
    assert str(ROOT) not in log and "\nagents_free_training/plots.py:59: UserWarning" in log, log
    assert sys.base_prefix + "/" not in log and '  File "<python>/lib/statistics.py", line 922' in log, log
    assert "1 trained, 0 done before" in log and log.count("trained, ") == 1, log
    # The second pass finds the cell finished and skips it in the shell (no Python start, no report rebuild).
    queue = (out / "logs" / "queue.log").read_text().splitlines()
    assert len(queue) == 2 and f"E3 {CELL} seed 0: exit 0" in queue[0] and queue[0].endswith(", finished"), queue
    assert queue[1].endswith(f"E3 {CELL} seed 0: finished before, skipped"), queue
    assert (out / "report.md").exists()

    # The precise-BN follow-up evaluates a copy; the study's own results stay as trained.
    run = next((out / "runs").iterdir()).name
    trained = (out / "runs" / run / "results.json").read_text()
    follow = tmp_path / "E3-precise-bn"
    script = ["bash", str(ROOT / "scripts" / "precise_bn_followup.sh"), "E3", str(out), str(follow)]
    for bad in ("", "x", "-1", "1.5"):
        r = subprocess.run(script + [bad, run], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and f"BATCHES={bad}: must be an integer >= 0" in r.stderr, r.stderr
    for _ in range(2):  # the second pass finds the copy evaluated with 2 batches and skips it
        r = subprocess.run(script + ["2", run, "no-such-run"], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        assert "no-such-run: not a finished run" in r.stderr, r.stderr
    evaluated = json.loads((follow / "runs" / run / "results.json").read_text())["eval"]
    assert evaluated["precise_bn_batches"] == 2 and evaluated["precise_bn_layers"] > 0, evaluated
    assert (out / "runs" / run / "results.json").read_text() == trained
    assert len((follow / "logs" / "followup.log").read_text().splitlines()) == 1 + 2  # one eval; the missing run, twice
    assert (follow / "report.md").exists()
    # BATCHES 0: the copy evaluated again as trained reads the trained P1 to the bit, with the class split.
    again = tmp_path / "E3-again"
    script[-1] = str(again)
    r = subprocess.run(script + ["0", run], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    evaluated = json.loads((again / "runs" / run / "results.json").read_text())["eval"]
    assert evaluated["precise_bn_batches"] == 0 and "P1_by_ball" in evaluated, evaluated
    assert evaluated["P1"] == json.loads(trained)["eval"]["P1"]
    assert "evaluated again, running statistics exit 0" in (again / "logs" / "followup.log").read_text()


def test_the_learning_curve_skips_a_finished_run_instead_of_training_it_again(tmp_path):
    """learning_curve.sh skips a finished run: it keeps only its results in git (no checkpoint), so training it again
    would start from step 0 and overwrite its committed results."""
    out = tmp_path / "curve"
    done = out / "runs" / "simb-random-circular-p1-bias-steps1400-s0"
    done.mkdir(parents=True)
    (done / "results.json").write_text("{}")
    # A simb that only records that it was started: the skipped run must not start it, the other one must.
    fake = tmp_path / "fake_python"
    fake.write_text(f"#!/bin/sh\necho \"$*\" >> {tmp_path / 'started'}\nexit 3\n")
    fake.chmod(0o755)
    env = {**os.environ, "PY": str(fake), "SIMB_STUDY_NO_COMMIT": "1", "CURVE_OUT": str(out),
           "CURVE_INPUTS": "random visual"}
    env.pop("SIMB_CODE", None)
    r = subprocess.run(["bash", str(ROOT / "scripts" / "learning_curve.sh"), "1400"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    log = (out / "logs" / "curve.log").read_text().splitlines()
    assert log[0].endswith("simb-random-circular-p1-bias-steps1400-s0: finished before, skipped"), log
    assert "simb-visual-circular-p1-bias-steps1400-s0: exit 3," in log[1], log
    started = [line for line in (tmp_path / "started").read_text().splitlines() if "agents_free_training.cli train" in line]
    assert len(started) == 1 and "--hourglass-input visual" in started[0], started
    assert (done / "results.json").read_text() == "{}"


def test_a_pinned_checkout_trains_and_this_checkout_writes_the_report(tmp_path):
    """SIMB_CODE pins the training code; the defect: the report was rebuilt with the pinned code too, and the pinned
    7a612f6 crashes writing a report in which one cell has two overflowed seeds, so committed reports went stale."""
    pinned = tmp_path / "pinned" / "agents_free_training"
    pinned.mkdir(parents=True)
    (pinned / "__init__.py").write_text("")
    calls = tmp_path / "pinned_calls"
    # A pinned simb that only records how it was called.
    (pinned / "cli.py").write_text(f"import sys\nopen({str(calls)!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n")
    out = tmp_path / "E3"
    env = {**os.environ, "PY": sys.executable, "SIMB_STUDY_NO_COMMIT": "1", "STUDY_CELLS": CELL,
           "STUDY_OUT": str(out), "SIMB_CODE": str(pinned.parent)}
    r = subprocess.run(["bash", str(ROOT / "scripts" / "study_queue.sh"), "E3:0"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    recorded = calls.read_text().splitlines()
    assert len(recorded) == 1 and recorded[0].startswith(f"study --experiment E3 --cells {CELL} --seeds 0"), recorded
    assert "# E3: P1 and P2" in (out / "report.md").read_text()  # written by this checkout's simb


def test_a_pass_that_finished_nothing_says_so_in_the_queue_log(tmp_path):
    """A pass over a cell another stream is training says so in the queue log: simb study exits 0 on "running
    elsewhere", so the queue line says whether the cell's results exist rather than only the exit status."""
    out = tmp_path / "E3"
    fake = tmp_path / "fake_python"  # a simb that exits 0 and writes nothing, as a run held elsewhere does
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(0o755)
    env = {**os.environ, "PY": str(fake), "SIMB_STUDY_NO_COMMIT": "1", "STUDY_CELLS": CELL, "STUDY_OUT": str(out)}
    env.pop("SIMB_CODE", None)
    r = subprocess.run(["bash", str(ROOT / "scripts" / "study_queue.sh"), "E3:0"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    line = (out / "logs" / "queue.log").read_text().splitlines()[-1]
    assert f"E3 {CELL} seed 0: exit 0, " in line and line.endswith(
        f", no results yet (running elsewhere, or see logs/{CELL}-s0.log)"), line


def test_the_symmetry_items_are_every_cell_of_the_issue_once_per_seed():
    """scripts/symmetry_items.sh: the controls, E1 and E2's constant rows at shift 0.01 (exact), E1's at padding scope
    backbone (zeros x zeros left out: it builds the hourglass-scope network), at shift 0.1 and under native numerics."""
    run = lambda *a: subprocess.run(["bash", str(ROOT / "scripts" / "symmetry_items.sh"), *a], capture_output=True,
                                    text=True, timeout=60)
    items = run("0", "1").stdout.split()
    assert len(items) == len(set(items)) == 2 * (2 + 8 + 8 + 7 + 8 + 8)
    assert items[:2] == ["native-shift-1e-2:E1:0:simb-visual-zeros-p1-bias",
                         "native-shift-1e-2:E1:0:simb-fixed_random-circular-p1-bias"]
    assert "exact-shift-1e-2:E2:1:simb-ones-circular-p1-nobias" in items
    assert "backbone-exact-shift-1e-2:E1:0:simb-zeros-zeros-p1-bias" not in items
    variants = {i.split(":")[0] for i in items}
    flags = (ROOT / "scripts" / "symmetry_queue.sh").read_text()
    assert all(f"{v})" in flags for v in variants), variants  # every variant is one the queue knows
    bad = run("x")
    assert bad.returncode == 2 and "seed 'x': must be a whole number >= 0" in bad.stderr
    assert run().returncode == 2


def test_every_symmetry_variant_gets_its_precise_bn_copy_native_numerics_included(tmp_path):
    """A constant map's running variance is ~0 under native numerics too (E1/precise-bn), so the queue evaluates a
    finished native-shift run again with precise statistics, as it does the exact-numerics ones (the defect: only
    variants with --norm-numerics exact got a -precise-bn copy). The scripts run from a copy of scripts/ in a scratch
    tree (the queue works in its checkout's results/), with a simb that writes nothing."""
    import shutil
    shutil.copytree(ROOT / "scripts", tmp_path / "scripts")
    fake = tmp_path / "fake_python"
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(0o755)
    cell, run = "simb-ones-zeros-p1-bias", "simb-ones-zeros-p1-bias-batch-shift0.01-cpu-sweep-s1"
    for variant in ("native-shift-1e-2", "exact-shift-1e-1"):
        src = tmp_path / "results" / "E1" / variant / "runs" / run
        src.mkdir(parents=True)
        for name in ("config.json", "metrics.jsonl", "checkpoint.pt", "results.json"):
            (src / name).write_text("{}")
    env = {**os.environ, "PY": str(fake), "SIMB_STUDY_NO_COMMIT": "1"}
    env.pop("SIMB_CODE", None)
    r = subprocess.run(["bash", str(tmp_path / "scripts" / "symmetry_queue.sh"), f"native-shift-1e-2:E1:1:{cell}",
                        f"exact-shift-1e-1:E1:1:{cell}"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    for variant in ("native-shift-1e-2", "exact-shift-1e-1"):
        copy = tmp_path / "results" / "E1" / f"{variant}-precise-bn"
        assert (copy / "runs" / run / "checkpoint.pt").exists(), (variant, r.stdout, r.stderr)
        assert f"{run}: precise BN (50 batches) exit 0" in (copy / "logs" / "followup.log").read_text()


FAKE_SCALING_QUEUE = """#!/bin/bash
# stands in for scaling_queue.sh: notes how it was called, then waits for the test's word
cd "$(dirname "$0")/.."
if [ "${SCALING_PLAN:-0}" = 1 ]; then echo "$SCALING_PRESET|$SIMB_CODE|$*" >> plans.txt; echo "planned $*"; exit 0; fi
echo "$SCALING_PRESET|$SCALING_RUNS|$SIMB_CODE|$*" >> calls.txt
while [ ! -e release ]; do sleep 0.1; done
"""


def test_the_scaling_streams_run_the_issues_queues_in_order_once_each(tmp_path):
    """scripts/scaling_streams.sh: two streams, each its queue calls in order (stream 2: SimB-Border, then SimB's
    scenes and width axes), the pinned code checked out when missing; a second start while they run starts nothing;
    a queue started by hand in the checkout refuses the start."""
    import time

    def sh(cmd, **kw):
        return subprocess.run(["bash", "-c", cmd], cwd=tmp_path, capture_output=True, text=True, timeout=60, **kw)
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "scaling_streams.sh").write_text((ROOT / "scripts" / "scaling_streams.sh").read_text())
    (tmp_path / "scripts" / "scaling_queue.sh").write_text(FAKE_SCALING_QUEUE)
    assert sh("git init -q && git config user.email t@t && git config user.name t && git add . && "
              "git commit -q -m root").returncode == 0
    env = {**os.environ, "SCALING_CODE_COMMIT": "HEAD"}

    hand = subprocess.Popen(["bash", "scripts/scaling_queue.sh", "by-hand"], cwd=tmp_path)
    try:
        while not (tmp_path / "calls.txt").exists():
            time.sleep(0.05)
        r = sh("bash scripts/scaling_streams.sh", env=env)
        assert r.returncode == 1 and f"started otherwise (pids {hand.pid} )" in r.stderr, r.stderr
    finally:
        hand.kill()
        hand.wait()
    (tmp_path / "calls.txt").unlink()

    r = sh("bash scripts/scaling_streams.sh", env=env)
    assert r.returncode == 0 and r.stdout.count("started (output: ") == 2, (r.stdout, r.stderr)
    assert (tmp_path / ".scaling-code" / "scripts" / "scaling_streams.sh").exists()  # the pinned worktree
    deadline = time.time() + 30
    while len((tmp_path / "calls.txt").read_text().splitlines() if (tmp_path / "calls.txt").exists() else []) < 2:
        assert time.time() < deadline
        time.sleep(0.05)
    again = sh("bash scripts/scaling_streams.sh", env=env)
    assert again.returncode == 0 and again.stdout.count("is already running: left alone") == 2, again.stdout
    (tmp_path / "release").touch()
    while len((tmp_path / "calls.txt").read_text().splitlines()) < 5:
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.5)
    calls = (tmp_path / "calls.txt").read_text().splitlines()
    assert len(calls) == 5, calls  # the second start added none
    simb_runs = "results/curve/default/runs results/curve/s1/runs results/E1/default/runs results/curve/by-ball-4000/runs"
    assert sorted(calls) == sorted([
        f"simb|{simb_runs}|.scaling-code|samples:visual-circular,random-circular:0,1:2000,4000,8000,16000",
        f"simb|{simb_runs} results/scaling/simb-scenes/runs|.scaling-code|"
        "samples:visual-zeros,random-zeros,fixed_random-circular:0,1:1000,2000,4000,8000",
        "simb-border|results/E4/default/runs|.scaling-code|samples:visual-zeros,fixed_random-zeros:0,1:1000,2000,4000,8000",
        f"simb|{simb_runs} results/scaling/simb-samples/runs|.scaling-code|scenes:visual-zeros,random-circular:0",
        f"simb|{simb_runs} results/scaling/simb-samples/runs results/scaling/simb-scenes/runs|.scaling-code|"
        "width:visual-zeros:0"]), calls
    # each stream's calls in order: stream 1 the circular cells, then the other three; stream 2 SimB-Border, then the
    # scenes axis, then width. Each key names one call: the two streams write calls.txt in either order, so a key
    # matching a call of the other stream ("samples:visual-zeros" is in SimB-Border's call too) failed by chance
    for keys in (("samples:visual-circular", "samples:visual-zeros,random-zeros"), ("simb-border|", "scenes:", "width:")):
        matches = [[k for k, c in enumerate(calls) if key in c] for key in keys]
        assert all(len(m) == 1 for m in matches), (keys, calls)
        order = [m[0] for m in matches]
        assert order == sorted(order), calls
    # the given runs/ folders of studies that have not run yet exist (simb scaling --runs refuses a missing one)
    assert all((tmp_path / "results" / "scaling" / s / "runs").is_dir() for s in ("simb-samples", "simb-scenes"))
    assert sh("bash scripts/scaling_streams.sh --what").returncode == 2
    # --plan: every queue call in plan mode, in order, with this checkout's code (the pinned one trains nothing here)
    plan = sh("bash scripts/scaling_streams.sh --plan", env=env)
    assert plan.returncode == 0 and plan.stdout.splitlines()[0] == "# stream 1" and \
        plan.stdout.count("planned samples:") == 3, plan.stdout
    plans = (tmp_path / "plans.txt").read_text().splitlines()
    assert [c.split("|")[0] for c in plans] == ["simb", "simb", "simb-border", "simb", "simb"], plans
    assert all(c.split("|")[1] == "" for c in plans), plans
    # the pinned checkout left at another commit would mix two codes on one curve: refused
    assert sh("git commit -q --allow-empty -m next").returncode == 0
    moved = sh("bash scripts/scaling_streams.sh", env={**os.environ, "SCALING_CODE_COMMIT": "HEAD"})
    assert moved.returncode == 1 and "not SCALING_CODE_COMMIT=HEAD" in moved.stderr, moved.stderr
    bad = sh("bash scripts/scaling_streams.sh", env={**os.environ, "SCALING_CODE_COMMIT": "nope"})
    assert bad.returncode == 1 and "(not a commit here)" in bad.stderr, bad.stderr
