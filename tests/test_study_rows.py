"""A study cell's row over several seeds: a seed whose evaluation overflowed has no P1 to average, so the mean is
over the others and the table and plot say how many overflowed; seeds that disagree on the verdict are named."""

from __future__ import annotations

import errno
import json
import math
import re
import shutil
from pathlib import Path

import pytest
from matplotlib.figure import Figure

from agents_free_training.cli_choices import EXPERIMENTS
from agents_free_training.errors import StudyError
from agents_free_training.plots import study_figure
from agents_free_training.run_config import resolve_config, to_dict
from agents_free_training.study import (collect, experiment_cells, select_cells, summarise_seeds, table_markdown,
                                        write_report)


def result(p1: float, verdict: str, constant: float = 150.7) -> dict:
    return {"P1": p1, "P2": 2 * p1, "P1_constant": constant, "P2_constant": 2 * constant, "verdict": verdict,
            "fails_to_encode_position": verdict != "learns", "nonfinite_grad_steps": 0}


def row(seeds: list[int], evals: list[dict], col: str = "zeros") -> dict:
    return {"cell": f"simb-ones-{col}-p1-bias", "row": "ones", "col": col, **summarise_seeds(seeds, evals)}


def test_one_overflowed_seed_does_not_become_the_cells_mean():
    """The mean over seeds leaves out an overflowed seed's P1 (~1e20, finite): with it, a cell whose other seeds learn
    would read ~3e19 in summary.json and be drawn as a bar that flattens the plot."""
    r = row([0, 1, 2], [result(65.0, "learns"), result(2.6e20, "eval overflow"), result(67.0, "learns")])
    assert r["P1"] == 66.0 and math.isclose(r["P1_std"], math.sqrt(2.0))
    assert r["P2"] == 132.0
    assert r["read_seeds"] == [0, 2] and r["overflowed_seeds"] == [1]
    cell = table_markdown([r], "P1").splitlines()[-1]
    assert "66.0 ± 1.4" in cell and "1/3 seeds eval overflow" in cell, cell
    ax = study_figure("E1", [r]).axes[0]
    assert ax.get_ylim()[1] < 1000, ax.get_ylim()
    assert "1/3 eval overflow" in ax.get_xticklabels()[0].get_text()


def test_every_seed_overflowed_still_reads_as_eval_overflow():
    r = row([0, 1], [result(2.6e20, "eval overflow"), result(math.nan, "eval overflow")])
    assert r["read_seeds"] == [] and r["overflowed_seeds"] == [0, 1]
    assert "eval overflow ✗ (2/2 seeds)" in table_markdown([r], "P1")
    ax = study_figure("E1", [r]).axes[0]
    assert [t.get_text() for t in ax.texts] == ["eval overflow ✗"] and ax.get_ylim()[1] < 1000


def test_seeds_that_disagree_on_the_verdict_are_named():
    """A cell that learns at one seed and fails at another names the seeds: a plain mean would hide the split."""
    r = row([0, 1], [result(65.0, "learns"), result(149.0, "fails")])
    cell = table_markdown([r], "P1").splitlines()[-1]
    assert "107.0 ± 59.4" in cell and "1/2 seeds fail" in cell and "✗" not in cell, cell
    every = row([0, 1], [result(148.0, "fails"), result(149.0, "fails")])
    assert table_markdown([every], "P1").splitlines()[-1].endswith("148.5 ± 0.7 ✗ |")


def test_one_seed_reads_as_before():
    assert table_markdown([row([0], [result(65.25, "learns")])], "P1").splitlines()[-1] == "| ones | 65.2 |"
    assert table_markdown([row([0], [result(140.0, "fails")])], "P1").splitlines()[-1] == "| ones | 140.0 ✗ |"
    assert table_markdown([row([0], [result(1e20, "eval overflow")])], "P1").splitlines()[-1] == \
        "| ones | eval overflow ✗ |"
    empty = row([], [])
    assert empty["P1"] is None and table_markdown([empty], "P1").splitlines()[-1] == "| ones | – |"


