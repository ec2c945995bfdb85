"""Scaling studies: the power-law fit and its bootstrap, a tiny study end to end through a SIGKILL and its resume,
runs given with --runs counting as points, and bad input refused in one line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_kill import sigkill_when_exists

from agents_free_training.cli.entry import main
from agents_free_training.errors import StudyError
from agents_free_training.run_config import resolve_config, to_dict
from agents_free_training.run_dir import run_name
from agents_free_training.scaling import axis_points, fit_lines, scaling_plan, select_scaling_cells
from agents_free_training.scaling_fit import POOR_FIT_RMS, fit_points, fit_power_law

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--protocol", "tiny", "--threads", "1", "--data-root", "data", "--quiet"]


def synthetic(c: float, a: float, b: float, ns, seeds: int, noise: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(n, list(c + a * n ** -b + rng.normal(0, noise, seeds))) for n in ns]


def test_the_fit_recovers_a_known_law_and_its_interval_covers_it():
    c, a, b = 20.0, 3000.0, 0.5
    ns = [32e3, 64e3, 128e3, 256e3, 512e3]
    exact = fit_power_law(np.repeat(ns, 2), np.repeat([c + a * n ** -b for n in ns], 2))
    assert exact.c == pytest.approx(c, abs=0.05) and exact.b == pytest.approx(b, rel=0.01)
    assert exact.a == pytest.approx(a, rel=0.02)
    report = fit_points(synthetic(c, a, b, ns, 2, 0.3), verdict_line=60.0, target=20e6, resamples=1000)
    truth_at_target = c + a * 20e6 ** -b
    assert report.c["lo"] <= c <= report.c["hi"] and report.b["lo"] <= b <= report.b["hi"]
    p = report.p1_target
    assert p["lo"] <= truth_at_target <= p["hi"] and p["hi"] < 60.0
    assert report.quotable and report.fitted_decades == pytest.approx(np.log10(16))
    assert report.extrapolated_decades == pytest.approx(np.log10(20e6 / 512e3))
    # Seeded: the same call gives the same interval.
    again = fit_points(synthetic(c, a, b, ns, 2, 0.3), verdict_line=60.0, target=20e6, resamples=1000)
    assert again.c == report.c and again.p1_target == report.p1_target


def test_the_band_passes_through_every_point_so_a_band_cut_at_the_last_point_ends_there():
    """The band's N grid was log-spaced from the first point to the target alone: a band cut at the last point (a
    fit the report does not quote) ended a grid step short of it, a gap in the picture."""
    ns = [12800, 25600, 51200, 102400, 204800]
    report = fit_points(synthetic(20.0, 3000.0, 0.5, ns, 2, 0.3), target=20e6, resamples=200)
    grid = report.band["N"]
    assert set(ns) <= set(grid) and grid == sorted(set(grid)) and grid[-1] == 20e6, grid
    assert len(report.band["lo"]) == len(report.band["hi"]) == len(grid)


def test_the_floor_is_never_negative_and_the_flags_say_what_the_data_cannot_carry():
    # A straight fall in log-log (no floor) whose free least-squares floor would be negative: clamped to 0.
    ns = [1e3, 2e3, 4e3, 8e3]
    fit = fit_power_law(ns, [100 * n ** -0.3 - 2 for n in ns])
    assert fit.c == 0.0 and fit.b > 0
    steep = fit_points([(n, [1000 * n ** -0.5]) for n in ns], verdict_line=5.0, target=20e6, resamples=1000)
    assert any(f.startswith("still falling steeply") for f in steep.flags)
    # its floor, and a P1 two decades on that sits near it, are guesses: neither is quoted (they were)
    assert not steep.quotable
    line = fit_lines("samples", "steep", steep.as_dict())[0]
    assert "floor c not quoted (see below)" in line and "20 M samples (3.40 decades past the last point): not quoted" \
        in line and "**Cannot carry:** still falling steeply" in line, line
    spans = fit_points(synthetic(50.0, 5000.0, 0.4, ns, 3, 8.0), verdict_line=52.0, target=20e6, resamples=1000)
    assert any(f.startswith("interval spans the verdict line") for f in spans.flags) and not spans.quotable
    three = fit_points([(n, [10 + 100 * n ** -0.5]) for n in ns[:3]])
    assert any(f.startswith("too few points") for f in three.flags) and not three.quotable
    # three points that bend the way the law cannot (flat, then a plunge: SimB-Border's visual x zeros at 1,000 and
    # 2,000 steps) sit far from its best fit: the flag said the law passes through them
    bent = fit_points([(1.28e4, [29.4]), (3.2e4, [26.9]), (6.4e4, [6.2])])
    assert bent.rms > POOR_FIT_RMS and not any("pass through" in f for f in bent.flags), bent.flags
    assert fit_points([(n, [1.0]) for n in ns[:2]]) is None


def test_points_run_in_ascending_cost_and_never_share_a_run_folder(tmp_path):
    base = {"protocol": "tiny", "data_root": "data", "threads": 1}
    plan = scaling_plan("samples", tmp_path, [0, 1], base, ["random-circular"], budgets=[40, 3, 12])
    assert [p.label for p in plan.points] == ["3", "12", "40"]
    assert len({j.name for _, _, j in plan.jobs}) == 6
    assert plan.jobs[0][2].name == "simb-random-circular-p1-bias-batch-steps-3-tiny-s0"
    scenes = scaling_plan("scenes", tmp_path, [0], base, ["simb-visual-zeros-p1-bias"], budget=5,
                          scenes=["4", "env"])
    assert [j.name for _, _, j in scenes.jobs] == ["simb-visual-zeros-p1-bias-batch-steps-5-videos-4-tiny-s0",
                                                  "simb-visual-zeros-p1-bias-batch-steps-5-source-env-tiny-s0"]
    width = axis_points("width", "cpu-sweep", widths=[2, 0.5, 1])
    assert [p.overrides["model"] for p in width] == [{"stem_channels": 8, "hourglass_planes": 16},
                                                      {"stem_channels": 16, "hourglass_planes": 32},
                                                      {"stem_channels": 32, "hourglass_planes": 64}]
    wide = scaling_plan("width", tmp_path, [0], base, ["visual-zeros"], budget=5, widths=[2])
    assert wide.jobs[0][2].name == "simb-visual-zeros-p1-bias-batch-steps-5-stem-32-planes-64-tiny-s0"
    # The protocol's own run length and the published widths leave the name as every earlier run has it.
    assert run_name(resolve_config(base)) == "simb-visual-zeros-p1-bias-batch-tiny-s0"
    border = select_scaling_cells("simb-border", ["visual-zeros"])
    assert [c.name for c in border] == ["simb-border-visual-zeros-p1-bias"]


def simb_process(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agents_free_training.cli", *args], cwd=cwd,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_a_tiny_study_killed_in_its_last_point_resumes_without_retraining_the_others(tmp_path, monkeypatch, capsys):
    args = ["scaling", "--axis", "samples", "--cells", "visual-circular", "--seeds", "0", "--budgets", "2,3,8",
            "--checkpoint-every", "2", "--out", "st", *TINY]
    runs = tmp_path / "st" / "runs"
    last = runs / "simb-visual-circular-p1-bias-batch-steps-8-tiny-s0"
    proc = simb_process(args, tmp_path)
    sigkill_when_exists(proc, last / "checkpoint.pt", "the last point's step-2 checkpoint", timeout_s=240)
    assert not (last / "results.json").exists()
    first = sorted(p for p in runs.glob("*/checkpoint.pt") if p.parent != last)
    assert len(first) == 2 and all((p.parent / "results.json").exists() for p in first)
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in first}
    monkeypatch.chdir(tmp_path)
    assert main(args) == 0  # the rerun, in this process (a second interpreter would start for ~15 s)
    out = capsys.readouterr().out
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in first} == before  # not retrained
    assert "3 runs" in out and "1 trained, 2 done before" in out, out[-2000:]
    resumes = json.loads((last / "config.json").read_text())["resumes"]
    assert resumes and resumes[0]["step"] > 0  # it went on from its checkpoint
    summary = json.loads((tmp_path / "st" / "summary.json").read_text())
    assert [p["steps"] for p in summary["points"]] == [2, 3, 8]
    fit = summary["fits"]["simb-visual-circular-p1-bias"]
    assert fit["n_points"] == 3 and fit["P1_target"] is not None and fit["resamples"] >= 1000
    assert summary["paper_scale_cost"]["estimate"] and summary["paper_scale_cost"]["gpu_hours"] > 0
    report = (tmp_path / "st" / "report.md").read_text()
    assert "## Fits" in report and "Paper-scale cost (an estimate" in report
    assert (tmp_path / "st" / "scaling_samples_P1.png").stat().st_size > 5000
    # A run given with --runs that is a point (but ran with other threads) counts as it: nothing is trained.
    src = next(r for r in runs.iterdir() if r.name.endswith("steps-3-tiny-s0"))
    (tmp_path / "other").mkdir()  # the FLOP counts the first study measured (seconds each) are the same models'
    shutil.copy(tmp_path / "st" / "flop_counts.json", tmp_path / "other")
    assert main(["scaling", "--axis", "samples", "--cells", "visual-circular", "--budgets", "3", "--out",
                 str(tmp_path / "other"), "--runs", str(runs), *TINY[:2], "--threads", "2", *TINY[4:]]) == 0
    copied = tmp_path / "other" / "runs" / src.name
    assert json.loads((copied / "adopted.json").read_text())["from"] == os.path.relpath(src, tmp_path / "other")
    assert (copied / "results.json").read_text() == (src / "results.json").read_text()
    # Without reuse the point is trained here and the report compares the two (one thread each: the same floats).
    # The 8-step point trained here runs uninterrupted, so it also checks that the killed and resumed point reads
    # what an uninterrupted run reads.
    capsys.readouterr()
    assert main(["scaling", "--axis", "samples", "--cells", "visual-circular", "--budgets", "2,8", "--out",
                 str(tmp_path / "other"), "--runs", str(runs), "--no-reuse-runs", *TINY]) == 0
    checks = json.loads((tmp_path / "other" / "summary.json").read_text())["reproducibility"]
    assert [(c["steps"], c["difference"]) for c in checks] == [(2, 0.0), (8, 0.0)], checks
    assert "## Reproducibility" in (tmp_path / "other" / "report.md").read_text()
    # --report-only copies the given runs of the cells named in (training nothing), then reports.
    assert main(["scaling", "--axis", "samples", "--cells", "visual-circular", "--budgets", "2,3,999", "--out",
                 str(tmp_path / "third"), "--runs", str(runs), "--report-only", *TINY]) == 0
    assert sorted(p["steps"] for p in json.loads((tmp_path / "third" / "summary.json").read_text())["points"]) == [2, 3]


def test_the_paper_scale_study_is_the_same_command_at_the_paper_protocol(tmp_path):
    plan = scaling_plan("samples", tmp_path, [0], {"protocol": "paper", "device": "cuda"}, ["visual-circular"])
    cfgs = [j.cfg for _, _, j in plan.jobs]
    assert [c.steps for c in cfgs] == [6250, 12500, 25000, 50000, 100000]
    assert {(c.batch_size, c.device, c.test_videos, c.eval_window_stride) for c in cfgs} == {(200, "cuda", 1000, 1)}
    assert cfgs[-1].steps * cfgs[-1].batch_size == 20_000_000  # the last point is the published budget


BAD = [
    (["--axis", "time"], "argument --axis: invalid choice: 'time'"),
    (["--axis", "samples", "--budgets", "1000,0"], "--budgets 0: must be a whole number >= 1"),
    (["--axis", "samples", "--budgets", "-5"], "--budgets -5: must be a whole number >= 1"),
    (["--axis", "samples", "--budgets", "1000,2.5"], "--budgets '2.5': must be a whole number of steps >= 1"),
    (["--axis", "scenes", "--budget", "x"], "--budget 'x': must be a whole number of steps >= 1"),
    (["--axis", "width", "--widths", "0.5,0"], "--widths 0.0: a width factor must be a number > 0"),
    (["--axis", "width", "--widths", "-1"], "--widths -1.0: a width factor must be a number > 0"),
    (["--axis", "width", "--widths", "0.3"], "--widths 0.3: stem_channels 16 x 0.3 = 4.8 is not a whole number"),
    (["--axis", "samples", "--cells", "nope-circular"], "--cells ['nope-circular']: not a cell of preset simb"),
    (["--axis", "samples", "--steps", "100"], "--steps 100: set by the scaling study's samples axis"),
    (["--axis", "scenes", "--scenes", "100,lots"], "--scenes 'lots': must be a whole number of training videos"),
    (["--axis", "samples", "--seeds", "0,a"], "--seeds 'a': must be a whole number >= 0"),
    # an axis's values given to another axis were dropped without a word: the study ran the default points
    (["--axis", "samples", "--scenes", "100"], "--scenes ['100']: only for the scenes axis"),
    (["--axis", "width", "--scenes", "env"], "--scenes ['env']: only for the scenes axis"),
    (["--axis", "samples", "--widths", "2"], "--widths [2.0]: only for the width axis"),
    (["--axis", "scenes", "--widths", "0.5"], "--widths [0.5]: only for the width axis"),
]


@pytest.mark.parametrize("args,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cells = [] if "--cells" in args else ["--cells", "visual-circular"]
    assert main(["scaling", *args, *cells, *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "studies").exists()  # nothing trained, nothing written


def test_a_study_without_cells_or_a_report_without_a_study_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["scaling", "--axis", "samples", *TINY]) == 2
    assert "--cells None: give the cells to scale" in capsys.readouterr().err
    assert main(["scaling", "--axis", "samples", "--report-only", "--out", "none", *TINY]) == 2
    assert "no such directory: no scaling study there" in capsys.readouterr().err
    with pytest.raises(StudyError, match="seeds=\\[0, 0\\]: give each seed once"):
        scaling_plan("samples", tmp_path, [0, 0], {"protocol": "tiny"}, ["visual-circular"])


@pytest.mark.slow
def test_the_queue_script_runs_a_study_point_by_point(tmp_path):
    out = tmp_path / "scaling"
    env = {**os.environ, "PY": sys.executable, "SIMB_STUDY_NO_COMMIT": "1", "SCALING_OUT": str(out),
           "SCALING_FLAGS": f"--protocol tiny --data-root {tmp_path / 'data'}"}
    r = subprocess.run(["bash", str(ROOT / "scripts" / "scaling_queue.sh"), "samples:visual-circular:0:2,3"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    queue = (out / "logs" / "queue.log").read_text().splitlines()
    assert [line.split(": exit")[0][20:] for line in queue] == ["samples visual-circular point 2 seed 0",
                                                                "samples visual-circular point 3 seed 0"], queue
    assert all("1 trained" in line for line in queue), queue
    summary = json.loads((out / "summary.json").read_text())
    assert [p["steps"] for p in summary["points"]] == [2, 3]
    # A second pass finds both points finished (simb's own summary line): it says so and rewrites nothing.
    logs = {p.name: p.read_bytes() for p in (out / "logs").iterdir()}
    again = subprocess.run(["bash", str(ROOT / "scripts" / "scaling_queue.sh"), "samples:visual-circular:0:2,3"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and again.stdout.count(": done before\n") == 2, again.stdout + again.stderr
    assert {p.name: p.read_bytes() for p in (out / "logs").iterdir()} == logs


def test_execution_differences_are_written_as_each_config_spells_its_paths(tmp_path, monkeypatch):
    """A report's "where they ran differently" goes into committed files: it names a data root as the run's config
    spells it, never resolved to this machine's absolute folder (paths are still compared resolved)."""
    from agents_free_training.run_config import resolve_config
    from agents_free_training.scaling import config_differences

    monkeypatch.chdir(tmp_path)
    mine = resolve_config({"protocol": "tiny", "data_root": "data"})
    theirs = resolve_config({"protocol": "tiny", "data_root": "../data"})
    run, execution = config_differences(mine, theirs)
    assert not run
    assert execution == ["data_root '../data' there, 'data' here"]
    assert not any(str(tmp_path) in line for line in execution)
    same = resolve_config({"protocol": "tiny", "data_root": "./data"})
    assert config_differences(mine, same) == ([], [])


