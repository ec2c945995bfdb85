"""results/README.md's generated parts (agents_free_training.findings) equal what the committed files give, its index
lists every results folder, and every relative link of the three READMEs resolves."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agents_free_training import findings

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


def test_every_committed_table_and_the_index_are_what_the_files_give():
    text = (RESULTS / "README.md").read_text()
    _, changed = findings.rewrite(text, findings.regions(RESULTS))
    assert not changed, (f"results/README.md regions {changed} differ from the committed files: run "
                         f"`python -m agents_free_training.findings`")


def test_the_index_lists_every_folder_under_results():
    index = findings.index(RESULTS)
    listed = set(re.findall(r"\]\(([^)]+)/\)", index))
    for path in RESULTS.rglob("*"):
        if path.is_file() and path.parent != RESULTS:
            rel = path.relative_to(RESULTS).as_posix()
            assert any(rel.startswith(folder + "/") for folder in listed), f"{rel}: in no folder of the index"
    assert {f.relative_to(RESULTS).as_posix() for f in findings.study_folders(RESULTS)} == listed


def test_a_folder_without_files_is_no_result(tmp_path):
    """scaling_streams.sh makes a study's empty runs/ folder before the study runs: the index listed it, so this
    checkout's README differed from a clone's (git keeps no empty folder) and test_findings failed here alone."""
    (tmp_path / "E1" / "default").mkdir(parents=True)
    (tmp_path / "E1" / "default" / "report.md").write_text("# E1\n")
    (tmp_path / "scaling" / "simb-scenes" / "runs").mkdir(parents=True)
    (tmp_path / "empty").mkdir()
    assert [f.relative_to(tmp_path).as_posix() for f in findings.study_folders(tmp_path)] == ["E1/default"]


def test_a_region_the_readme_lacks_or_names_wrongly_is_an_error_and_a_stale_one_is_rewritten():
    text = "prose\n<!-- begin a -->\nold\n<!-- end a -->\nmore prose\n"
    new, changed = findings.rewrite(text, {"a": "| new |"})
    assert changed == ["a"] and new == "prose\n<!-- begin a -->\n| new |\n<!-- end a -->\nmore prose\n"
    assert findings.rewrite(new, {"a": "| new |"}) == (new, [])
    with pytest.raises(SystemExit, match="missing"):
        findings.rewrite(text, {"a": "x", "b": "y"})
    with pytest.raises(SystemExit, match="unknown"):
        findings.rewrite(text, {})


def test_a_new_variant_folder_is_indexed_with_its_status(tmp_path):
    run = tmp_path / "E1" / "exact-shift-1e-2" / "runs" / "r-s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text('{"config": {"seed": 0}, "argv": ["simb", "study", "--experiment", "E1"]}')
    (tmp_path / "E1" / "exact-shift-1e-2" / "NOTE.md").write_text("# E1 with shifted norms\n")
    index = findings.index(tmp_path)
    assert "[`E1/exact-shift-1e-2/`](E1/exact-shift-1e-2/) | E1 with shifted norms |" in index
    # A run still training is never committed: counting it would make a working tree's index differ from a clone's.
    assert "no runs evaluated yet" in index and "simb study" not in index
    (run / "results.json").write_text("{}")
    index = findings.index(tmp_path)
    assert "1 run evaluated" in index and "`simb study --experiment E1 --seeds 0 --out results/E1/exact-shift-1e-2`" in index


def test_the_symmetry_summary_counts_each_seed_of_the_constant_cells_by_padding(tmp_path):
    """Zeros and ones cells only, each seed counted once, zero padding apart from the other three; an overflowed seed
    has no P1 to range over, and a folder not started reads '–'."""
    import json

    def row(inp, mode, p1s, verdicts):
        return {"row": inp, "col": mode, "seeds": list(range(len(p1s))), "P1_by_seed": p1s, "verdicts": verdicts}
    folder = tmp_path / "E1" / "exact-shift-1e-2-precise-bn"
    folder.mkdir(parents=True)
    folder.joinpath("summary.json").write_text(json.dumps([
        row("zeros", "zeros", [64.9, 65.5], ["learns", "learns"]),
        row("ones", "zeros", [140.0], ["fails"]),
        row("ones", "reflect", [113.1, 1e9], ["learns", "eval overflow"]),
        row("visual", "zeros", [10.0], ["learns"]),  # not a constant input: left out
    ]))
    table = findings.symmetry_summary(tmp_path, [
        ("exact numerics, shift 0.01", "precise", "E1", {"hourglass": "exact-shift-1e-2-precise-bn",
                                                         "backbone": "not-run-yet"})])
    assert table.splitlines()[-1] == ("| E1 | exact numerics, shift 0.01 | precise | 2/3 learn, 64.9-140.0 | "
                                      "1/2 learn, 113.1, 1 overflow | – | – |"), table


def test_the_overview_figure_draws_from_the_committed_summaries(tmp_path):
    path = findings.draw_overview(RESULTS, tmp_path / "overview.png")
    assert path.stat().st_size > 10_000


LINK = re.compile(r"(?<!\!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def anchors(markdown: str) -> set[str]:
    """GitHub's heading ids: lower case, punctuation but hyphens and underscores dropped, spaces to hyphens."""
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.+)$", markdown, re.M)}


