"""The learning-curve report: P1 against steps from real (tiny) runs, the curve's cells only, one seed."""

from __future__ import annotations

import json

import pytest

from agents_free_training.errors import StudyError
from agents_free_training.evaluate import evaluate_run
from agents_free_training.learning_curve import learning_curve_report
from agents_free_training.run_config import resolve_config
from agents_free_training.trainer import Trainer


def test_curve_from_runs_of_several_lengths(tmp_path):
    runs = tmp_path / "runs"
    for hin, mode, steps, seed in [("random", "circular", 2, 0), ("random", "circular", 4, 0),
                                   ("visual", "circular", 2, 0), ("random", "circular", 3, 1),
                                   ("zeros", "zeros", 2, 0)]:
        cfg = resolve_config({"protocol": "tiny", "steps": steps, "seed": seed, "threads": 1,
                              "data_root": str(tmp_path / "data"), "warmup_steps": 1,
                              "model": {"hourglass_input": hin, "padding_mode": mode}})
        run = runs / f"{hin}-{mode}-{steps}-s{seed}"
        Trainer(cfg, run, progress=False).run()
        evaluate_run(run, progress=False)
    report = learning_curve_report(tmp_path / "curve", [runs], [("random", "circular"), ("visual", "circular")],
                                   seed=0, protocol="tiny")
    rows = json.loads((tmp_path / "curve" / "curve.json").read_text())
    # Seed 1 and the zeros cell are not the curve's: left out.
    assert [(r["cell"], r["steps"]) for r in rows] == [("random x circular", 2), ("random x circular", 4),
                                                       ("visual x circular", 2)]
    assert all(r["P1"] > 0 and r["train_wall_time_s"] > 0 for r in rows)
    assert "| random x circular | 4 |" in report.read_text()
    assert (tmp_path / "curve" / "curve_P1.png").stat().st_size > 5000
    with pytest.raises(StudyError, match="no evaluated runs of the curve's cells"):
        learning_curve_report(tmp_path / "curve2", [runs], [("ones", "reflect")], protocol="tiny")
    with pytest.raises(StudyError, match="not a directory"):
        learning_curve_report(tmp_path / "curve2", [tmp_path / "nope"], [("ones", "reflect")], protocol="tiny")


def test_curve_command_refuses_several_seeds_and_missing_runs(tmp_path):
    import subprocess
    import sys
    base = [sys.executable, "-m", "agents_free_training.cli", "study", "--experiment", "curve", "--out", str(tmp_path)]
    r = subprocess.run(base + ["--seeds", "0", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--seeds [0, 1]: the curve is drawn for one seed" in r.stderr
    (tmp_path / "runs").mkdir()
    r = subprocess.run(base + ["--seeds", "0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no evaluated runs of the curve's cells" in r.stderr, r.stderr
    r = subprocess.run([*base[:3], "curve", "--out", str(tmp_path), "--seed", "0"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "simb curve: error:" in r.stderr and "no evaluated runs of the curve's cells" in r.stderr, r.stderr
