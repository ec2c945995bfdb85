"""The study runner, its report and pictures, live-env training, and the demo: end to end on tiny budgets."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from agents_free_training.run_config import resolve_config
from agents_free_training.errors import StudyError
from agents_free_training.study import EXPERIMENTS, experiment_cells, run_study, write_report
from agents_free_training.trainer import Trainer


def simb(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "agents_free_training.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_every_experiment_has_the_protocols_cells():
    counts = {e: len(experiment_cells(e)) for e in EXPERIMENTS}
    assert counts == {"E1": 20, "E2": 20, "E3": 16, "E4": 6, "E5": 8}
    e2 = experiment_cells("E2")
    assert all(c.overrides["model"]["hourglass_bias"] is False for c in e2)
    e3 = {(c.overrides["model"]["padding_mode"], c.overrides["model"]["padding_size"]) for c in experiment_cells("E3")}
    assert len(e3) == 16 and all(c.overrides["model"]["hourglass_input"] == "fixed_random" for c in experiment_cells("E3"))
    assert {c.overrides["preset"] for c in experiment_cells("E5")} == {"simb-border", "simb-split"}
    with pytest.raises(StudyError, match="experiment='E9': not one of E1"):
        experiment_cells("E9")


def test_study_runs_resumes_and_reports(tmp_path):
    base = {"protocol": "tiny", "data_root": str(tmp_path / "data"), "steps": 3, "threads": 1}
    cells = ["simb-fixed_random-zeros-p1-bias", "simb-fixed_random-zeros-p2-bias"]
    report = run_study("E3", tmp_path / "E3", [0, 1], base, progress=False, cells=cells)
    text = report.read_text()
    assert "## P1" in text and "p=1" in text and "p=2" in text and "±" in text
    assert (tmp_path / "E3" / "E3_P1.png").stat().st_size > 1000
    rows = json.loads((tmp_path / "E3" / "summary.json").read_text())
    assert [len(r["seeds"]) for r in rows] == [2, 2]
    # A second call finds every run done and trains nothing.
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "E3" / "runs").glob("*/checkpoint.pt")}
    run_study("E3", tmp_path / "E3", [0, 1], base, progress=False, cells=cells)
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert write_report("E3", tmp_path / "E3").exists()
    with pytest.raises(StudyError, match=r"cells=\['nope'\]: not in E3"):
        run_study("E3", tmp_path / "E3", [0], base, progress=False, cells=["nope"])


def test_training_from_a_live_env(tmp_path):
    cfg = resolve_config({"protocol": "tiny", "source": "env", "data_root": str(tmp_path / "data"), "steps": 4,
                          "threads": 1, "preset": "simb-split"})
    res = Trainer(cfg, tmp_path / "run", progress=False).run()
    assert res.steps == 4 and res.final_loss == res.final_loss  # finite


def test_study_and_maps_commands(tmp_path):
    r = simb("study", "--experiment", "E4", "--protocol", "tiny", "--steps", "2", "--seeds", "0", "--cells",
             "simb-border-visual-zeros-p1-bias", "--data-root", tmp_path / "data", "--out", tmp_path / "E4", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "| simb-border |" in r.stdout
    r = simb("study", "--experiment", "maps", "--out", tmp_path / "maps")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "maps" / "feature_maps.png").stat().st_size > 10_000
    assert "0 of 20 cells from seed 0's trained runs" in r.stdout
    r = simb("study", "--experiment", "E7")
    assert r.returncode == 2 and "--experiment: invalid choice: 'E7'" in r.stderr


def test_maps_draws_the_trained_runs_of_the_seed_asked_for(tmp_path):
    """The picture draws the runs of the seed asked for: a study folder may hold only seed-1 checkpoints (the others'
    are not kept in git), and looking for seed 0's would draw untrained models."""
    r = simb("study", "--experiment", "E1", "--protocol", "tiny", "--steps", "2", "--seeds", "1", "--cells",
             "simb-visual-zeros-p1-bias", "--data-root", tmp_path / "data", "--out", tmp_path / "E1", "--quiet")
    assert r.returncode == 0, r.stderr
    maps = ("study", "--experiment", "maps", "--protocol", "tiny", "--runs", tmp_path / "E1" / "runs", "--out")
    r = simb(*maps, tmp_path / "m1", "--seeds", "1")
    assert r.returncode == 0, r.stderr
    assert "1 of 20 cells from seed 1's trained runs" in r.stdout
    r = simb("maps", "--protocol", "tiny", "--runs", tmp_path / "E1" / "runs", "--out", tmp_path / "m1c", "--seed", "1")
    assert r.returncode == 0 and "1 of 20 cells from seed 1's trained runs" in r.stdout, r.stdout + r.stderr
    r = simb(*maps, tmp_path / "m0")
    assert r.returncode == 0 and "0 of 20 cells from seed 0's" in r.stdout, r.stdout + r.stderr
    r = simb(*maps[:-3], "--runs", tmp_path / "E1" / "rnus", "--out", tmp_path / "typo")
    assert r.returncode == 2 and "rnus" in r.stderr and "no such directory" in r.stderr, r.stderr
    r = simb(*maps, tmp_path / "m01", "--seeds", "0", "1")
    assert r.returncode == 2 and "--seeds [0, 1]: the feature-map picture shows one seed" in r.stderr and not (tmp_path / "m01").exists(), r.stderr


def test_demo_end_to_end(tmp_path):
    r = simb("demo", "--out", tmp_path / "demo", "--steps", "2", "--train-videos", "8", "--test-videos", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "visual-zeros" in r.stdout and "random-circular" in r.stdout and "constant" in r.stdout
    assert (tmp_path / "demo" / "trajectories.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert set(summary["cells"]) == {"visual-zeros", "random-circular"}


def test_probe_command(tmp_path):
    r = simb("probe", "--inputs", "ones", "visual", "--padding-modes", "replicate", "--biases", "with", "--num-boxes", "256",
             "--source", "hourglass_output", "--out", tmp_path / "probe.json")
    assert r.returncode == 0, r.stderr
    rows = {row["hourglass_input"]: row for row in json.loads((tmp_path / "probe.json").read_text())}
    # A constant input through replicate padding leaves the hourglass output constant: nothing to read.
    assert abs(rows["ones"]["r2"]) < 0.05 and rows["ones"]["spatial_std"] < 1e-3
    assert rows["visual"]["r2"] > 0.5
    assert "R2(cx)" in r.stdout
