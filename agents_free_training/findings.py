"""results/README.md's generated parts, from the committed files alone: one table per question (from summary.json and
curve.json), the index of every folder under results/, and the study figure (E1 and E2 grids by P1 / constant).

    python -m agents_free_training.findings            # rewrite the marked regions and draw the figure
    python -m agents_free_training.findings --check    # exit 1 naming each region that differs from what it writes

Each generated region sits between `<!-- begin NAME -->` and `<!-- end NAME -->`; everything outside them is prose,
edited by hand. Import-light (no torch): it reads JSON and Markdown, and imports matplotlib only to draw.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from pathlib import Path

from envs.atomic_files import atomic_write

from .study_tables import cell_text, cell_words, constant_by_dataset, seeds_text, table_markdown

RESULTS = Path(__file__).resolve().parents[1] / "results"
README = "README.md"
FIGURE = "study_overview.png"
INPUTS = ("visual", "zeros", "ones", "fixed_random", "random")
MODES = ("zeros", "reflect", "replicate", "circular")


def summary(root: Path, folder: str) -> list[dict]:
    """The summary.json rows of results/<folder> (study.collect's rows)."""
    return json.loads((root / folder / "summary.json").read_text())


def summary_if_any(root: Path, folder: str) -> list[dict]:
    """summary(), or no rows for a variant still running its first cell (no summary.json yet)."""
    return summary(root, folder) if (root / folder / "summary.json").exists() else []


def grid(root: Path, folder: str, key: str = "P1") -> str:
    """The folder's own grid, as its report prints it (mean ± std over seeds, ✗ for a failing cell)."""
    return table_markdown(summary(root, folder), key)


def variants(root: Path, experiment: str, names: list[str], inputs: tuple[str, ...], label: str = "",
             only: tuple[tuple[str, str], ...] = ()) -> str:
    """One row per cell (input x padding) of `inputs` (or only the (input, padding) cells in `only`), one column per
    variant folder of the experiment: each seed's P1 (sN: seed N; ✗ that seed fails; – not run). Seeds, not means:
    variants ran different seeds."""
    # A variant still running has no summary.json yet: its column reads – until its first cell is reported.
    by_variant = {v: {(r["row"], r["col"]): r for r in summary_if_any(root, f"{experiment}/{v}")} for v in names}
    lines = [f"| {label or experiment} cell | " + " | ".join(f"`{v}`" for v in names) + " |",
             "|---" * (len(names) + 1) + "|"]
    for i in inputs:
        for m in MODES:
            if only and (i, m) not in only:
                continue
            cells = [seeds_text(by_variant[v][(i, m)]) if (i, m) in by_variant[v] else "–" for v in names]
            lines.append(f"| {i} x {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def curve(root: Path, folders: list[str]) -> str:
    """The learning curve's points (curve.json of each folder): P1, verdict and ratio to the constant, by steps."""
    rows = [dict(r, seed=int(r["run"].rsplit("-s", 1)[1])) for f in folders
            for r in json.loads((root / f / "curve.json").read_text())]
    steps = sorted({r["steps"] for r in rows})
    keys = sorted({(r["cell"], r["seed"]) for r in rows})
    by = {(r["cell"], r["seed"], r["steps"]): r for r in rows}
    lines = ["| cell | seed | " + " | ".join(f"{s:,} steps" for s in steps) + " |", "|---" * (len(steps) + 2) + "|"]
    for cell, seed in keys:
        parts = [f"{r['P1']:.1f} ({r['verdict']}, {r['P1'] / r['P1_constant']:.2f})" if r else "–"
                 for r in (by.get((cell, seed, s)) for s in steps)]
        lines.append(f"| {cell} | {seed} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def cross_machine(root: Path, experiment: str, check: str) -> str:
    """Each cell the cross-machine folder retrained, beside the same run in the experiment's default folder."""
    theirs = {(r["row"], r["col"]): r for r in summary(root, f"{experiment}/{check}") if r["seeds"]}
    mine = {(r["row"], r["col"]): r for r in summary(root, f"{experiment}/default")}
    lines = [f"| {experiment} cell | `default` (its seeds) | `{check}` |", "|---|---|---|"]
    lines += [f"| {i} x {m} | {seeds_text(mine[(i, m)])} | {seeds_text(r)} |" for (i, m), r in theirs.items()]
    return "\n".join(lines)


POINT_WORDS = {"scenes": lambda p: "live scenes" if p["source"] == "env" else f"{p['train_videos']:,} videos",
               "width": lambda p: f"{p['point']}x width"}
"""How a table or reading names a point of the scenes and width axes."""
PUBLISHED_POINT = {"scenes": "1000", "width": "1"}
"""The point each other point is read against: the published 1,000-video set, the published width."""


def scaling(root: Path, folder: str) -> str:
    """A scaling study's points: each seed's P1 at each budget (or point of another axis), from its summary.json.
    The fits are in the reading below the table (scaling_reading)."""
    study = json.loads((root / folder / "summary.json").read_text())
    points = sorted({p["steps"] for p in study["points"]}) if study["axis"] == "samples" else \
        list(dict.fromkeys(p["point"] for p in study["points"]))
    key = "steps" if study["axis"] == "samples" else "point"
    by = {(p["cell"], p[key]): p for p in study["points"]}
    first = {p[key]: p for p in study["points"]}  # a point's name on the other axes: its first row's
    head = [f"{v:,} steps" if key == "steps" else POINT_WORDS[study["axis"]](first[v]) for v in points]
    lines = ["| cell | " + " | ".join(head) + " |", "|---" * (len(points) + 1) + "|"]
    for cell in study["cells"]:
        parts = [seeds_text(by[(cell, v)]) if (cell, v) in by else "–" for v in points]
        lines.append(f"| {cell_words(cell)} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def _steps_range(steps: list[int]) -> str:
    return f"{steps[0]:,} steps" if len(steps) == 1 else f"{steps[0]:,} to {steps[-1]:,} steps"


def _steps_list(steps: list[int]) -> str:
    words = [f"{s:,}" for s in steps]
    return (", ".join(words[:-1]) + " and " if len(words) > 1 else "") + words[-1] + " steps"


def scaling_reading(root: Path, folder: str) -> str:
    """A samples-axis study's reading, one line per cell with two budgets or more, from its summary.json: how the
    verdict moves, the point means, what the last doubling of samples took off, the split by ball class where it was
    evaluated (the contact balls' P1 over their constant's), and the fit's floor and P1 at the published budget with
    their 90 % intervals, or why the fit is not quoted. Generated, so the prose around it never goes stale as points
    land."""
    study = json.loads((root / folder / "summary.json").read_text())
    if study["axis"] != "samples":  # budgets, falls per doubling and 20 M samples mean nothing on the other axes
        raise ValueError(f"{folder}: a {study['axis']} axis study; scaling_reading reads the samples axis only")
    lines = []
    for cell in study["cells"]:
        pts = sorted((p for p in study["points"] if p["cell"] == cell and p.get("P1") is not None),
                     key=lambda p: p["steps"])
        if len(pts) < 2:
            continue
        name = cell_words(cell)
        steps = [p["steps"] for p in pts]
        fails = [p["steps"] for p in pts if all(v == "fails" for v in p["verdicts"])]
        learns = [p["steps"] for p in pts if all(v == "learns" for v in p["verdicts"])]
        if learns == steps:
            verdict = "learns at every budget"
        elif fails == steps:
            verdict = "fails at every budget"
        elif fails and learns and max(fails) < min(learns) and len(fails) + len(learns) == len(steps):
            verdict = f"fails at {_steps_range(fails)}, learns from {min(learns):,} steps on"
        else:
            verdict = "verdicts by budget: " + ", ".join(f"{p['steps']:,} {'/'.join(p['verdicts'])}" for p in pts)
        text = (f"- **{name}** {verdict}; point means " + ", ".join(f"{p['P1']:.1f}" for p in pts) +
                f" at {_steps_range(steps)} (constant predictor {pts[-1]['P1_constant']:.1f})")
        if steps[-1] >= 2 * steps[-2]:
            per_doubling = 1 - (pts[-1]["P1"] / pts[-2]["P1"]) ** (1 / math.log2(steps[-1] / steps[-2]))
            text += (f"; {'falling' if per_doubling >= 0 else 'rising'} {100 * abs(per_doubling):.0f} % per doubling "
                     f"of samples at the last point")
        split = [p for p in pts if (p.get("P1_by_ball") or {}).get("contact", {}).get("P1") is not None]
        if split:
            text += "; contact balls at " + ", ".join(
                f"{p['P1_by_ball']['contact']['P1'] / p['P1_by_ball']['contact']['P1_constant']:.2f}"
                for p in split) + f" of the constant's error on them at {_steps_list([p['steps'] for p in split])}"
        fit = study["fits"].get(cell, {})
        if fit.get("fit", True) is None or not fit.get("c_interval"):
            text += ". No fit yet (fewer than three points)"
        elif fit.get("quotable"):
            c, t, d = fit["c_interval"], fit["P1_target"], fit["fitted_decades"]
            # the bootstrap's median and interval, and the least-squares fit's own value (the one the plot draws
            # and labels): quoting the median alone read as a different number from the plot's
            text += (f". Fitted floor {c['median']:.1f} [{c['lo']:.1f}, {c['hi']:.1f}] (bootstrap median and 90 % "
                     f"interval; fit {fit['c']:.1f}; {c['median'] / pts[-1]['P1_constant']:.2f} of the constant "
                     f"predictor) over {d:.1f} decade{'' if round(d, 1) == 1 else 's'} of samples; P1 at the "
                     f"published 20 M samples {t['median']:.1f} [{t['lo']:.1f}, {t['hi']:.1f}] (fit {t['fit']:.1f}), "
                     f"{'below' if t['hi'] <= fit['verdict_line'] else 'above'} the verdict line "
                     f"({fit['verdict_line']:.1f})")
        else:  # the floor of a fit that cannot carry it is not quoted either
            text += ". Fit not quoted: " + "; ".join(fit["flags"])
        lines.append(text + ".")
    return "\n".join(lines) or "(no cell has two budgets yet)"


def scaling_points_reading(root: Path, folder: str) -> str:
    """A scenes- or width-axis study's reading, one line per cell, from its summary.json (or "(not run yet)"): P1 at
    each point with its seeds' range and verdicts, each point's change against the published point (1,000 videos;
    1x width) with whether the seeds part, and the contact balls' ratio where split. These axes hold three or four
    points at one budget, so no fit is read out of them."""
    path = root / folder / "summary.json"
    if not path.exists():
        return "(not run yet)"
    study = json.loads(path.read_text())
    axis = study["axis"]
    if axis not in POINT_WORDS:
        raise ValueError(f"{folder}: a {axis} axis study; scaling_points_reading reads the scenes and width axes")
    words = POINT_WORDS[axis]
    lines = []
    for cell in study["cells"]:
        pts = [p for p in study["points"] if p["cell"] == cell and p.get("P1") is not None]
        if not pts:
            continue
        seeds = sorted({len(p["P1_by_seed"]) for p in pts})
        text = (f"- **{cell_words(cell)}** at {_steps_list(sorted({p['steps'] for p in pts}))}, "
                f"{' or '.join(map(str, seeds))} seed{'' if seeds == [1] else 's'} a point: P1 " + ", ".join(
                    f"{p['P1']:.1f}" + (f" [{_span(p['P1_by_seed'], 1)}]" if len(p["P1_by_seed"]) > 1 else "")
                    + f" ({words(p)}{_parameters(p) if axis == 'width' else ''}, {'/'.join(p['verdicts'])})"
                    for p in pts)
                + f" (constant predictor {pts[0]['P1_constant']:.1f})")
        ref = next((p for p in pts if p["point"] == PUBLISHED_POINT[axis]), None)
        others = [p for p in pts if p is not ref]
        if ref and others:
            def against(p: dict) -> str:
                change = f"{words(p)} {100 * (p['P1'] / ref['P1'] - 1):+.0f} %"
                if min(len(p["P1_by_seed"]), len(ref["P1_by_seed"])) < 2:
                    return change
                order = _seed_order(p["P1_by_seed"], ref["P1_by_seed"])
                return change + {-1: " (lower at every seed)", 1: " (higher at every seed)"}.get(order,
                                                                                             " (seeds overlap)")
            text += f"; against {words(ref)}: " + ", ".join(against(p) for p in others)
        split = [p for p in pts if ((p.get("P1_by_ball") or {}).get("contact") or {}).get("P1") is not None]
        if split:
            text += "; contact balls at " + ", ".join(
                f"{p['P1_by_ball']['contact']['P1'] / p['P1_by_ball']['contact']['P1_constant']:.2f} ({words(p)})"
                for p in split) + " of the constant's error on them"
        lines.append(text + ".")
    return "\n".join(lines) or "(no point has a reading yet)"


def _parameters(p: dict) -> str:
    return f", {p['parameters'] / 1e6:.2f} M parameters"


def if_run(make, root: Path, folder: str) -> str:
    """make(root, folder), or "(not run yet)" while the study has no summary.json."""
    return make(root, folder) if (root / folder / "summary.json").exists() else "(not run yet)"


def _span(values: list[float], digits: int) -> str:
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return lo if lo == hi else f"{lo}-{hi}"


def _seed_order(a: list[float], b: list[float]) -> int:
    """-1: every reading of a below every one of b; 1: the other way; 0: the seeds' ranges overlap."""
    return -1 if max(a) < min(b) else 1 if max(b) < min(a) else 0


def scaling_contrast(root: Path, folder: str, first: str, second: str) -> str:
    """One line comparing two cells of a samples-axis study seed by seed, at each budget where both have two seeds or
    more: which reads lower at every seed, or that their seeds' ranges overlap, on P1 and on the contact balls' P1
    over their constant's where both were split. Two seeds apart is a weak claim: the line says how many there are."""
    study = json.loads((root / folder / "summary.json").read_text())
    by = {(p["cell"], p["steps"]): p for p in study["points"] if len(p.get("P1_by_seed") or []) >= 2}
    names = {first: cell_words(first), second: cell_words(second)}
    parts = []
    for steps in sorted({s for c, s in by if c == first} & {s for c, s in by if c == second}):
        a, b = by[first, steps], by[second, steps]
        order = _seed_order(a["P1_by_seed"], b["P1_by_seed"])
        lower = {-1: names[first], 1: names[second]}.get(order)
        n = len(a["P1_by_seed"]), len(b["P1_by_seed"])
        text = (f"at {steps:,} steps ({f'{n[0]} seeds each' if n[0] == n[1] else f'{n[0]} and {n[1]} seeds'}) "
                + (f"{lower} reads lower at every seed" if lower else "their seeds' ranges overlap")
                + f" (P1 {_span(a['P1_by_seed'], 1)} against {_span(b['P1_by_seed'], 1)}")
        ratios = [((p.get("P1_by_ball") or {}).get("contact") or {}).get("ratio_by_seed") or [] for p in (a, b)]
        if all(len(r) >= 2 for r in ratios):
            order = _seed_order(*ratios)
            text += (f"; contact balls {_span(ratios[0], 2)} against {_span(ratios[1], 2)} of the constant's error, "
                     + ({-1: f"{names[first]} lower at every seed", 1: f"{names[second]} lower at every seed"}
                        .get(order, "overlapping")))
        parts.append(text + ")")
    if not parts:
        return f"- **{names[first]} against {names[second]}**: no budget with two seeds of each yet."
    return f"- **{names[first]} against {names[second]}**, seed by seed: " + "; ".join(parts) + "."


CONSTANT_INPUTS = ("zeros", "ones")
SYMMETRY_CONDITIONS = [  # (condition, evaluation, experiment, {padding scope: folder})
    ("exact numerics, shift 0 (published)", "precise", "E1", {"hourglass": "exact-precise-bn"}),
    ("exact numerics, shift 0.01", "precise", "E1", {"hourglass": "exact-shift-1e-2-precise-bn",
                                                     "backbone": "backbone-exact-shift-1e-2-precise-bn"}),
    ("exact numerics, shift 0.1", "precise", "E1", {"hourglass": "exact-shift-1e-1-precise-bn"}),
    ("native numerics, shift 0", "precise", "E1", {"hourglass": "precise-bn"}),
    ("native numerics, shift 0", "running", "E1", {"hourglass": "default", "backbone": "backbone"}),
    ("native numerics, shift 0.01", "precise", "E1", {"hourglass": "native-shift-1e-2-precise-bn"}),
    ("native numerics, shift 0.01", "running", "E1", {"hourglass": "native-shift-1e-2"}),
    ("exact numerics, shift 0 (published)", "precise", "E2", {"hourglass": "exact-precise-bn"}),
    ("exact numerics, shift 0.01", "precise", "E2", {"hourglass": "exact-shift-1e-2-precise-bn"}),
    ("native numerics, shift 0", "precise", "E2", {"hourglass": "precise-bn"}),
]


def constant_readings(root: Path, experiment: str, folder: str, zero_padding: bool) -> list[tuple[float, str]]:
    """(P1, verdict) of every seed of the folder's constant-input cells (zeros, ones) whose padding is zeros
    (zero_padding) or one of the others."""
    return [(p1, v) for r in summary_if_any(root, f"{experiment}/{folder}")
            if r["row"] in CONSTANT_INPUTS and (r["col"] == "zeros") == zero_padding
            for p1, v in zip(r["P1_by_seed"], r["verdicts"])]


def readings_text(readings: list[tuple[float, str]]) -> str:
    """'3/4 learn, 64.3-65.7' (and how many overflowed in evaluation); '–' for none."""
    if not readings:
        return "–"
    learn = sum(v == "learns" for _, v in readings)
    finite = [p for p, v in readings if v != "eval overflow" and p is not None]
    text = f"{learn}/{len(readings)} learn"
    if finite:
        lo, hi = min(finite), max(finite)
        text += f", {lo:.1f}" + (f"-{hi:.1f}" if f"{hi:.1f}" != f"{lo:.1f}" else "")
    overflow = len(readings) - len(finite)
    return text + (f", {overflow} overflow" if overflow else "")


def symmetry_summary(root: Path, conditions=SYMMETRY_CONDITIONS) -> str:
    """The constant-input cells (zeros and ones, every seed run) by how the symmetry is broken (numerics and the
    norms' initial shift) x zero padding or another x padding scope: how many learn, and their P1 range."""
    cols = [(scope, zero) for scope in ("hourglass", "backbone") for zero in (True, False)]
    head = [f"{scope} scope, {'zero padding' if zero else 'reflect / replicate / circular'}" for scope, zero in cols]
    lines = ["| experiment | symmetry broken by | BatchNorm statistics | " + " | ".join(head) + " |",
             "|---" * (len(cols) + 3) + "|"]
    for label, stats, experiment, folders in conditions:
        parts = [readings_text(constant_readings(root, experiment, folders[scope], zero)) if scope in folders else "–"
                 for scope, zero in cols]
        lines.append(f"| {experiment} | {label} | {stats} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


TABLES = {
    "E1": lambda root: grid(root, "E1/default"),
    "E2": lambda root: grid(root, "E2/default"),
    "E3": lambda root: grid(root, "E3/default"),
    "E4": lambda root: grid(root, "E4/default"),
    "E5": lambda root: grid(root, "E5/default"),
    "numerics-E1": lambda root: variants(root, "E1", ["default", "precise-bn", "exact", "exact-precise-bn"],
                                         ("zeros", "ones")),
    "numerics-E2": lambda root: variants(root, "E2", ["default", "precise-bn", "exact", "exact-precise-bn"],
                                         ("zeros", "ones")),
    "symmetry-E1": lambda root: variants(root, "E1", ["exact-precise-bn", "exact-shift-1e-2", "exact-shift-1e-2-precise-bn",
                                                      "backbone-exact-shift-1e-2", "backbone-exact-shift-1e-2-precise-bn",
                                                      "precise-bn"], ("zeros", "ones")),
    "symmetry-E2": lambda root: variants(root, "E2", ["exact-precise-bn", "exact-shift-1e-2", "exact-shift-1e-2-precise-bn",
                                                      "precise-bn"], ("zeros", "ones")),
    "symmetry-summary": symmetry_summary,
    "symmetry-size": lambda root: variants(root, "E1", ["exact-shift-1e-2-precise-bn", "exact-shift-1e-1",
                                                        "exact-shift-1e-1-precise-bn", "precise-bn",
                                                        "native-shift-1e-2-precise-bn", "default", "native-shift-1e-2"],
                                           ("zeros", "ones")),
    "symmetry-controls": lambda root: variants(root, "E1", ["default", "native-shift-1e-2"], ("visual", "fixed_random"),
                                               only=(("visual", "zeros"), ("fixed_random", "circular"))),
    "random-E1": lambda root: variants(root, "E1", ["default", "random-share-sample", "random-share-batch",
                                                    "random-uniform"], ("random",)),
    "random-E2": lambda root: variants(root, "E2", ["default", "random-share-sample", "random-share-batch",
                                                    "random-uniform"], ("random",)),
    "scope-E1": lambda root: variants(root, "E1", ["default", "backbone"], ("random", "zeros", "ones")),
    "scope-E2": lambda root: variants(root, "E2", ["default", "backbone"], ("random", "zeros", "ones")),
    "budget": lambda root: curve(root, ["curve/default", "curve/s1"]),
    "scaling-samples": lambda root: scaling(root, "scaling/simb-samples"),
    "scaling-samples-reading": lambda root: scaling_reading(root, "scaling/simb-samples"),
    "scaling-border-samples": lambda root: scaling(root, "scaling/simb-border-samples"),
    "scaling-border-samples-reading": lambda root: scaling_reading(root, "scaling/simb-border-samples") + "\n" +
    scaling_contrast(root, "scaling/simb-border-samples", "simb-border-visual-zeros-p1-bias",
                     "simb-border-fixed_random-zeros-p1-bias"),
    "scaling-scenes": lambda root: if_run(scaling, root, "scaling/simb-scenes"),
    "scaling-scenes-reading": lambda root: scaling_points_reading(root, "scaling/simb-scenes"),
    "scaling-width": lambda root: if_run(scaling, root, "scaling/simb-width"),
    "scaling-width-reading": lambda root: scaling_points_reading(root, "scaling/simb-width"),
    "machine": lambda root: cross_machine(root, "E1", "cross-machine") + "\n\n" + cross_machine(root, "E2", "cross-machine"),
}
"""Region name -> the table it holds, written from the committed files under root."""


def study_folders(root: Path) -> list[Path]:
    """Every results/<experiment>/<variant>/ folder, sorted; a folder straight under results/ with files of its
    own (not the rule) is listed too, so the index cannot leave one out. A folder without a file anywhere in it is
    not a result (git keeps no such folder, so a clone has none): left out, as a scaling queue's empty runs/ folder
    made for a study that has not run yet."""
    def holds_files(d: Path) -> bool:
        return any(p.is_file() for p in d.rglob("*"))
    found = []
    for top in sorted(p for p in root.iterdir() if p.is_dir() and holds_files(p)):
        subs = sorted(p for p in top.iterdir() if p.is_dir() and holds_files(p))
        if any(f.is_file() for f in top.iterdir()) or not subs:
            found.append(top)
        else:
            found += subs
    return found


def _first_sentence(text: str, limit: int = 180) -> str:
    """A paragraph's first sentence (to its first full stop or colon), without issue references, cut to limit."""
    text = re.sub(r" \(issue [^)]*\)", "", " ".join(text.split()))
    m = re.match(r"(.+?)[.:](\s|$)", text)
    text = m.group(1) if m else text
    return text if len(text) <= limit else text[:limit].rsplit(" ", 1)[0] + " ..."


def folder_what(folder: Path) -> str:
    """What a folder is: its NOTE.md's heading, or the first sentence after a heading that only says 'what these
    runs are'; else its report's title."""
    note = folder / "NOTE.md"
    if note.exists():
        blocks = [b.strip() for b in note.read_text().split("\n\n") if b.strip()]
        heading = blocks[0].lstrip("# ").strip() if blocks and blocks[0].startswith("#") else ""
        if heading and not re.match(r"what (these|this) \w+ (is|are)|a note on", heading, re.I):
            return _first_sentence(re.split(r": (how|where|why)\b", heading)[0])
        return _first_sentence(next((b for b in blocks[1 if heading else 0:] if not b.startswith(("#", "    "))), ""))
    report = folder / "report.md"
    return report.read_text().splitlines()[0].lstrip("# ") if report.exists() else "(no NOTE.md or report.md)"


STUDY_FLAGS_DROPPED = {"--cells": 1, "--seeds": None, "--out": 1, "--quiet": 0, "--threads": 1, "--data-root": 1}
"""Flags of one queued cell's recorded `simb study` call that the folder's command gives for all of it (or leaves to
their defaults): flag -> how many values follow (None: every value up to the next flag)."""


def study_command(folder: Path, argv: list[str], seeds: list[int]) -> str:
    """The `simb study` command that makes (or resumes) the whole folder, from one run's recorded argv: every seed
    the folder has, its own --out, and the recorded flags that are not one cell's."""
    kept, k = [], 2
    while k < len(argv):
        flag, k = argv[k], k + 1
        if flag not in STUDY_FLAGS_DROPPED:
            kept.append(flag)
        elif STUDY_FLAGS_DROPPED[flag] is None:
            while k < len(argv) and not argv[k].startswith("--"):
                k += 1
        else:
            k += STUDY_FLAGS_DROPPED[flag]
    return shlex.join(["simb", "study", *kept, "--seeds", *map(str, seeds), "--out", f"results/{folder.name}"
                       if folder.parent.name == "results" else f"results/{folder.parent.name}/{folder.name}"])


def folder_command(folder: Path) -> str:
    """The command that made a folder: the command its NOTE.md quotes first (an indented block), else, for a study
    folder, the `simb study` call its runs record (study_command); else `–`."""
    note = folder / "NOTE.md"
    if note.exists():
        block = []
        for line in note.read_text().splitlines():
            if line.startswith("    ") and line.strip() and not line.strip().startswith("|"):
                block.append(line.strip().rstrip("\\").strip())
                if not line.rstrip().endswith("\\"):
                    return " ".join(block)
            elif block:
                return " ".join(block)
    configs = sorted(r / "config.json" for r in finished_runs(folder, "runs/*/") if not (r / "adopted.json").exists())
    batches = {json.loads((c.parent / "results.json").read_text()).get("eval", {}).get("precise_bn_batches")
               for c in configs if (c.parent / "results.json").exists()}
    if batches - {None, 0}:  # evaluated again: the study command in its config trained the run it copies
        return f"simb eval RUN --precise-bn-batches {max(batches - {None})} (on copies of trained runs)"
    argv = json.loads(configs[0].read_text()).get("argv") if configs else None
    if argv and len(argv) > 1 and argv[1] == "study":
        seeds = sorted({json.loads(c.read_text())["config"]["seed"] for c in configs})
        return study_command(folder, argv, seeds)
    return "–"


def finished_runs(folder: Path, pattern: str = "**/") -> list[Path]:
    """The run folders under folder (matching pattern) that have both config.json and results.json."""
    return sorted(r for r in folder.glob(pattern) if (r / "config.json").is_file() and (r / "results.json").is_file())


def folder_status(folder: Path) -> str:
    """How many runs it holds and how many of those have results; which report files it has."""
    # Only evaluated runs count: a run still training is never committed, so counting it would make the index of a
    # working tree differ from a clone's.
    done = len(finished_runs(folder))
    parts = [f"{done} run{'s' if done > 1 else ''} evaluated" if done else "no runs evaluated yet"]
    parts += [name for name in ("report.md", "summary.json", "curve.json") if (folder / name).exists()]
    pictures = sorted(p.name for p in folder.rglob("*.png"))
    if pictures:
        parts.append(f"{len(pictures)} picture{'s' if len(pictures) > 1 else ''}")
    return ", ".join(parts)


def index(root: Path) -> str:
    """The index table: every folder under results/, what it is, the command that made it, its status."""
    lines = ["| folder | what it is | made by | status |", "|---|---|---|---|"]
    for folder in study_folders(root):
        rel = folder.relative_to(root).as_posix()
        cells = [f"[`{rel}/`]({rel}/)", folder_what(folder), f"`{folder_command(folder)}`", folder_status(folder)]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def regions(root: Path) -> dict[str, str]:
    """Region name -> its generated text."""
    return {**{name: make(root) for name, make in TABLES.items()}, "index": index(root)}


REGION = re.compile(r"(<!-- begin (?P<name>[\w-]+) -->\n)(?P<body>.*?)\n?(<!-- end (?P=name) -->)", re.S)


def rewrite(text: str, generated: dict[str, str]) -> tuple[str, list[str]]:
    """text with each marked region replaced by its generated table; and the names of the regions that changed.
    A region the text lacks, or one it has that nothing generates, is an error (a typo would hide a table)."""
    found = [m.group("name") for m in REGION.finditer(text)]
    missing, unknown = sorted(set(generated) - set(found)), sorted(set(found) - set(generated))
    if missing or unknown:
        raise SystemExit(f"findings: README regions missing {missing}, unknown {unknown}")
    changed = [m.group("name") for m in REGION.finditer(text) if m.group("body") != generated[m.group("name")]]
    return REGION.sub(lambda m: m.group(1) + generated[m.group("name")] + "\n" + m.group(4), text), changed


def overview_cells(root: Path) -> dict[str, list[dict]]:
    """E1's and E2's default rows, the figure's two grids."""
    return {exp: summary(root, f"{exp}/default") for exp in ("E1", "E2")}


def draw_overview(root: Path, path: Path) -> Path:
    """The study at a glance: E1 and E2 as input x padding grids, each cell coloured by its P1 over the constant
    predictor's (overflowed cells grey), marked learns / fails / eval overflow, with its seed count."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LinearSegmentedColormap, Normalize
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch, Rectangle

    # Greens up to the 0.9 line (learns), reds above it (fails): the colour jumps where the verdict does, so a cell
    # just under the line never looks like one just over it. Ratios above 1.2 (the constant cells' blow-ups) are
    # the darkest red and print their value.
    top, line = 1.2, 0.9
    cmap = LinearSegmentedColormap.from_list("p1", [(0.0, "#00441b"), (line / top - 1e-3, "#d9f0d3"),
                                                    (line / top, "#fcbba1"), (1.0, "#99000d")])
    norm = Normalize(vmin=0.0, vmax=top)
    box = dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.85)
    fig = Figure(figsize=(12.5, 5.6))
    axes = fig.subplots(1, 2)
    for ax, (exp, rows) in zip(axes, overview_cells(root).items()):
        by = {(r["row"], r["col"]): r for r in rows}
        constant = next(iter(constant_by_dataset(rows).values()))
        for y, i in enumerate(INPUTS):
            for x, m in enumerate(MODES):
                r = by[(i, m)]
                verdicts, n = r["verdicts"], len(r["seeds"])
                read = [v for v in verdicts if v != "eval overflow"]
                seeds = f"{n} seed{'s' if n != 1 else ''}"
                if not read:
                    ax.add_patch(Rectangle((x, y), 1, 1, facecolor="#bdbdbd", edgecolor="black", lw=0.8, hatch="///"))
                    ax.text(x + 0.5, y + 0.5, f"eval overflow\n{seeds}", ha="center", va="center", fontsize=9,
                            bbox=box)
                    continue
                ratio = r["P1"] / constant
                ax.add_patch(Rectangle((x, y), 1, 1, facecolor=cmap(norm(min(ratio, top))), edgecolor="black", lw=0.8))
                fails, learns = read.count("fails"), read.count("learns")
                mark = "FAILS" if not learns else "learns" if not fails else f"{learns} learn, {fails} fail"
                if len(read) < n:
                    mark += f", {n - len(read)} overflow"
                dark = ratio < 0.3 or ratio > 1.05
                ax.text(x + 0.5, y + 0.4, f"{ratio:.2f}" if ratio < 10 else f"{ratio:.0f}x", ha="center",
                        va="center", fontsize=13, fontweight="bold", color="white" if dark else "black")
                ax.text(x + 0.5, y + 0.74, f"{mark}\n{seeds}", ha="center", va="center", fontsize=8,
                        color="white" if dark else "black")
        ax.set_xlim(0, len(MODES))
        ax.set_ylim(len(INPUTS), 0)
        ax.set_xticks([x + 0.5 for x in range(len(MODES))], MODES)
        ax.set_yticks([y + 0.5 for y in range(len(INPUTS))], INPUTS)
        ax.tick_params(length=0)
        ax.set_xlabel("padding mode (hourglass module)")
        bias = "with hourglass bias" if exp == "E1" else "no hourglass bias"
        ax.set_title(f"{exp}, {bias}\n(constant predictor's P1 {constant:.1f})", fontsize=11)
    axes[0].set_ylabel("hourglass input")
    cax = fig.add_axes([0.89, 0.2, 0.016, 0.56])
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), cax=cax, ticks=[0, 0.3, 0.6, 0.9, 1.2])
    bar.ax.set_yticklabels(["0", "0.3", "0.6", "0.9 line", "≥ 1.2"])
    bar.set_label("green: learns, red: fails")
    fig.legend(handles=[Patch(facecolor="#bdbdbd", hatch="///", edgecolor="black",
                              label="every seed's evaluation overflowed: no P1")], loc="lower left", fontsize=9,
               frameon=False)
    fig.suptitle("Which cells encode position: SimB, 400 training steps of batch 32, native numerics\n"
                 "each number: mean P1 over the seeds with a reading, divided by the constant predictor's P1",
                 fontsize=11)
    fig.subplots_adjust(left=0.11, right=0.87, bottom=0.15, top=0.8, wspace=0.28)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents_free_training.findings", description=__doc__.splitlines()[0])
    p.add_argument("--root", default=str(RESULTS), help="the results folder (default: this checkout's results/)")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 if a region differs from the files")
    a = p.parse_args(argv)
    root = Path(a.root)
    readme = root / README
    new, changed = rewrite(readme.read_text(), regions(root))
    if a.check:
        for name in changed:
            print(f"findings: region {name!r} of {readme} differs from what the committed files give; run "
                  f"`python -m agents_free_training.findings` to rewrite it", file=sys.stderr)
        return 1 if changed else 0
    readme.write_text(new)
    draw_overview(root, root / FIGURE)
    print(f"wrote {readme} ({len(changed)} regions changed) and {root / FIGURE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