def test_a_reproducibility_check_names_the_code_and_cpu_that_differ(tmp_path):
    from agents_free_training.scaling import provenance_differences

    for name, commit, cpu in (("mine", "7223b549", "AMD EPYC"), ("theirs", "7a612f6e", "Intel Xeon"),
                              ("twin", "7223b549", "AMD EPYC")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps({"git_commit": commit, "machine": {"cpu": cpu}}))
    assert provenance_differences(tmp_path / "mine", tmp_path / "theirs") == [
        "code 7a612f6 there, 7223b54 here", "CPU 'Intel Xeon' there, 'AMD EPYC' here"]
    assert provenance_differences(tmp_path / "mine", tmp_path / "twin") == []


def _tree(root: Path) -> dict:
    return {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(root.rglob("*"))}


def test_the_plan_says_where_each_run_stands_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    study = ["scaling", "--axis", "samples", "--cells", "visual-circular", "--out", "st", *TINY]
    assert main([*study, "--budgets", "2"]) == 0
    runs = tmp_path / "st" / "runs"
    trained = runs / "simb-visual-circular-p1-bias-batch-steps-2-tiny-s0"
    # A run killed after its step-2 checkpoint (a copy of the trained run's, which is at step 2).
    (runs / "simb-visual-circular-p1-bias-batch-steps-3-tiny-s0").mkdir()
    shutil.copy(trained / "checkpoint.pt", runs / "simb-visual-circular-p1-bias-batch-steps-3-tiny-s0")
    # A damaged checkpoint: training would refuse it in one line; the plan counts that run from the start.
    (runs / "simb-visual-circular-p1-bias-batch-steps-5-tiny-s0").mkdir()
    (runs / "simb-visual-circular-p1-bias-batch-steps-5-tiny-s0" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    # A run another process holds (its job's lock, as a study process holds it while it trains the run).
    held = tmp_path / "st" / "jobs" / "simb-visual-circular-p1-bias-batch-steps-4-tiny-s0"
    held.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from envs.dir_lock import DirLock; "
                               "DirLock(sys.argv[1], 'training').acquire(); print('held', flush=True); time.sleep(60)",
                               str(held)], env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _tree(tmp_path / "st")
        capsys.readouterr()
        assert main([*study, "--budgets", "2,3,4,5", "--plan"]) == 0
        out = capsys.readouterr().out
        assert _tree(tmp_path / "st") == before  # nothing written, no lock file made, no FLOP cache updated
    finally:
        holder.kill()
        holder.wait()
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert lines["simb-visual-circular-p1-bias-batch-steps-2-tiny-s0"].endswith("finished")
    assert lines["simb-visual-circular-p1-bias-batch-steps-3-tiny-s0"].endswith(
        "resumes from its step-2 checkpoint, 1 steps left")
    assert lines["simb-visual-circular-p1-bias-batch-steps-4-tiny-s0"].endswith("running elsewhere, 4 steps left")
    assert lines["simb-visual-circular-p1-bias-batch-steps-5-tiny-s0"].endswith("to train, 5 steps left")
    assert "4 runs: 1 finished, 1 resumable, 1 running elsewhere, 1 to train; 10 steps left in 3" in out, out
    assert "hours of training left, one run at a time" in out and "this study's 1 own run sustained" in out
    # Once the holder is gone the run is one to train; a --runs run of the same config would be copied in.
    capsys.readouterr()
    assert main(["scaling", "--axis", "samples", "--cells", "visual-circular", "--out", "fresh", "--budgets", "2,4",
                 "--runs", str(runs), "--plan", *TINY]) == 0
    out = capsys.readouterr().out
    assert "given: ../st/runs/simb-visual-circular-p1-bias-batch-steps-2-tiny-s0" in out
    assert "2 runs: 1 given, 1 to train; 4 steps left in 1" in out
    # a study that has trained nothing estimates from the given runs (it said "no measured rate")
    assert "hours of training left" in out and "the 1 given run with a training time sustained" in out, out
    assert not (tmp_path / "fresh").exists()
    capsys.readouterr()
    assert main(["scaling", "--axis", "samples", "--cells", "visual-circular", "--out", "fresh", "--budgets", "2,4",
                 "--plan", *TINY]) == 0
    assert "no run trained here yet, and no given run with a training time" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--plan", "--report-only"], "--plan with --report-only: give one"),
    (["--plan"], "--plan without --cells: give the cells to plan"),
])
def test_a_plan_asked_wrongly_is_one_line(extra, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["scaling", "--axis", "samples", *extra, *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_the_scaling_plot_keeps_every_label_inside_the_picture(tmp_path):
    """The title ran past the picture's left edge once the legend took the right-hand side (seen in a committed PNG)."""
    from agents_free_training.plots import scaling_figure
    rows = [{"cell": f"simb-{cell}-p1-bias", "preset": "simb", "protocol": "cpu-sweep", "N": n,
             "P1_by_seed": [p, p * 1.1], "P1_constant": 150.7}
            for cell, base in (("visual-circular", 60.0), ("fixed_random-circular", 62.0), ("random-circular", 130.0))
            for n, p in ((12800, base), (32000, base * 0.7), (128000, base * 0.5))]
    fits = {"simb-visual-circular-p1-bias": {"c": 1.0, "a": 5e4, "b": 0.7,
                                             "band": {"N": [12800, 2e7], "lo": [50.0, 0.1], "hi": [70.0, 9.0]}}}
    fig = scaling_figure("samples", rows, fits, "samples seen (steps x batch)", target=2e7)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # as saving lays it out
    renderer = canvas.get_renderer()
    box = fig.bbox
    ax = fig.axes[0]
    texts = [ax.title, *ax.get_legend().get_texts(), ax.xaxis.label, ax.yaxis.label]
    for text in texts:
        extent = text.get_window_extent(renderer)
        assert box.x0 <= extent.x0 and extent.x1 <= box.x1 and box.y0 <= extent.y0 and extent.y1 <= box.y1, \
            (text.get_text()[:60], extent, box)
    assert [t.get_text() for t in ax.get_legend().get_texts()][:3] == [
        "visual x circular: c=1.0, b=0.70", "fixed_random x circular (no fit: < 3 points)",
        "random x circular (no fit: < 3 points)"]  # cells first, named by input and padding


def test_a_fit_the_report_does_not_quote_is_not_extrapolated_in_the_picture():
    """The report withholds a flagged fit's extrapolation; the plot drew it to 20 M samples all the same."""
    from agents_free_training.plots import scaling_figure
    rows = [{"cell": "simb-visual-circular-p1-bias", "preset": "simb", "protocol": "cpu-sweep", "N": n,
             "P1_by_seed": [p], "P1_constant": 150.7} for n, p in ((12800, 65.0), (32000, 34.0), (128000, 8.0))]
    band = {"N": [12800, 128000, 2e6, 2e7], "lo": [60.0, 7.0, 1.0, 0.1], "hi": [70.0, 9.0, 8.0, 8.0]}
    fit = {"c": 0.0, "a": 4e5, "b": 0.9, "band": band}
    for quotable in (True, False):
        ax = scaling_figure("samples", rows, {"simb-visual-circular-p1-bias": {**fit, "quotable": quotable}},
                            "samples", target=2e7).axes[0]
        right = max(x for line in ax.get_lines() if line.get_label() != "target: 20 M samples (published)"
                    for x in line.get_xdata())
        shaded = max(p[0] for c in ax.collections for path in c.get_paths() for p in path.vertices)
        assert (right, shaded) == ((2e7, 2e7) if quotable else (128000, 128000)), (quotable, right, shaded)
        label = ax.get_legend().get_texts()[0].get_text()
        assert label.endswith("(not extrapolated: see report)") != quotable, label
        assert ("c=" in label) == quotable, label  # nor is its floor written in the legend


def test_a_fit_far_from_its_points_is_not_drawn_and_the_means_are_joined_instead():
    """SimB-Border's visual x zeros at 400, 1,000 and 2,000 steps (29.4, 26.9, 6.2) sits 31 % (rms) from its best
    law: the picture drew that law, a line missing the last point by a factor of 2.5, with its band."""
    from matplotlib.collections import PolyCollection

    from agents_free_training.plots import scaling_figure
    rows = [{"cell": "simb-border-visual-zeros-p1-bias", "preset": "simb-border", "protocol": "cpu-sweep", "N": n,
             "P1_by_seed": seeds, "P1_constant": 127.1}
            for n, seeds in ((12800, [29.3, 29.5]), (32000, [26.8, 26.9]), (64000, [6.2]))]
    fit = {"c": 0.0, "a": 1951.3, "b": 0.437, "quotable": False,
           "band": {"N": [12800, 64000, 2e7], "lo": [28.0, 14.0, 1.0], "hi": [33.0, 16.0, 2.0]}}
    for rms, poor in ((0.31, True), (0.05, False)):
        ax = scaling_figure("samples", rows, {"simb-border-visual-zeros-p1-bias": {**fit, "relative_rms": rms}},
                            "samples", target=2e7).axes[0]
        cell_lines = [line for line in ax.get_lines() if line.get_label().startswith("visual x zeros")]
        assert len(cell_lines) == 1, [line.get_label() for line in ax.get_lines()]
        label = cell_lines[0].get_label()
        assert ("poor fit, not drawn" in label) == poor, label
        ys = list(cell_lines[0].get_ydata())
        bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
        if poor:  # through the point means, and no band; the title names no fit or band
            assert ys == pytest.approx([29.4, 26.85, 6.2]) and not bands, ys
            assert "bootstrap band" not in ax.get_title() and "point means joined" in ax.get_title(), ax.get_title()
        else:  # the law over the points
            assert ys[-1] == pytest.approx(1951.3 * 64000 ** -0.437) and bands
            assert "bootstrap band" in ax.get_title() and "joined" not in ax.get_title(), ax.get_title()


def test_the_ball_class_curve_draws_each_cell_with_two_split_points_and_nothing_else(tmp_path):
    """A panel per ball class with a line per cell through the seeds' mean ratio at each N, ticks at the points' N;
    no picture (and no file) until some cell has the split at two points."""
    from agents_free_training.plots import by_ball_curve, by_ball_curve_figure

    def row(cell, n, ratios):
        split = {name: {"share": share, "P1": 100.0 * sum(ratios) / len(ratios), "P1_constant": 100.0,
                        "ratio_by_seed": ratios} for name, share in (("contact", 0.3), ("free", 0.2), ("rest", 0.5))}
        return {"cell": f"simb-border-{cell}-p1-bias", "preset": "simb-border", "N": n, "P1_by_ball": split}
    one = [row("visual-zeros", 32000, [0.5, 0.6]), {"cell": "simb-border-visual-zeros-p1-bias", "N": 12800}]
    assert by_ball_curve_figure(one, "samples", "t") is None
    assert by_ball_curve(one, tmp_path / "c.png", "samples", "t") is None and not (tmp_path / "c.png").exists()
    rows = one + [row("visual-zeros", 64000, [0.3, 0.4]), row("fixed_random-zeros", 32000, [0.55])]
    fig = by_ball_curve_figure(rows, "samples", "t")
    contact = fig.axes[0]
    assert [a.get_title() for a in fig.axes] == ["contact balls (30 % of (window, ball) pairs)",
                                                 "free balls (20 % of (window, ball) pairs)",
                                                 "rest balls (50 % of (window, ball) pairs)"]
    (line,) = [ln for ln in contact.get_lines() if ln.get_label() == "visual x zeros"]
    assert list(line.get_xdata()) == [32000, 64000] and list(line.get_ydata()) == pytest.approx([0.55, 0.35])
    assert not [ln for ln in contact.get_lines() if ln.get_label() == "fixed_random x zeros"]  # one point: no line
    assert [t.get_text() for t in contact.get_xticklabels()] == ["32k", "64k"]
    assert by_ball_curve(rows, tmp_path / "c.png", "samples", "t") == tmp_path / "c.png"
    assert (tmp_path / "c.png").stat().st_size > 0


def given_run(study: Path, cfg, p1: float, split: bool, eval_time_s: float = 40.0, fingerprint: str = "aaa") -> Path:
    """A finished run as the trainer and evaluator leave it (config and results, no training)."""
    run = study / "runs" / run_name(cfg)
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": to_dict(cfg), "machine": {"cpu": "CPU A"}}))
    (run / "metrics.jsonl").write_text('{"step": 1, "loss": 0.5}\n')
    ev = {"P1": p1, "P2": 110.0, "P1_constant": 150.7, "P2_constant": 160.0, "fails_to_encode_position": False,
          "verdict": "learns", "eval_time_s": eval_time_s,
          "test_dataset": {"dir": "simb-test", "generator_fingerprint": fingerprint}}
    if split:
        ev["P1_by_ball"] = {k: {"share": 1 / 3, "P1": p1, "P1_constant": 150.7} for k in ("contact", "free", "rest")}
    (run / "results.json").write_text(json.dumps({"eval": ev}))
    return run


def test_an_adopted_run_is_adopted_again_from_a_run_with_the_same_numbers_and_the_split_by_ball(tmp_path,
                                                                                                  monkeypatch):
    """A study that adopted a run evaluated without P1 by ball class kept that copy when the same checkpoint,
    evaluated again with the split, was given later: its ball-class curve stopped short. Now such a copy is swapped
    for the richer one, but only when every other eval number is the same to the bit, and never a run it trained."""
    from agents_free_training import scaling as scaling_mod
    monkeypatch.setattr(scaling_mod, "write_scaling_report", lambda *a, **k: tmp_path / "report.md")
    base = {"protocol": "tiny", "data_root": "data", "threads": 1}
    plan = scaling_plan("samples", tmp_path / "st", [0], base, ["visual-circular"], budgets=[3])
    cfg = plan.jobs[0][2].cfg
    there = resolve_config({**to_dict(cfg), "threads": 2})  # ran elsewhere: an execution field differs
    plain = given_run(tmp_path / "plain", there, 8.180195465683937, split=False)
    split = given_run(tmp_path / "split", there, 8.180195465683937, split=True, eval_time_s=50.0, fingerprint="bbb")
    off = given_run(tmp_path / "off", there, 8.180195465683938, split=True)  # another number: another evaluation
    mine = tmp_path / "st" / "runs" / plain.name

    def adopted_from(study: Path) -> str:
        return json.loads((study / "runs" / plain.name / "adopted.json").read_text())["from"]

    def outcomes(study: Path, runs: list[Path]) -> list[str]:
        plan = scaling_plan("samples", study, [0], base, ["visual-circular"], budgets=[3])
        summary = scaling_mod.run_scaling(plan, study, [r.parent for r in runs], train=False, progress=False)
        return [o.status for o in summary.outcomes]

    assert outcomes(tmp_path / "st", [plain]) == ["adopted"] and adopted_from(tmp_path / "st") == "../plain/runs/" \
        + plain.name
    assert outcomes(tmp_path / "st", [plain, off]) == ["done before"]  # P1 differs in its last digit: kept
    assert outcomes(tmp_path / "st", [plain, split]) == ["adopted"]
    assert adopted_from(tmp_path / "st") == f"../split/runs/{plain.name}"
    assert json.loads((mine / "results.json").read_text())["eval"]["P1_by_ball"]
    assert sorted(p.name for p in mine.parent.iterdir()) == [plain.name]  # no staging or replaced copy left
    assert outcomes(tmp_path / "st", [plain, split]) == ["done before"]  # once
    # A fresh study given both takes the one with the split, wherever it stands in the list.
    assert outcomes(tmp_path / "fresh", [plain, split]) == ["adopted"]
    assert adopted_from(tmp_path / "fresh") == f"../split/runs/{plain.name}"
    # A run the study trained itself (no adopted.json) is never replaced.
    (tmp_path / "fresh" / "runs" / plain.name / "adopted.json").unlink()
    (tmp_path / "fresh" / "runs" / plain.name / "results.json").write_text((plain / "results.json").read_text())
    assert outcomes(tmp_path / "fresh", [split]) == ["done before"]
    # Killed between the two renames: the run is gone, the replaced copy hidden; the next call adopts it again.
    os.rename(mine, mine.parent / f".replaced-{plain.name}")
    assert outcomes(tmp_path / "st", [plain, split]) == ["adopted"]
    assert sorted(p.name for p in mine.parent.iterdir()) == [plain.name]


def test_a_call_naming_one_cell_reports_every_cell_the_study_has(tmp_path):
    """The report was drawn from the cells a call named alone: adopting one cell's run, or training one cell, into a
    study of five rewrote its report.md and summary.json with that cell's rows only."""
    from agents_free_training.scaling import write_scaling_report
    base = {"protocol": "tiny", "data_root": "data", "threads": 1}
    for cell, p1 in (("random-circular", 140.0), ("visual-circular", 60.0)):
        cfg = scaling_plan("samples", tmp_path, [0], base, [cell], budgets=[3]).jobs[0][2].cfg
        given_run(tmp_path, cfg, p1, split=False)
    write_scaling_report("samples", tmp_path, select_scaling_cells("simb", ["random-circular"]))
    summary = json.loads((tmp_path / "summary.json").read_text())
    both = ["simb-visual-circular-p1-bias", "simb-random-circular-p1-bias"]  # the preset's order
    assert summary["cells"] == both and [p["cell"] for p in summary["points"]] == both, summary["cells"]
    # A cell named that has no run yet is listed too (the report says it has no points).
    write_scaling_report("samples", tmp_path, select_scaling_cells("simb", ["random-zeros"]))
    assert json.loads((tmp_path / "summary.json").read_text())["cells"] == [
        "simb-visual-circular-p1-bias", "simb-random-zeros-p1-bias", "simb-random-circular-p1-bias"]


def test_the_plan_rate_from_given_runs_counts_few_models(tmp_path, monkeypatch):
    """A plan with no run of its own estimates from the given runs' rate. It counted the FLOPs of every given run's
    model (22 models behind the width study's plan: minutes); now it uses the models a cache already counts, else
    the first RATE_MODELS models."""
    from agents_free_training import scaling

    counted = []
    monkeypatch.setattr(scaling, "_model_counts", {})
    monkeypatch.setattr(scaling, "parameter_count", lambda cfg: 1)
    monkeypatch.setattr(scaling, "eval_window_flops", lambda cfg: 1.0)
    monkeypatch.setattr(scaling, "train_sample_flops", lambda cfg: counted.append(cfg.model.padding_mode) or 1e9)
    modes = ["zeros", "circular", "reflect", "replicate", "zeros", "circular"]
    cfgs = [resolve_config({"protocol": "tiny", "model": {"padding_mode": m}, "steps": 10, "batch_size": 2})
            for m in modes]
    runs = [scaling.GivenRun(tmp_path / "study" / "runs" / f"r{k}", c, {"train_wall_time_s": 2.0})
            for k, c in enumerate(cfgs)]
    monkeypatch.setattr(scaling, "given_runs", lambda dirs: runs)
    rate, n = scaling.given_training_rate(["anything"])
    assert sorted(counted) == ["circular", "reflect", "zeros"] and n == 5, (counted, n)  # replicate's run left out
    assert rate == pytest.approx(10 * 2 * 1e9 / 2.0)
    # a model its scaling study's cache counts is used without counting anything
    counted.clear()
    monkeypatch.setattr(scaling, "_model_counts", {})
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / scaling.FLOP_COUNTS).write_text(json.dumps({scaling._counts_key(cfgs[3]): [1, 3e9, 1.0]}))
    rate, n = scaling.given_training_rate(["anything"])
    assert counted == [] and n == 1 and rate == pytest.approx(10 * 2 * 3e9 / 2.0)