def test_two_runs_of_one_seed_in_a_cell_are_refused(tmp_path):
    """Two runs of one seed in a cell (one copied in under another folder name) are refused, not averaged as if they
    were two seeds."""
    cfg = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones"}})
    for name in ("run-s0", "run-copied-s1"):
        run = tmp_path / "runs" / name
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": result(65.0, "learns")}))
    with pytest.raises(StudyError, match=r"cell simb-ones-zeros-p1-bias has several runs of seed 0 "
                                         r"\(run-copied-s1, run-s0\)"):
        collect("E1", tmp_path)


def test_the_report_names_the_machines_its_runs_trained_on(tmp_path):
    """A study moved from one machine to another mid-way: its table mixed two CPUs' rounding without saying so."""
    for k, (col, cpu) in enumerate((("zeros", "Xeon X"), ("reflect", "EPYC Y"), ("replicate", "EPYC Y"))):
        cfg = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones", "padding_mode": col}})
        run = tmp_path / "runs" / f"run-{k}"
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg), "machine": {"cpu": cpu}}))
        (run / "results.json").write_text(json.dumps({"eval": result(65.0 + k, "learns")}))
    report = write_report("E1", tmp_path).read_text()
    assert "Trained on: EPYC Y (2 runs); Xeon X (1 run) (different rounding: comparable as runs, not bit for bit)." \
        in report, report


def test_the_report_shows_each_seeds_p1_once_there_are_several_seeds(tmp_path):
    """A mean ± std hides which seed sits where and which seeds a cell has so far (a cell with one seed and a cell
    with two printed alike); the per-seed table names them."""
    values = {("zeros", 0): (65.0, "learns"), ("zeros", 1): (138.0, "fails"), ("reflect", 0): (2.6e20, "eval overflow"),
              ("reflect", 1): (66.0, "learns"), ("replicate", 0): (67.5, "learns")}
    for (col, seed), (p1, verdict) in values.items():
        cfg = resolve_config({"protocol": "tiny", "seed": seed,
                              "model": {"hourglass_input": "ones", "padding_mode": col}})
        run = tmp_path / "runs" / f"{col}-s{seed}"
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": result(p1, verdict)}))
    report = write_report("E1", tmp_path).read_text()
    per_seed = report.split("## P1 at each seed")[1]
    ones = next(line for line in per_seed.splitlines() if line.startswith("| ones |"))
    assert ones == "| ones | s0 65.0, s1 138.0 ✗ | s0 overflow, s1 66.0 | s0 67.5 | – |", ones
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert next(r for r in rows if r["col"] == "zeros" and r["row"] == "ones")["P1_by_seed"] == [65.0, 138.0]
    for run in (tmp_path / "runs").glob("*-s1"):  # one seed: the per-seed table would repeat the P1 table
        for f in run.iterdir():
            f.unlink()
        run.rmdir()
    assert "## P1 at each seed" not in write_report("E1", tmp_path).read_text()


def test_cells_that_each_ran_once_at_different_seeds_are_not_called_a_mean_over_seeds(tmp_path):
    """A follow-up folder (E4 by ball: one cell at seed 1, another at seed 0): its report said "mean ± std over
    seeds" and its plot "seed 0, 1", as if each bar were a mean of two seeds."""
    from agents_free_training.plots import study_figure
    for col, seed in (("zeros", 1), ("reflect", 0)):
        cfg = resolve_config({"protocol": "tiny", "seed": seed,
                              "model": {"hourglass_input": "ones", "padding_mode": col}})
        run = tmp_path / "runs" / f"{col}-s{seed}"
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": result(65.0, "learns")}))
    report = write_report("E1", tmp_path).read_text()
    assert report.startswith("# E1: P1 and P2 (1000 x squared centre error), one run per cell\n"), report[:120]
    rows = json.loads((tmp_path / "summary.json").read_text())
    title = study_figure("E1", rows).axes[0].get_title()
    assert "(one run per cell, at seed 0 or 1;" in title, title
    cfg = resolve_config({"protocol": "tiny", "seed": 0, "model": {"hourglass_input": "ones", "padding_mode": "zeros"}})
    run = tmp_path / "runs" / "zeros-s0"  # a second seed in one cell: a spread again
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
    (run / "results.json").write_text(json.dumps({"eval": result(66.0, "learns")}))
    assert "mean ± std over seeds\n" in write_report("E1", tmp_path).read_text()
    rows = [r for r in json.loads((tmp_path / "summary.json").read_text()) if r["col"] == "reflect"]
    assert "(seed 0;" in study_figure("E1", rows).axes[0].get_title()