@pytest.mark.parametrize("readme", ["README.md", "results/README.md", "benchmarks/README.md"])
def test_every_relative_link_resolves(readme):
    path = ROOT / readme
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code blocks hold no links
    broken = []
    for m in LINK.finditer(text):
        target = m.group(1) or m.group(2)
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text()):
            broken.append(target)
    assert not broken, f"{readme}: {broken}"


def test_the_scaling_reading_says_how_each_verdict_moves_and_quotes_only_fits_that_carry(tmp_path):
    """One line per cell with two budgets or more: the verdicts by budget, the point means, the fall per doubling at
    the last point, the contact balls' ratio where split, and the fit's floor and P1 at 20 M samples only when the fit
    is quotable (else its flags and no floor)."""
    import json

    def point(cell, steps, p1, verdict, contact=None):
        p = {"cell": cell, "steps": steps, "P1": p1, "P1_constant": 150.0, "verdicts": [verdict, verdict]}
        if contact is not None:
            p["P1_by_ball"] = {"contact": {"P1": contact * 160.0, "P1_constant": 160.0, "share": 0.4}}
        return p
    quoted = {"quotable": True, "flags": [], "fitted_decades": 1.0, "verdict_line": 135.0,
              "c": 95.8, "c_interval": {"median": 96.0, "lo": 90.0, "hi": 99.0},
              "P1_target": {"fit": 96.1, "median": 96.5, "lo": 90.5, "hi": 99.5}}
    poor = dict(quoted, quotable=False, flags=["poor fit: the point means sit 11 % (rms) from it"])
    folder = tmp_path / "scaling" / "s"
    folder.mkdir(parents=True)
    folder.joinpath("summary.json").write_text(json.dumps({
        "axis": "samples", "cells": ["simb-random-circular-p1-bias", "simb-visual-circular-p1-bias", "simb-visual-zeros-p1-bias",
                  "simb-one-p1-bias"],
        "points": [point("simb-random-circular-p1-bias", 400, 138.0, "fails"),
                   point("simb-random-circular-p1-bias", 1000, 110.0, "learns", contact=0.9),
                   point("simb-random-circular-p1-bias", 4000, 99.0, "learns", contact=0.8),
                   point("simb-visual-circular-p1-bias", 1000, 40.0, "learns"),
                   point("simb-visual-circular-p1-bias", 2000, 20.0, "learns"),
                   point("simb-visual-zeros-p1-bias", 1000, 40.0, "learns"),
                   point("simb-visual-zeros-p1-bias", 2000, 44.0, "fails"),
                   point("simb-one-p1-bias", 400, 60.0, "learns")],
        "fits": {"simb-random-circular-p1-bias": quoted, "simb-visual-circular-p1-bias": poor}}))
    lines = findings.scaling_reading(tmp_path, "scaling/s").splitlines()
    assert len(lines) == 3, lines  # the one-point cell has no line
    rc, vc, vz = lines
    assert rc.startswith("- **random x circular** fails at 400 steps, learns from 1,000 steps on; point means 138.0, "
                         "110.0, 99.0 at 400 to 4,000 steps (constant predictor 150.0); falling 5 % per doubling"), rc
    assert "contact balls at 0.90, 0.80 of the constant's error on them at 1,000 and 4,000 steps" in rc, rc
    assert rc.endswith("Fitted floor 96.0 [90.0, 99.0] (bootstrap median and 90 % interval; fit 95.8; 0.64 of the "
                       "constant predictor) over 1.0 decade of samples; P1 at the published 20 M samples 96.5 "
                       "[90.5, 99.5] (fit 96.1), below the verdict line (135.0)."), rc
    assert vc.startswith("- **visual x circular** learns at every budget") and "falling 50 % per doubling" in vc, vc
    assert vc.endswith("Fit not quoted: poor fit: the point means sit 11 % (rms) from it.") and "floor" not in vc, vc
    # a point worse than the one before reads as rising, not as falling by a negative share; a cell learning at one
    # budget and failing at a later one lists its verdicts by budget
    assert vz.startswith("- **visual x zeros** verdicts by budget: 1,000 learns/learns, 2,000 fails/fails; ") and \
        "rising 10 % per doubling" in vz and vz.endswith("No fit yet (fewer than three points)."), vz
    (folder / "summary.json").write_text(json.dumps({"axis": "scenes", "cells": [], "points": [], "fits": {}}))
    with pytest.raises(ValueError, match="a scenes axis study; scaling_reading reads the samples axis only"):
        findings.scaling_reading(tmp_path, "scaling/s")


