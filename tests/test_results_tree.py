"""The committed results tree stays readable by the study code: every summary.json and report.md is what the report
code rebuilds from the runs beside it, every learning curve what the curve code rebuilds, and no run folder is named
with a bare knob value (results/<experiment>/<variant>/runs/<run_name>)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

import agents_free_training.learning_curve as curve_mod
import agents_free_training.plots as plots
import agents_free_training.scaling as scaling_mod
import agents_free_training.study as study_mod
from agents_free_training.learning_curve import CURVE_CELLS
from agents_free_training.run_dir import legacy_cell_name, read_run_config, run_name

RESULTS = Path(__file__).resolve().parents[1] / "results"
STAMP = re.compile(r"Written \d{4}-\d\d-\d\d \d\d:\d\d; ")
SUMMARIES = sorted(p.parent.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("summary.json"))
STUDIES = [f for f in SUMMARIES if not f.startswith("scaling/")]
SCALING = [f for f in SUMMARIES if f.startswith("scaling/")]
CURVES = {"curve/default": 0, "curve/s1": 1}
"""Curve folder -> its seed; its 400-step points are E1's runs of that seed."""


@pytest.fixture
def captured(monkeypatch):
    """What the report code writes, kept in memory, and its pictures not drawn (the committed ones stand)."""
    written = {}
    for module in (study_mod, curve_mod):
        monkeypatch.setattr(module, "atomic_write_text", lambda p, text: written.__setitem__(Path(p), text))
    monkeypatch.setattr(study_mod, "study_plot", lambda experiment, rows, path: path if path.exists() else None)
    monkeypatch.setattr(study_mod, "by_ball_plot", lambda items, path, experiment: path if items else None)
    monkeypatch.setattr(curve_mod, "learning_curve_plot", lambda *args: args[2])
    return written


@pytest.mark.parametrize("folder", STUDIES)
def test_a_study_folder_is_what_its_runs_give(folder, captured):
    out = RESULTS / folder
    rows = json.loads((out / "summary.json").read_text())
    committed = (out / "report.md").read_text()
    experiment = re.match(r"# (E\d)", committed).group(1)
    study_mod.write_report(experiment, out, study_mod.select_cells(experiment, [r["cell"] for r in rows]))
    assert json.loads(captured[out / "summary.json"]) == rows
    assert STAMP.sub("", captured[out / "report.md"]) == STAMP.sub("", committed)


def assert_same_numbers(a, b, where: str = "") -> None:
    """a == b, but floats only to 1e-9 relative (and 1e-12 absolute)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), (where, sorted(a.keys() ^ b.keys()))
        for k in a:
            assert_same_numbers(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), (where, len(a), len(b))
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_numbers(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (where, a, b)
    else:
        assert a == b, (where, a, b)


@pytest.mark.parametrize("folder", SCALING)
def test_a_scaling_folder_is_what_its_runs_give(folder, monkeypatch):
    """summary.json (every point, fit and check) and report.md as the scaling code rebuilds them from the runs
    beside them and the runs the study was given (`given_runs`); the plots are not redrawn."""
    out = RESULTS / folder
    written = {}
    monkeypatch.setattr(scaling_mod, "atomic_write_text", lambda p, text: written.__setitem__(Path(p), text))
    monkeypatch.setattr(scaling_mod, "scaling_plot", lambda axis, rows, fits, path, *args: path)
    monkeypatch.setattr(scaling_mod, "by_ball_plot", lambda items, path, title: path if items else None)
    monkeypatch.setattr(scaling_mod, "by_ball_curve", lambda rows, path, *args:
                        path if plots.by_ball_curve_figure(rows, *args) is not None else None)
    committed = json.loads((out / "summary.json").read_text())
    preset = committed["points"][0]["preset"]
    scaling_mod.write_scaling_report(committed["axis"], out,
                                     scaling_mod.select_scaling_cells(preset, committed["cells"]),
                                     [out / r for r in committed["given_runs"]])
    rebuilt = json.loads(written[out / "summary.json"])
    # The points are read from the runs, exactly; the fits are least squares and a bootstrap, whose floats differ in
    # their last bits between CPUs (numpy's kernels follow the instruction set): equal to 1e-9 relative.
    assert_same_numbers({k: v for k, v in rebuilt.items() if k != "written"},
                        {k: v for k, v in committed.items() if k != "written"})
    assert STAMP.sub("", written[out / "report.md"]) == STAMP.sub("", (out / "report.md").read_text())


@pytest.mark.parametrize("folder", sorted(CURVES))
def test_a_curve_folder_is_what_its_runs_give(folder, captured):
    out = RESULTS / folder
    curve_mod.learning_curve_report(out, [out / "runs", RESULTS / "E1" / "default" / "runs"], CURVE_CELLS,
                                    seed=CURVES[folder])
    assert json.loads(captured[out / "curve.json"]) == json.loads((out / "curve.json").read_text())
    assert STAMP.sub("", captured[out / "report.md"]) == STAMP.sub("", (out / "report.md").read_text())


def test_no_run_folder_is_named_with_a_bare_knob_value():
    """Folders of a variant still being written by older code (its name holds `shift`) are left as they come."""
    bare = []
    for config in RESULTS.rglob("config.json"):
        run = config.parent
        if "shift" in run.relative_to(RESULTS).parts[1]:
            continue
        cfg = read_run_config(run)
        if run.name == f"{legacy_cell_name(cfg)}-s{cfg.seed}" != run_name(cfg):
            bare.append(run.relative_to(RESULTS).as_posix())
    assert not bare, bare[:5]


def test_every_folder_follows_experiment_slash_variant():
    tops = {p.name for p in RESULTS.iterdir() if p.is_dir()}
    assert tops <= {"E1", "E2", "E3", "E4", "E5", "curve", "maps", "scaling"}, tops
    loose = [p.name for p in RESULTS.iterdir() if p.is_file() and p.name not in ("README.md", "study_overview.png")]
    assert not loose, loose