def test_the_report_says_which_settings_outside_the_grid_its_runs_used(tmp_path):
    """A study's report names the settings outside the grid its runs used (exact numerics, another random reading,
    precise statistics), so it does not read like the default study's."""
    cells = (("zeros", {"norm_numerics": "exact"}, 0), ("reflect", {"norm_numerics": "exact"}, 50),
             ("replicate", {"random_share": "sample", "random_dist": "uniform", "padding_scope": "backbone"}, 0))
    for col, knobs, precise in cells:
        cfg = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "random", "padding_mode": col, **knobs}})
        run = tmp_path / "runs" / col
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": {**result(65.0, "learns"), "precise_bn_batches": precise}}))
    report = write_report("E1", tmp_path).read_text()
    assert ("Settings: precision fp32; numerics exact (2 runs), native (1 run); random_share frame (2 runs), sample "
            "(1 run); random_dist normal (2 runs), uniform (1 run); padding scope hourglass (2 runs), backbone (1 run); "
            "eval BatchNorm statistics running (2 runs), precise over 50 batches (1 run).") in report, report
    for col in ("reflect", "replicate"):
        for f in (tmp_path / "runs" / col).iterdir():
            f.unlink()
    assert ("Settings: precision fp32; numerics exact; random_share frame; random_dist normal; padding scope hourglass; "
            "eval BatchNorm statistics running.") in write_report("E1", tmp_path).read_text()