def test_the_scaling_contrast_says_which_cell_reads_lower_at_every_seed_only_when_the_ranges_part(tmp_path):
    """SimB-Border's question (does visual pull ahead?) read seed by seed at each budget both cells have two seeds:
    lower at every seed, or overlapping; the contact balls' ratio the same way where both were split."""
    import json

    def point(cell, steps, p1s, contact=None):
        p = {"cell": cell, "steps": steps, "P1_by_seed": p1s}
        if contact is not None:
            p["P1_by_ball"] = {"contact": {"ratio_by_seed": contact}}
        return p
    v, f = "simb-border-visual-zeros-p1-bias", "simb-border-fixed_random-zeros-p1-bias"
    folder = tmp_path / "scaling" / "b"
    folder.mkdir(parents=True)
    folder.joinpath("summary.json").write_text(json.dumps({"axis": "samples", "points": [
        point(v, 400, [29.3, 29.5]), point(f, 400, [29.4, 28.5, 30.0]),
        point(v, 1000, [26.8, 26.9], [0.501, 0.508]), point(f, 1000, [24.5, 24.3], [0.46, 0.464]),
        point(v, 2000, [20.0, 21.0]), point(f, 2000, [22.0])]}))  # one seed of fixed_random: not compared
    line = findings.scaling_contrast(tmp_path, "scaling/b", v, f)
    assert line == ("- **visual x zeros against fixed_random x zeros**, seed by seed: at 400 steps (2 and 3 seeds) "
                    "their seeds' ranges overlap (P1 29.3-29.5 against 28.5-30.0); at 1,000 steps (2 seeds each) "
                    "fixed_random x zeros reads lower at every seed (P1 26.8-26.9 against 24.3-24.5; contact balls "
                    "0.50-0.51 against 0.46 of the constant's error, fixed_random x zeros lower at every seed)."), line
    assert findings.scaling_contrast(tmp_path, "scaling/b", v, "simb-border-visual-circular-p1-bias").endswith(
        "no budget with two seeds of each yet.")


