"""adopt_runs / `simb study --adopt-from`: a cell two experiments share (E3's p = 1 row is E1's fixed_random row)
trains once; only a run whose config equals this study's field for field is copied, and the report says so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_kill import sigkill_when_exists

from agents_free_training import study as study_mod
from agents_free_training.cli import main
from agents_free_training.errors import StudyError
from agents_free_training.run_config import to_dict
from agents_free_training.run_dir import run_name
from agents_free_training.study import adopt_runs, experiment_cells, finished_runs, write_report
from envs.dir_lock import DirLock

BASE = {"protocol": "tiny", "data_root": "data", "threads": 1}


def fake_run(study, cell_name: str, seed: int, base: dict = BASE, p1: float = 65.0, evaluated: bool = True) -> str:
    """A finished run of one E1 cell as the trainer and evaluator leave it (no training: config and results)."""
    cell = next(c for c in experiment_cells("E1") if c.name == cell_name)
    cfg = cell.config(base, seed)
    run = study / "runs" / run_name(cfg)
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": to_dict(cfg), "machine": {"cpu": "CPU A"}}))
    (run / "metrics.jsonl").write_text('{"step": 1, "loss": 0.5}\n')
    results = {"eval": {"P1": p1, "P2": 110.0, "P1_constant": 150.7, "P2_constant": 160.0,
                        "fails_to_encode_position": False, "verdict": "learns"}} if evaluated else {}
    (run / "results.json").write_text(json.dumps(results))
    (study / "jobs" / run.name).mkdir(parents=True)
    (study / "jobs" / run.name / "task.log").write_text("trained\n")
    return run.name


def test_the_shared_row_is_copied_once_and_the_report_says_it_was_adopted(tmp_path):
    e1, e3 = tmp_path / "E1-x", tmp_path / "E3-x"
    zeros = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0, p1=64.9)
    fake_run(e1, "simb-fixed_random-zeros-p1-bias", 1, p1=64.1)
    reflect = fake_run(e1, "simb-fixed_random-reflect-p1-bias", 0, base={**BASE, "threads": 2})  # not E3's config
    fake_run(e1, "simb-fixed_random-circular-p1-bias", 0, evaluated=False)  # trained, not evaluated: not finished
    fake_run(e1, "simb-visual-zeros-p1-bias", 0)  # not an E3 cell
    adopted, differ = adopt_runs("E3", e3, [0, 1], BASE, e1)
    assert sorted(adopted) == sorted([zeros, zeros.replace("-s0", "-s1")]), adopted
    assert differ == [f"{reflect}: its config differs: threads 2 there, 1 here"], differ
    copy = e3 / "runs" / zeros
    assert (copy / "metrics.jsonl").read_text() == (e1 / "runs" / zeros / "metrics.jsonl").read_text()
    assert json.loads((copy / "adopted.json").read_text()) == {"from": f"../E1-x/runs/{zeros}"}  # no machine path
    assert (e3 / "jobs" / zeros / "task.log").read_text() == "trained\n"
    report = write_report("E3", e3).read_text()
    assert ("Adopted: 2 of the 2 runs were trained by another study with exactly this study's config, and copied "
            "here (../E1-x (2 runs)).") in report, report
    assert "| zeros | 64.5 ± 0.6 | – | – | – |" in report, report

    # Again: what this study has (adopted, or its own, finished or not) is left alone.
    (copy / "results.json").write_text(json.dumps({"eval": {**json.loads((copy / "results.json").read_text())["eval"],
                                                            "P1": 70.0}}))
    assert adopt_runs("E3", e3, [0, 1], BASE, e1)[0] == []
    assert json.loads((copy / "results.json").read_text())["eval"]["P1"] == 70.0


def test_a_copy_that_fails_half_way_leaves_nothing_that_reads_as_a_run(tmp_path, monkeypatch):
    e1, e3 = tmp_path / "E1-x", tmp_path / "E3-x"
    name = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0)
    real = study_mod.atomic_write_text

    def full_disk(path, text):  # the run's files are copied; its adoption record finds the disk full
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(study_mod, "atomic_write_text", full_disk)
    with pytest.raises(OSError, match="No space left"):
        adopt_runs("E3", e3, [0], BASE, e1)
    monkeypatch.setattr(study_mod, "atomic_write_text", real)
    assert list((e3 / "runs").iterdir()) == [] and finished_runs(e3) == []
    assert adopt_runs("E3", e3, [0], BASE, e1)[0] == [name]  # the disk has room again: it adopts


def test_a_hidden_half_copy_is_not_counted_as_a_finished_run(tmp_path):
    """The staging folder a SIGKILL mid-copy leaves behind holds a config and results, but is not a run."""
    e1 = tmp_path / "E1-x"
    name = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0)
    (e1 / "runs" / name).rename(e1 / "runs" / f".adopting-{name}")
    assert finished_runs(e1) == []


def test_bad_sources_are_refused_with_what_to_give(tmp_path, capsys):
    (tmp_path / "E3-x").mkdir()
    with pytest.raises(StudyError, match=r"adopt_from='.*nope': has no runs/ folder; give another study's directory"):
        adopt_runs("E3", tmp_path / "E3-x", [0], BASE, tmp_path / "nope")
    (tmp_path / "E3-x" / "runs").mkdir()
    with pytest.raises(StudyError, match="is the study's own directory"):
        adopt_runs("E3", tmp_path / "E3-x", [0], BASE, tmp_path / "E3-x")
    assert main(["study", "--experiment", "maps", "--adopt-from", str(tmp_path)]) == 2
    assert "only for the experiments E1, E2, E3, E4, E5 (experiment='maps' trains nothing)" in capsys.readouterr().err


def test_the_command_adopts_then_reports_without_training(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = fake_run(tmp_path / "E1-x", "simb-fixed_random-circular-p1-bias", 0)
    rc = main(["study", "--experiment", "E3", "--out", "E3-x", "--seeds", "0", "--protocol", "tiny", "--threads", "1",
               "--data-root", "data", "--adopt-from", "E1-x", "--report-only"])
    out = capsys.readouterr().out
    assert rc == 0 and f"adopted 1 finished run(s) from E1-x\n  {name}" in out, out
    assert "| circular | 65.0 | – | – | – |" in out, out


def test_a_run_whose_job_lock_is_held_is_not_adopted(tmp_path):
    """Another adopter, or a study process training the run, holds its job lock: before adoption took that lock, two
    adopters could both copy into one staging folder (one removing the other's files mid-copy) and rename a run with
    files missing; now the run is named as in use and left to the holder."""
    e1, e3 = tmp_path / "E1-x", tmp_path / "E3-x"
    name = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0)
    (e3 / "jobs" / name).mkdir(parents=True)
    with DirLock(e3 / "jobs" / name, "study job"):
        adopted, skipped = adopt_runs("E3", e3, [0], BASE, e1)
        assert adopted == [] and not (e3 / "runs" / name).exists(), adopted
        assert len(skipped) == 1 and skipped[0].startswith(f"{name}: ") and "in use by another simb process" in skipped[0]
    assert adopt_runs("E3", e3, [0], BASE, e1)[0] == [name]  # the lock is free again: it adopts
    assert (e3 / "jobs" / name / "task.log").read_text() == "trained\n"  # the job folder existed (the lock's): filled


SLOW_ADOPTER = """
import functools, shutil, sys, time
from pathlib import Path
from agents_free_training.study import adopt_runs

def slow_copy(src, dst, *a, **k):  # each file copied, then a pause long enough to be killed in
    shutil.copy2(src, dst, *a, **k)
    Path(sys.argv[3]).touch()
    time.sleep(60)

shutil.copytree = functools.partial(shutil.copytree, copy_function=slow_copy)
""" + f"adopt_runs('E3', sys.argv[2], [0], {BASE!r}, sys.argv[1])\n"


def test_an_adopter_sigkilled_mid_copy_leaves_no_run_and_the_next_one_adopts(tmp_path):
    """A real process killed with SIGKILL while copying: its staging folder is hidden (not a run), its lock is gone
    with it, and the next adoption removes the half copy and copies the run whole."""
    e1, e3 = tmp_path / "E1-x", tmp_path / "E3-x"
    name = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0)
    marker = tmp_path / "copied-one-file"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", SLOW_ADOPTER, str(e1), str(e3), str(marker)], cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)})
    sigkill_when_exists(proc, marker, "the adopter copied a file")
    staging = e3 / "runs" / f".adopting-{name}"
    assert staging.is_dir() and not (e3 / "runs" / name).exists()  # killed mid-copy: a hidden half copy only
    assert finished_runs(e3) == []
    assert adopt_runs("E3", e3, [0], BASE, e1)[0] == [name]
    assert not staging.exists()
    copy = e3 / "runs" / name
    assert sorted(p.name for p in copy.iterdir()) == ["adopted.json", "config.json", "metrics.jsonl", "results.json"]
    assert [r.folder for r in finished_runs(e3)] == [name]


def test_a_relative_and_an_absolute_data_root_naming_one_folder_are_one_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    e1, e3 = Path("E1-x"), Path("E3-x")
    name = fake_run(e1, "simb-fixed_random-zeros-p1-bias", 0, base={**BASE, "data_root": "data"})
    adopted, differ = adopt_runs("E3", e3, [0], {**BASE, "data_root": str(tmp_path / "data")}, e1)
    assert adopted == [name] and differ == [], differ


@pytest.mark.parametrize("case", ["report-only", "adopts-nothing", "out-is-a-file"])
def test_a_study_with_nothing_to_report_or_a_file_for_out_is_one_line(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    fake_run(Path("E1-x"), "simb-fixed_random-zeros-p1-bias", 0, base={**BASE, "threads": 2})  # not this study's
    args = ["study", "--experiment", "E3", "--protocol", "tiny", "--data-root", "data", "--threads", "1", "--seeds",
            "0", "--quiet", "--report-only", "--out", "new"]
    if case == "adopts-nothing":
        args += ["--adopt-from", "E1-x"]
    if case == "out-is-a-file":
        Path("new").write_text("x")
        args.remove("--report-only")
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if "error" in line] == err[-1:] and err[-1].startswith("simb study: error: --out 'new'")
    assert "Traceback" not in "".join(err) and (case == "out-is-a-file") == Path("new").exists()