def test_a_full_disk_mid_rebuild_keeps_the_old_report_summary_and_plot_whole(tmp_path, monkeypatch):
    """report.md, summary.json and the plot are written atomically: a kill or a full disk mid-rebuild leaves the old
    files whole, never half a file (a truncated table, unreadable JSON)."""
    def add_run(col: str, p1: float) -> None:
        cfg = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones", "padding_mode": col}})
        run = tmp_path / "runs" / col
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": result(p1, "learns")}))

    add_run("zeros", 65.0)
    real_write_text, real_savefig = Path.write_text, Figure.savefig

    def half_then_full_disk(kind: str, victim: str):
        def write_text(self, text, *args, **kwargs):
            if self.name.startswith(victim):
                real_write_text(self, text[: len(text) // 2], *args, **kwargs)
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_write_text(self, text, *args, **kwargs)

        def savefig(self, fname, *args, **kwargs):
            real_savefig(self, fname, *args, **kwargs)
            Path(fname).write_bytes(Path(fname).read_bytes()[:100])
            raise OSError(errno.ENOSPC, "No space left on device")
        return ("write_text", write_text) if kind == "text" else ("savefig", savefig)

    for victim, owner in (("report.md", Path), ("summary.json", Path), ("E1_P1.png", Figure)):
        shutil.rmtree(tmp_path / "runs" / "reflect", ignore_errors=True)
        write_report("E1", tmp_path)
        before = (tmp_path / victim).read_bytes()
        add_run("reflect", 70.0)  # the next rebuild would change all three files
        with monkeypatch.context() as patch:
            attr, fake = half_then_full_disk("text" if owner is Path else "png", victim)
            patch.setattr(owner, attr, fake)
            with pytest.raises(OSError, match="No space left"):
                write_report("E1", tmp_path)
        assert (tmp_path / victim).read_bytes() == before, victim
        assert not list(tmp_path.glob("*.tmp")), victim
    write_report("E1", tmp_path)  # the disk has room again: the rebuild goes through
    assert "70.0" in (tmp_path / "report.md").read_text()


def write_e4_runs(study: Path, p1s: dict[str, float], constants: dict[str, float]) -> None:
    """Finished E4 runs at seed 0 for the named cells (cell -> P1), each evaluated against its preset's constant."""
    from agents_free_training.study import experiment_cells
    for cell in experiment_cells("E4"):
        if cell.name not in p1s:
            continue
        cfg = cell.config({"protocol": "tiny"}, 0)
        run = study / "runs" / cell.name
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
        (run / "results.json").write_text(json.dumps({"eval": result(p1s[cell.name], "learns", constants[cfg.preset])}))


def constant_segments(ax) -> dict[float, tuple[float, float]]:
    """The plot's constant-predictor lines: P1 -> (first x, last x)."""
    return {round(float(seg[0][1]), 1): (float(seg[0][0]), float(seg[1][0]))
            for c in ax.collections if c.get_label().startswith("constant predictor") for seg in c.get_segments()}


def test_e4_names_each_presets_own_constant_predictor_in_report_and_plot(tmp_path):
    """E4 and E5 train on two presets whose test sets differ, so the report and the plot give each preset its own
    constant predictor: one mean of both would be a number of neither test set."""
    from agents_free_training.study import experiment_cells
    constants = {"simb-border": 140.0, "simb-split": 129.3}
    write_e4_runs(tmp_path, {c.name: 30.0 for c in experiment_cells("E4")}, constants)
    report = write_report("E4", tmp_path).read_text()
    assert ("Constant predictor on each test set (a cell's verdict is against its own): simb-border P1 140.0; "
            "simb-split P1 129.3.") in report, report
    assert "on this test set" not in report
    ax = study_figure("E4", json.loads((tmp_path / "summary.json").read_text())).axes[0]
    assert constant_segments(ax) == {140.0: (-0.45, 2.45), 129.3: (2.55, 5.45)}  # each over its preset's three bars
    assert not [line for line in ax.lines if line.get_label() == "constant predictor"]  # no line at their mean


def test_e4s_legend_stays_clear_of_the_constant_lines():
    """With these P1s and constants the legend, top right, stays clear of the dashed constant lines: the axis leaves
    room above the tallest constant for the legend's lines."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    rows = [{"cell": f"{d}-{i}", "row": d, "col": i, "dataset": d, **summarise_seeds([0], [result(p1, "learns", c)])}
            for d, i, p1, c in (("simb-border", "visual", 29.3, 127.1), ("simb-split", "zeros", 37.9, 129.3),
                                ("simb-split", "fixed_random", 25.4, 129.3))]
    ax = study_figure("E4", rows).axes[0]
    canvas = FigureCanvasAgg(ax.figure)
    canvas.draw()
    legend = ax.get_legend().get_window_extent(canvas.get_renderer())
    for y, (x0, x1) in constant_segments(ax).items():
        (left, height), (right, _) = ax.transData.transform([(x0, y), (x1, y)])
        assert height < legend.y0 or right < legend.x0 or left > legend.x1, (y, legend)


def test_e1_keeps_one_constant_predictor_line_and_sentence(tmp_path):
    cfg = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "visual", "padding_mode": "zeros"}})
    run = tmp_path / "runs" / "run-0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": to_dict(cfg)}))
    (run / "results.json").write_text(json.dumps({"eval": result(65.0, "learns")}))
    assert "Constant predictor on this test set: P1 150.7." in write_report("E1", tmp_path).read_text()


def test_the_report_splits_p1_by_ball_class_for_runs_evaluated_with_it(tmp_path):
    """Runs evaluated with the class split get one table line each (P1, its ratio to the constant on the same balls,
    the share); runs evaluated before it existed, and overflowed ones, get none, and a study of only those no section."""
    write_e4_runs(tmp_path, {"simb-border-visual-zeros-p1-bias": 29.3, "simb-border-zeros-zeros-p1-bias": 31.0,
                             "simb-split-visual-zeros-p1-bias": 26.0}, {"simb-border": 127.1, "simb-split": 129.3})
    assert "P1 by ball class" not in write_report("E4", tmp_path).read_text()
    assert not (tmp_path / "E4_P1_by_ball.png").exists()
    split = {"contact": {"share": 0.25, "P1": 60.0, "P1_constant": 120.0},
             "free": {"share": 0.5, "P1": 20.0, "P1_constant": 160.0},
             "rest": {"share": 0.25, "P1": 1.0, "P1_constant": 100.0}}
    for name, extra in (("simb-border-visual-zeros-p1-bias", {"P1_by_ball": split}),
                        ("simb-split-visual-zeros-p1-bias", {"P1_by_ball": split, "verdict": "eval overflow"})):
        results = tmp_path / "runs" / name / "results.json"
        contents = json.loads(results.read_text())
        contents["eval"].update(extra)
        results.write_text(json.dumps(contents))
    report = write_report("E4", tmp_path).read_text()
    assert "## P1 by ball class (steps 1-20)" in report
    assert "| simb-border-visual-zeros-p1-bias | 0 | 60.0 (0.50; 25 %) | 20.0 (0.12; 50 %) | 1.0 (0.01; 25 %) |" in report
    assert "| simb-split-visual" not in report and "| simb-border-zeros" not in report
    # and its picture: one group of class bars per run shown in the table, linked under it
    assert "![P1 by ball class](E4_P1_by_ball.png)" in report.split("## P1 by ball class")[1].split("## ")[0]
    assert (tmp_path / "E4_P1_by_ball.png").read_bytes().startswith(b"\x89PNG")


def test_the_by_ball_picture_draws_each_class_as_its_ratio_to_the_constant_and_marks_an_empty_class(tmp_path, monkeypatch):
    """A class with no balls (P1 None: no run rests in a window) is written as 'none', not drawn as a zero bar
    (a zero ratio would read as a perfect prediction)."""
    from agents_free_training.plots import by_ball_plot
    by = {"contact": {"share": 0.4, "P1": 60.0, "P1_constant": 120.0},
          "free": {"share": 0.6, "P1": 20.0, "P1_constant": 160.0},
          "rest": {"share": 0.0, "P1": None, "P1_constant": None}}
    from matplotlib.figure import Figure
    drawn, real = {}, Figure.savefig

    def keep(fig, *args, **kwargs):  # the figure as saved, to read its bars
        drawn["ax"] = fig.axes[0]
        return real(fig, *args, **kwargs)
    monkeypatch.setattr(Figure, "savefig", keep)
    assert by_ball_plot([("visual\nzeros\ns0", by)], tmp_path / "p.png", "E1") == tmp_path / "p.png"
    ax = drawn["ax"]
    heights = [p.get_height() for p in ax.patches]
    assert heights[:2] == [0.5, 0.125] and math.isnan(heights[2]), heights
    assert [t.get_text() for t in ax.texts] == ["0.50\n40%", "0.12\n60%", "none"]
    assert by_ball_plot([], tmp_path / "q.png", "E1") is None and not (tmp_path / "q.png").exists()


def test_a_ratio_near_one_is_written_on_an_opaque_patch_above_the_constants_line(tmp_path, monkeypatch):
    """A class at 0.99 of the constant had its label drawn across the dashed line at 1.0, unreadable: each label
    sits on a white patch drawn over the line."""
    from matplotlib.colors import to_rgba
    from matplotlib.figure import Figure
    from agents_free_training.plots import by_ball_plot
    near = json.loads(json.dumps(GOOD_SPLIT))
    near["contact"]["P1"] = 0.99 * near["contact"]["P1_constant"]
    drawn, real = {}, Figure.savefig

    def keep(fig, *args, **kwargs):
        drawn["ax"] = fig.axes[0]
        return real(fig, *args, **kwargs)
    monkeypatch.setattr(Figure, "savefig", keep)
    by_ball_plot([("a", near)], tmp_path / "p.png", "E4")
    ax = drawn["ax"]
    line = next(x for x in ax.get_lines() if x.get_label() == "constant predictor on the same balls")
    label = next(t for t in ax.texts if t.get_text().startswith("0.99"))
    patch = label.get_bbox_patch()
    assert patch is not None and to_rgba(patch.get_facecolor()) == (1.0, 1.0, 1.0, 1.0)
    assert label.get_zorder() > line.get_zorder()


def test_the_plot_shows_each_seeds_p1_where_a_cells_seeds_disagree():
    """Where a cell's seeds disagree, each seed's P1 is a dot on its bar (one above the axis a triangle at the axis
    top; an overflowed seed has none): a bar at the mean, cut by the axis, would not show that one seed learns."""
    rows = [{"cell": f"simb-border-{i}", "row": "simb-border", "col": i, "dataset": "simb-border",
             **summarise_seeds([0, 1], [result(a, va, 127.1), result(b, vb, 127.1)])}
            for i, (a, va), (b, vb) in (("visual", (29.3, "learns"), (29.5, "learns")),
                                        ("zeros", (29.7, "learns"), (1583.7, "fails")),
                                        ("ones", (31.0, "learns"), (3e20, "eval overflow")))]
    ax = study_figure("E4", rows).axes[0]
    points = {c.get_label(): sorted(map(tuple, c.get_offsets().tolist())) for c in ax.collections
              if c.get_label().startswith("one seed")}
    top = ax.get_ylim()[1]
    assert points["one seed's P1"] == [(0.0, 29.3), (0.0, 29.5), (1.0, 29.7), (2.0, 31.0)], points
    assert points["one seed's P1, above the axis"] == [(1.0, pytest.approx(0.995 * top))], points


def test_two_writers_of_one_file_at_once_each_rename_their_own_temporary(tmp_path):
    """Two writers of one file at once each rename their own temporary: with one shared temporary name, one's rename
    would take the other's file and the other would die with FileNotFoundError. Here the second writer starts and
    finishes while the first is mid-write."""
    from envs.atomic_files import atomic_write, atomic_write_text
    target = tmp_path / "E3_P1.png"

    def first(tmp):
        tmp.write_text("first")
        atomic_write_text(target, "second")  # another process's whole write, inside this one's

    atomic_write(target, first)
    assert target.read_text() == "first"  # the last rename wins, and neither writer failed
    assert not list(tmp_path.glob("*.tmp"))


GOOD_SPLIT = {"contact": {"share": 0.25, "P1": 60.0, "P1_constant": 120.0},
              "free": {"share": 0.75, "P1": 20.0, "P1_constant": 160.0},
              "rest": {"share": 0.0, "P1": None, "P1_constant": None}}


@pytest.mark.parametrize("damage, named", [
    (lambda e: e.pop("P1"), "eval has no 'P1'"),
    (lambda e: e.update(P2="12.5"), "eval['P2'] is '12.5', not a number"),
    (lambda e: e.update(P1_constant=True), "eval['P1_constant'] is True, not a number"),
    (lambda e: e.update(verdict="fine"), "eval['verdict'] is 'fine'; allowed: 'learns', 'fails', 'eval overflow'"),
    (lambda e: (e.pop("verdict"), e.pop("fails_to_encode_position")), "neither a 'verdict' nor"),
    (lambda e: e["P1_by_ball"].pop("rest"), "eval['P1_by_ball'] has no class 'rest' (classes: contact, free, rest)"),
    (lambda e: e.update(P1_by_ball=[1, 2]), "eval['P1_by_ball'] is a list, not an object"),
    (lambda e: e["P1_by_ball"]["free"].pop("share"), "eval['P1_by_ball']['free']['share'] is 'missing'"),
    (lambda e: e["P1_by_ball"]["contact"].update(P1_constant=None), "has one of P1 and P1_constant and not the other"),
])
def test_a_damaged_results_file_is_named_with_what_is_wrong_not_a_traceback(tmp_path, damage, named):
    """A hand-edited or half-restored results.json (a P1_by_ball short of a class, a key gone, a number turned into
    a string) ended the report in a KeyError or TypeError that named neither the run nor the key."""
    write_e4_runs(tmp_path, {"simb-border-visual-zeros-p1-bias": 29.3, "simb-split-visual-zeros-p1-bias": 26.0},
                  {"simb-border": 127.1, "simb-split": 129.3})
    runs = sorted((tmp_path / "runs").iterdir())
    for run in runs:
        results = run / "results.json"
        contents = json.loads(results.read_text())
        contents["eval"]["P1_by_ball"] = json.loads(json.dumps(GOOD_SPLIT))
        results.write_text(json.dumps(contents))
    assert "## P1 by ball class" in write_report("E4", tmp_path).read_text()  # undamaged (an empty class too): read
    contents = json.loads((runs[1] / "results.json").read_text())
    damage(contents["eval"])
    (runs[1] / "results.json").write_text(json.dumps(contents))
    with pytest.raises(StudyError) as caught:
        write_report("E4", tmp_path)
    message = str(caught.value)
    assert str(runs[1] / "results.json") in message and "damaged results file" in message, message
    assert named in message, message


def test_a_class_far_worse_than_the_constant_is_cut_at_the_top_and_marked_not_lost_off_the_axes(tmp_path, monkeypatch):
    """The axis stopped at 1.25: a run worse than the constant on a class (an untrained one, 1.9 or 8e17 times) drew
    a bar cut without a word and its label off the axes (matplotlib: 'Tight layout not applied')."""
    import warnings
    from matplotlib.figure import Figure
    from agents_free_training import plots
    from agents_free_training.plots import by_ball_plot
    good = json.loads(json.dumps(GOOD_SPLIT))
    worse = json.loads(json.dumps(GOOD_SPLIT))
    worse["free"]["P1"] = 300.0  # 1.875 x the constant: drawn whole, the axis reaching past it
    diverged = json.loads(json.dumps(GOOD_SPLIT))
    diverged["contact"]["P1"] = 1e20
    drawn, real = {}, Figure.savefig

    def keep(fig, *args, **kwargs):
        drawn["ax"] = fig.axes[0]
        return real(fig, *args, **kwargs)
    monkeypatch.setattr(Figure, "savefig", keep)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        by_ball_plot([("a", good), ("b", worse)], tmp_path / "p.png", "E1")
        ax = drawn["ax"]
        assert [p.get_height() for p in ax.patches][3] == 1.875 and ax.get_ylim()[1] > 1.875 + 0.2
        by_ball_plot([("a", good), ("b", worse), ("c", diverged)], tmp_path / "q.png", "E1")
    ax = drawn["ax"]
    heights = [p.get_height() for p in ax.patches]
    top = plots.BY_BALL_TOP
    assert heights[2] == top and ax.get_ylim()[1] == top, heights  # contact bars: a, b, c
    assert "8.33e+17\n(cut)\n25%" in [t.get_text() for t in ax.texts]
    assert all(t.get_position()[1] <= top for t in ax.texts)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_the_report_shows_each_cells_name_as_cells_takes_it(tmp_path, experiment):
    """The grids label cells by row and column only, so a reader could not tell which name to give --cells to rerun
    one: the names table puts each name where the grids put the cell, and --cells takes every name shown."""
    report = write_report(experiment, tmp_path).read_text()
    names = report.split("## Cell names")[1].split("\n## ")[0]
    shown = re.findall(r"`([^`]+)`", names.split("\n\n", 2)[2])
    assert shown == [c.name for c in experiment_cells(experiment)]
    assert [c.name for c in select_cells(experiment, shown)] == shown
    grid = [line for line in names.splitlines() if line.startswith("| ")]
    p1 = [line for line in report.split("## P1 (steps 1-20)")[1].split("\n## ")[0].splitlines() if line.startswith("| ")]
    assert [line.split(" | ")[0] for line in grid] == [line.split(" | ")[0] for line in p1]  # same rows, same order
    assert grid[0] == p1[0]  # same columns