def test_a_cell_is_named_by_its_input_and_padding_mode_whatever_its_preset():
    """findings' name for a cell removed "simb-border-" and "simb-" alone: a SimB-Split cell read "split x visual-zeros"."""
    from agents_free_training.study_tables import cell_words
    assert [cell_words(f"{p}-fixed_random-circular-p1-bias") for p in ("simb", "simb-border", "simb-split")] == \
        ["fixed_random x circular"] * 3
    assert cell_words("simb-split-visual-zeros-p1-bias", "\n") == "visual\nzeros"
    assert cell_words("simb-visual-zeros-p1-nobias") == "visual x zeros-p1-nobias"  # only the published bias is implied


def test_the_scenes_and_width_readings_set_each_point_against_the_published_one(tmp_path):
    """Item 4's "what live scenes change against 1,000 videos", from summary.json: each point's P1 and verdicts, its
    change against the published point and whether the seeds part; a study not run yet says so."""
    import json

    def point(label, p1s, **kw):
        return {"cell": "simb-visual-zeros-p1-bias", "point": label, "steps": 4000, "P1": sum(p1s) / len(p1s),
                "P1_by_seed": p1s, "verdicts": ["learns"] * len(p1s), "P1_constant": 150.7, "source": "dataset",
                "train_videos": 1000, "parameters": 1208996, "seeds": list(range(len(p1s))), **kw}
    folder = tmp_path / "scaling" / "scenes"
    folder.mkdir(parents=True)
    assert findings.scaling_points_reading(tmp_path, "scaling/scenes") == "(not run yet)"
    assert findings.if_run(findings.scaling, tmp_path, "scaling/scenes") == "(not run yet)"
    folder.joinpath("summary.json").write_text(json.dumps({"axis": "scenes", "cells": ["simb-visual-zeros-p1-bias"],
        "points": [point("100", [90.0, 95.0], train_videos=100), point("1000", [60.0, 61.0]),
                   point("env", [50.0, 52.0], source="env", train_videos=8),
                   point("10000", [60.5, 70.0], train_videos=10000)]}))
    line = findings.scaling_points_reading(tmp_path, "scaling/scenes")
    assert line == ("- **visual x zeros** at 4,000 steps, 2 seeds a point: P1 92.5 [90.0-95.0] (100 videos, "
                    "learns/learns), 60.5 [60.0-61.0] (1,000 videos, learns/learns), 51.0 [50.0-52.0] (live scenes, "
                    "learns/learns), 65.2 [60.5-70.0] (10,000 videos, learns/learns) (constant predictor 150.7); "
                    "against 1,000 videos: 100 videos +53 % (higher at every seed), live scenes -16 % (lower at "
                    "every seed), 10,000 videos +8 % (seeds overlap)."), line
    assert findings.scaling(tmp_path, "scaling/scenes").splitlines()[0] == \
        "| cell | 100 videos | 1,000 videos | live scenes | 10,000 videos |"
    (folder / "summary.json").write_text(json.dumps({"axis": "width", "cells": ["simb-visual-zeros-p1-bias"],
        "points": [point("0.5", [70.0], parameters=300000), point("1", [60.0])]}))
    line = findings.scaling_points_reading(tmp_path, "scaling/scenes")
    assert line == ("- **visual x zeros** at 4,000 steps, 1 seed a point: P1 70.0 (0.5x width, 0.30 M parameters, "
                    "learns), 60.0 (1x width, 1.21 M parameters, learns) (constant predictor 150.7); against 1x "
                    "width: 0.5x width +17 %."), line
    (folder / "summary.json").write_text(json.dumps({"axis": "samples", "cells": [], "points": []}))
    with pytest.raises(ValueError, match="scaling_points_reading reads the scenes and width axes"):
        findings.scaling_points_reading(tmp_path, "scaling/scenes")
