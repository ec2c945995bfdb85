"""Every figure simb draws: the study's P1 plot, the hourglass feature maps, and predicted against true paths.

The functions here only draw what they are handed; figure_data computes what the pictures of models show."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import matplotlib.patheffects as path_effects
import torch
from matplotlib.figure import Figure  # the object API: no pyplot state, no display backend to choose
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter, LogFormatter, NullLocator

from envs.atomic_files import atomic_write

from .contacts import BALL_CLASSES
from .figure_data import FeatureMapGrid, TrajectoryPanels
from .scaling_fit import POOR_FIT_RMS
from .study_tables import cell_words, constant_by_dataset, every_seed_overflowed

FAIL_COLOUR, PASS_COLOUR = "#c44", "#48c"
LINE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#7f7f7f")  # no red: red marks failing
P1_AXIS_CAP = 3.0
"""The study plot's P1 axis ends at this many times the constant predictor's P1: a cell far above it is drawn cut
at the top with its value written on it, so it does not flatten the rest."""
E3_ZOOM_SHIFT = 0.06
"""How far apart (in padding size) E3's zoomed panel draws the modes' points at one p, so their error bars show."""


def study_plot(experiment: str, rows: list[dict], path: Path) -> Path | None:
    """P1 by cell against the constant predictor, saved at path (None when no cell has finished yet); the title
    names the study's folder (e.g. a follow-up's) when it is not just the experiment."""
    fig = study_figure(experiment, rows, study_name(experiment, path))
    if fig is None:
        return None
    save_figure(fig, path, dpi=130)
    return path


def study_name(experiment: str, path: Path) -> str | None:
    """The study folder's name for a figure saved in it, None when it is just the experiment: results/<experiment>/
    <variant>/ reads `<experiment>/<variant>` (its default variant: None), results/curve/<variant>/ reads
    `curve/<variant>`, another folder by its own name."""
    folder = Path(path).parent
    if folder.parent.name == experiment:
        return None if folder.name == "default" else f"{experiment}/{folder.name}"
    if folder.parent.parent.name == "results":
        return f"{folder.parent.name}/{folder.name}"
    return folder.name if folder.name and folder.name != experiment else None


def save_figure(fig: Figure, path: Path, **savefig_kw) -> None:
    """Save fig as a PNG atomically (its folder made if missing): a kill or a full disk mid-save leaves the old
    picture, never half of one."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", **savefig_kw))  # tmp ends .tmp: name the format


def study_figure(experiment: str, rows: list[dict], study_name: str | None = None) -> Figure | None:
    """The figure of study_plot; error bars are the std over seeds (none with one seed)."""
    done = [r for r in rows if r["P1"] is not None]
    if not done:
        return None
    several = any(len(r["seeds"]) > 1 for r in done)
    spread = (lambda values: values) if several else (lambda values: None)
    if experiment == "E3":
        # Two panels: against the constant predictor the four modes' lines lie on one another (64-65 on an axis to
        # 150.7), so the right panel draws them again on an axis zoomed to the cells, each mode a little apart.
        fig = Figure(figsize=(10, 4))
        ax, zoom = fig.subplots(1, 2)
        modes = list(dict.fromkeys(r["row"] for r in done))
        for k, (mode, colour) in enumerate(zip(modes, LINE_COLOURS)):
            mine = sorted((r for r in done if r["row"] == mode), key=lambda r: int(r["col"][2:]))
            sizes = [int(r["col"][2:]) for r in mine]
            p1s, stds = [r["P1"] for r in mine], spread([r["P1_std"] for r in mine])
            shift = E3_ZOOM_SHIFT * (k - (len(modes) - 1) / 2)  # only in the zoom: there the bars would overlap
            for axes, xs in ((ax, sizes), (zoom, [p + shift for p in sizes])):
                # The lines' colours leave out the red that marks a failing cell (the default cycle's fourth line,
                # circular, was that red): a failing point is a red x over its line's marker.
                axes.errorbar(xs, p1s, yerr=stds, marker="o", capsize=3, label=mode, color=colour)
                failing = [(x, r["P1"]) for x, r in zip(xs, mine) if r["fails"] and all(r["fails"])]
                if failing:
                    axes.scatter(*zip(*failing), marker="x", s=70, color=FAIL_COLOUR, zorder=3)
        for axes in (ax, zoom):
            axes.set_xlabel("padding size p")
            axes.set_xticks([1, 2, 3, 4])
        low = min(r["P1"] - ((r["P1_std"] or 0) if several else 0) for r in done)
        high = max(r["P1"] + ((r["P1_std"] or 0) if several else 0) for r in done)
        margin = max(0.5, 0.1 * (high - low))
        zoom.set_ylim(low - margin, high + margin)
        zoom.set_title("the same cells, axis zoomed to them\n(modes drawn side by side at each p)", fontsize=9)
        zoom.set_ylabel("P1")
        zoom.legend(fontsize=7)
    else:
        fig = Figure(figsize=(8.4, 4))  # 7 for the axes, the rest for the legend beside them
        ax = fig.subplots()
        # An eval overflow is drawn as a label, not a bar: a finite but astronomic P1 (1e20) would flatten the rest.
        # A cell where only some seeds overflowed has a bar over the others (study.summarise_seeds); its label counts
        # the overflowed ones.
        overflow = [every_seed_overflowed(r) for r in done]
        labels = [f"{r['row']}\n{r['col']}" + (f"\n{len(r['overflowed_seeds'])}/{len(r['seeds'])} eval overflow"
                                              if r.get("overflowed_seeds") and not o else "")
                  + (f"\n{r['verdicts'].count('fails')}/{len(r['seeds'])} seeds fail"  # seeds split: say so
                     if "fails" in r["verdicts"] and "learns" in r["verdicts"] else "")
                  for r, o in zip(done, overflow)]
        heights = [math.nan if o else r["P1"] for r, o in zip(done, overflow)]
        ax.bar(range(len(done)), heights, yerr=spread([r["P1_std"] for r in done]), capsize=2,
               color=[FAIL_COLOUR if r["fails"] and all(r["fails"]) else PASS_COLOUR for r in done])
        ax.set_xticks(range(len(done)), labels, rotation=90, fontsize=6)
        ax.set_xlim(-0.6, len(done) - 0.4)  # every cell's slot, also an end cell that has no finite bar to scale to
        # Cells whose eval overflowed have no finite P1 to draw: say so where their bar would be, not leave a gap.
        for k, r in enumerate(done):
            if overflow[k]:
                ax.text(k, 2, "eval overflow ✗", rotation=90, ha="center", va="bottom", fontsize=7, color=FAIL_COLOUR)
    # One dashed line per test set: E4's and E5's presets each have their own constant predictor, drawn over that
    # preset's bars only (one line at the mean of two test sets' constants would be neither's).
    constants = constant_by_dataset(done)
    datasets = list(constants)
    if len(datasets) == 1:
        ax.axhline(constants[datasets[0]], color="k", ls="--", lw=1, label="constant predictor")
    else:
        for name, style in zip(datasets, ("--", ":", "-.", (0, (5, 1)))):
            slots = [k for k, r in enumerate(done) if r.get("dataset", "simb") == name]
            ax.hlines(constants[name], min(slots) - 0.45, max(slots) + 0.45, colors="k", linestyles=style, lw=1,
                      label=f"constant predictor, {name} ({constants[name]:.1f})")
    constant = max(constants.values())
    if experiment != "E3":  # from 0, and tall enough for the constant's line where every drawn cell overflowed
        drawn = [h + ((r["P1_std"] or 0) if several else 0) for h, r in zip(heights, done) if math.isfinite(h)]
        top = min(1.08 * max(drawn + [constant]), P1_AXIS_CAP * constant)  # the legend sits beside the axes
        ax.set_ylim(0, top)
        for k, h in enumerate(heights):
            if math.isfinite(h) and h > top:  # the bar is cut by the axes: its number goes where the cut is
                # beside the bar's centre, where its error bar runs
                ax.text(k + 0.22, 0.97 * top, f"{h:,.1f} ↑", rotation=90, ha="center", va="top", fontsize=7, color="w",
                        path_effects=[path_effects.withStroke(linewidth=1.5, foreground=FAIL_COLOUR)])
        if several:  # a mean of seeds that disagree (29.7 and 1,583.7) is neither: each seed's P1 as a dot
            seed_points(ax, done, top)
    ax.set_ylabel("P1 (lower is better)")
    over, long_note = seeds_note([r["seeds"] for r in done])
    # Two lines, three where the seeds' note is a list: a follow-up folder's name plus the note overran the figure.
    fail_mark = "red x" if experiment == "E3" else "red"
    ax.set_title(f"{study_name or experiment}: P1 by cell\n({over};{chr(10) if long_note else ' '}"
                 f"{fail_mark}: fails to encode position)", fontsize=9)
    if experiment == "E3":
        ax.legend(fontsize=7)
    else:  # beside the axes: inside, matplotlib's "best" place covered a bar where every corner held one or a label
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig


def seeds_note(seeds_by_cell: list[list[int]]) -> tuple[str, bool]:
    """What the bars are, in words, for a plot's title, and whether the note is a list (long enough for its own
    line). "over seeds 0, 1" would claim two seeds for every cell while a study is under way, and the earlier
    "all in 1/4 cells" left the reader to guess the other three: where cells differ, say which seeds how many
    cells have."""
    sets = Counter(tuple(sorted(s)) for s in seeds_by_cell)
    seeds = sorted({s for cell in seeds_by_cell for s in cell})
    if max(map(len, sets)) == 1:  # one run a cell
        # a follow-up folder whose cells each ran at a different single seed: "seed 0, 1" read as two seeds a cell
        return (f"seed {seeds[0]}" if len(seeds) == 1 else f"one run per cell, at seed {' or '.join(map(str, seeds))}",
                False)
    if len(sets) == 1:
        return f"mean ± std over seeds {', '.join(map(str, seeds))}", False
    groups = sorted(sets.items(), key=lambda kv: (-len(kv[0]), kv[0]))  # most seeds first
    return ("each cell's mean ± std over its seeds: "
            + ", ".join(f"{seed_words(s)} ({n} cell{'s' * (n > 1)})" for s, n in groups)), True


def seed_words(seeds: tuple[int, ...]) -> str:
    """A set of seeds in words: "0", "0 and 2", "0, 1 and 2" (in a list of such sets, "0, 1, 2 (1 cell), 0, 1 (2
    cells)" would not say where one set ends)."""
    seeds = sorted(seeds)
    return f"{', '.join(map(str, seeds[:-1]))} and {seeds[-1]}" if len(seeds) > 1 else f"{seeds[0]}"


def seed_points(ax, rows: list[dict], top: float) -> None:
    """Each seed's P1 over its cell's bar (dots; one above the axis is drawn at its top as a triangle). A seed whose
    evaluation overflowed has no P1 to draw."""
    inside, above = [], []
    for k, r in enumerate(rows):
        for p1, verdict in zip(r.get("P1_by_seed") or [], r["verdicts"]):  # rows written before it: none
            if p1 is not None and verdict != "eval overflow":
                (inside if p1 <= top else above).append((k, p1 if p1 <= top else 0.995 * top))
    for points, marker, size, label in ((inside, "o", 14, "one seed's P1"), (above, "^", 40, "one seed's P1, above the axis")):
        if points:
            xs, ys = zip(*points)
            ax.scatter(xs, ys, s=size, marker=marker, color="k", edgecolors="w", linewidths=0.5, zorder=3, label=label,
                       clip_on=False)


class FeatureMapPicture(NamedTuple):
    path: Path
    sources: dict[tuple[str, str], str]
    """(input, mode) -> the model that drew it: 'trained N steps' or 'initialisation, batch statistics'."""
    flat: dict[tuple[str, str], list[str | None]]
    """(input, mode) -> flat_map_note of each channel drawn."""
    title: str = ""
    """The figure's title, as drawn."""


def flat_map_note(channel: torch.Tensor) -> str | None:
    """'non-finite' or 'constant' for a feature-map channel [H, W] that carries no picture, else None."""
    if not torch.isfinite(channel).all():
        return "non-finite"
    return "constant" if bool(channel.max() == channel.min()) else None


def feature_map_picture(grid: FeatureMapGrid, out: str | Path) -> FeatureMapPicture:
    """The hourglass module's output for every hourglass input x padding mode of `grid`, boxes drawn on."""
    inputs, modes, channels = grid.inputs, grid.modes, grid.channels
    fig = Figure(figsize=(1.6 * len(modes) * channels, 1.9 * len(inputs)))
    axes = fig.subplots(len(inputs), len(modes) * channels, squeeze=False)
    sources, flat = grid.sources, {}
    for i, hin in enumerate(inputs):
        for j, mode in enumerate(modes):
            maps = grid.maps[(hin, mode)]  # [channels, H/4, W/4], the most varying first
            for c in range(channels):
                ax = axes[i, j * channels + c]
                ax.imshow(maps[c].numpy(), cmap="viridis", interpolation="nearest")
                note = flat_map_note(maps[c])
                flat.setdefault((hin, mode), []).append(note)
                if note:  # a flat panel looks like any dark map: say what it is
                    ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center", va="center", fontsize=7, color="w")
                for x1, y1, x2, y2 in (grid.boxes / 4).tolist():
                    ax.add_patch(Rectangle((x1 - 0.5, y1 - 0.5), x2 - x1, y2 - y1, fill=False, ec="r", lw=0.8))
                ax.set_xticks([])
                ax.set_yticks([])
                if c == 0:  # which model drew this cell: a map at initialisation and a trained one look different
                    src = sources[(hin, mode)].replace("trained ", "").replace("initialisation, batch statistics", "init, batch stats")
                    ax.set_title(f"{mode} ({src})", fontsize=8)
            axes[i, 0].set_ylabel(hin, fontsize=8)
    kinds = sorted(set(sources.values()))
    # Knobs given beside the grid change what every panel shows, so the title says them (the grid's own are the axes).
    given = ("\n" + ", ".join(f"{k}={v}" for k, v in grid.knobs.items())) if grid.knobs else ""
    title = (f"Hourglass output on {grid.preset} (seed {grid.seed}: {', '.join(kinds)}); {channels} most varying "
             f"channels per cell (columns: padding mode; rows: hourglass input); red: ball boxes / 4{given}")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    save_figure(fig, out, dpi=110)
    return FeatureMapPicture(out, sources, flat, title)


BALL_COLOURS = ("#ff4040", "#40ff40", "#4090ff", "#ffd000", "#00e0e0", "#ff40ff")


def trajectory_picture(panels: TrajectoryPanels, out: Path) -> Path:
    """One test window per panel (one panel per run): each ball's reference centres, true path and predicted path.

    Both paths start at the ball's centre in the last reference frame, so a reader sees where the prediction leaves
    the truth; the frame behind them is that last reference frame, dimmed so the lines stay visible.
    """
    frame, centres, t_ref = panels.frame, panels.centres, panels.t_ref
    H, W = frame.shape[0], frame.shape[1]
    num_balls = centres.shape[1]
    outline = [path_effects.Stroke(linewidth=3, foreground="black"), path_effects.Normal()]
    fig = Figure(figsize=(4.4 * len(panels.predictions), 4.9))
    axes = fig.subplots(1, len(panels.predictions), squeeze=False)
    for ax, pred, title, step in zip(axes[0], panels.predictions, panels.titles, panels.steps):
        ax.set_facecolor("black")  # the scenes' own background, so the dimmed frame still reads as the scene
        ax.imshow(frame.numpy(), extent=(0, W, H, 0), alpha=0.6)
        for i in range(num_balls):
            colour = BALL_COLOURS[i % len(BALL_COLOURS)]
            start = centres[t_ref - 1, i][None]  # [1, 2]
            truth = torch.cat([start, centres[t_ref:, i]])  # [T + 1, 2]
            guess = torch.cat([start, pred[:, i]])  # [T + 1, 2]
            ax.plot(truth[:, 0], truth[:, 1], "-", color=colour, lw=1.8, path_effects=outline)
            ax.plot(guess[:, 0], guess[:, 1], "--", color=colour, lw=1.4, path_effects=outline)
            ax.plot(centres[:t_ref, i, 0], centres[:t_ref, i, 1], "x", color=colour, ms=5, mew=1.5)
            ax.plot(start[0, 0], start[0, 1], "o", mfc="none", mec=colour, ms=9, mew=1.8)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_title(f"{title}\n{step} training steps; {panels.predicted_frames} predicted frames", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    legend = [Line2D([], [], color=BALL_COLOURS[i % len(BALL_COLOURS)], lw=3, label=f"ball {i + 1}")
              for i in range(num_balls)]
    legend += [Line2D([], [], color="grey", ls="-", label="true path"),
               Line2D([], [], color="grey", ls="--", label="predicted path"),
               Line2D([], [], color="grey", ls="none", marker="x", label=f"{t_ref} reference frames"),
               Line2D([], [], color="grey", ls="none", marker="o", mfc="none", label="start (last reference)")]
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    save_figure(fig, out, dpi=120, bbox_inches="tight")  # two-line titles: the layout alone clips their top
    return out


def learning_curve_plot(curves: dict[str, list[tuple[int, float]]], constant_p1: float, path: Path,
                        title: str, batch_size: int) -> Path:
    """P1 against training steps, one line per cell, with the constant predictor's P1 and the fails line (0.9 of it).

    curves: label -> [(steps, P1)], each point a run trained for that many steps (its own full schedule)."""
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for label, pts in curves.items():
        pts = sorted(pts)
        ax.plot([s for s, _ in pts], [p for _, p in pts], marker="o", label=label)
        for s, p in pts:
            ax.annotate(f"{p:.1f}", (s, p), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.axhline(constant_p1, color="k", ls="--", lw=1, label=f"constant predictor ({constant_p1:.1f})")
    ax.axhline(0.9 * constant_p1, color=FAIL_COLOUR, ls=":", lw=1, label="fails above this line (0.9 x constant)")
    ax.set_xscale("log")
    steps = sorted({s for pts in curves.values() for s, _ in pts})
    ax.set_xticks(steps, [f"{s:,}" for s in steps])
    ax.minorticks_off()
    ax.set_xlabel(f"training steps of batch {batch_size} (each point: its own run and schedule)")
    ax.set_ylabel("P1 (lower is better)")
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return path


BY_BALL_TOP = 3.0
"""The by-ball picture's highest ratio drawn; a run worse than this on a class has its bar cut there and marked."""


def by_ball_plot(entries: list[tuple[str, dict]], path: Path, experiment: str) -> Path | None:
    """Each run's P1 on each ball class as a fraction of the constant predictor's P1 on the same balls, saved at
    path (None without entries); the title names the study's folder as study_plot's does. A fraction, not P1: classes differ in how far their balls move (resting balls read
    ~6 against contact balls' ~70), so raw bars would say only which balls move most.

    entries: (run label, the evaluation's P1_by_ball: class -> {P1, P1_constant, share})."""
    if not entries:
        return None
    fig = Figure(figsize=(max(5.0, 1.1 * len(entries) + 2.5) + 2.2, 4.2))  # + the legend's column
    ax = fig.subplots()
    width = 0.8 / len(BALL_CLASSES)
    colours = {"contact": "#c0504d", "free": "#4a89cc", "rest": "#9bbb59"}
    ratio = {name: [by[name]["P1"] / by[name]["P1_constant"] if by[name]["P1"] is not None else math.nan
                    for _, by in entries] for name in BALL_CLASSES}
    # The axis reaches a little past the worst ratio up to BY_BALL_TOP: a bar above it (an untrained or diverging
    # run can be many times worse than the constant) is cut at the top and marked, as its label would otherwise
    # float off the axes.
    worst = max((r for rs in ratio.values() for r in rs if math.isfinite(r)), default=1.0)
    top = min(BY_BALL_TOP, max(1.25, 1.15 * worst))
    for j, name in enumerate(BALL_CLASSES):
        shares = [by[name]["share"] for _, by in entries]
        xs = [k + (j - (len(BALL_CLASSES) - 1) / 2) * width for k in range(len(entries))]
        ax.bar(xs, [min(r, top) for r in ratio[name]], width, color=colours.get(name), label=f"{name} balls")
        for x, r, s in zip(xs, ratio[name], shares):  # each bar's ratio, and how many of the pairs it covers
            if not math.isfinite(r):
                ax.text(x, 0.02, "none", ha="center", va="bottom", fontsize=6)
            elif r > top:  # written inside the cut bar's top
                ax.text(x, 0.98 * top, f"{r:.3g}\n(cut)\n{100 * s:.0f}%", ha="center", va="top", fontsize=6,
                        color="white", fontweight="bold")
            else:
                # on a white patch above the reference line: a ratio near 1 sat on the dashed line, unreadable
                ax.text(x, r + 0.02, f"{r:.2f}\n{100 * s:.0f}%", ha="center", va="bottom", fontsize=6, zorder=3,
                        bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.6})
    ax.axhline(1.0, color="k", ls="--", lw=1, label="constant predictor on the same balls", zorder=2)
    ax.set_xticks(range(len(entries)), [label for label, _ in entries], rotation=0, fontsize=7)
    ax.set_ylabel("P1 / constant predictor's P1 (lower is better)")
    ax.set_ylim(0, top)
    ax.set_title(f"{study_name(experiment, path) or experiment}: P1 by ball class, steps 1-20\n(number under each ratio: the class's share of "
                 f"(window, ball) pairs)", fontsize=9)
    # Beside the axes, not in them: no bar (a cut one reaches the top) is hidden under it.
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    return path


def by_ball_curve_figure(rows: list[dict], n_words: str, title: str) -> Figure | None:
    """One panel per ball class: each cell's P1 on that class over the constant predictor's on the same balls,
    against N (log), the seeds' mean as a line and each seed as a dot; None unless some cell has the split at two
    points or more. It shows at a glance whether one input pulls ahead on the contact balls as the budget grows,
    which the by-ball bars (one group a run) leave to the reader to piece together.

    rows: scaling.scaling_rows (P1_by_ball: class -> {share, P1, P1_constant, ratio_by_seed})."""
    split = [r for r in rows if r.get("P1_by_ball")]
    cells = [c for c in dict.fromkeys(r["cell"] for r in split) if sum(r["cell"] == c for r in split) >= 2]
    if not cells:
        return None
    fig = Figure(figsize=(11, 3.9))
    axes = fig.subplots(1, len(BALL_CLASSES), sharey=True)
    top = 1.0
    for ax, name in zip(axes, BALL_CLASSES):
        for k, cell in enumerate(cells):
            colour = LINE_COLOURS[k % len(LINE_COLOURS)]
            mine = sorted((r for r in split if r["cell"] == cell and r["P1_by_ball"][name]["P1"] is not None),
                          key=lambda r: r["N"])
            ns = [r["N"] for r in mine]
            means = [r["P1_by_ball"][name]["P1"] / r["P1_by_ball"][name]["P1_constant"] for r in mine]
            ax.plot(ns, means, "o-", color=colour, ms=4, lw=1.3, label=cell_words(mine[0]["cell"]) if mine else None)
            for r in mine:
                seeds = r["P1_by_ball"][name]["ratio_by_seed"]
                ax.scatter([r["N"]] * len(seeds), seeds, s=10, color=colour, alpha=0.45, lw=0)
                top = max([top, *seeds])
        share = sum(r["P1_by_ball"][name]["share"] for r in split) / len(split)
        ax.axhline(1.0, color="k", ls="--", lw=1)
        ax.set_xscale("log")
        ax.margins(x=0.08)  # the first and last points' dots whole, not halved by the frame
        # a tick at each point's N, written 32k (not 3 x 10^4 on a minor tick that misses the point)
        ax.set_xticks(sorted({r["N"] for r in split}))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e3:g}k" if x >= 1e3 else f"{x:g}"))
        ax.tick_params(axis="x", labelsize=7)
        ax.set_title(f"{name} balls ({100 * share:.0f} % of (window, ball) pairs)", fontsize=9)
        ax.set_xlabel(n_words, fontsize=8)
        ax.grid(True, which="both", alpha=0.25)
    axes[0].set_ylim(0, min(BY_BALL_TOP, 1.1 * top))
    axes[0].set_ylabel("P1 / constant predictor's P1\non the same balls (lower is better)", fontsize=8)
    axes[-1].plot([], [], "k--", lw=1, label="constant predictor")
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(f"{title}: P1 by ball class against {n_words}, steps 1-20 (line: mean over seeds; dots: seeds)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def by_ball_curve(rows: list[dict], path: Path, n_words: str, title: str) -> Path | None:
    """by_ball_curve_figure saved to path (None, and nothing written, where it draws nothing)."""
    fig = by_ball_curve_figure(rows, n_words, title)
    if fig is None:
        return None
    save_figure(fig, path, dpi=120)
    return path


def scaling_plot(axis: str, rows: list[dict], fits: dict[str, dict], path: Path, n_words: str,
                 target: float | None = None) -> Path | None:
    """A scaling study's P1 against N on log-log axes (scaling_figure), saved to path; None when no point has a
    reading yet."""
    fig = scaling_figure(axis, rows, fits, n_words, target)
    if fig is None:
        return None
    save_figure(fig, path, dpi=120)
    return path


def scaling_figure(axis: str, rows: list[dict], fits: dict[str, dict], n_words: str,
                   target: float | None = None) -> Figure | None:
    """One colour per cell: each seed's reading (small dots), the seeds' mean with its spread (min to max), the fit
    and its bootstrap band, each cell's verdict line (0.9 x the constant predictor's P1) and the extrapolation target.

    rows: scaling.scaling_rows; fits: cell -> scaling.scaling_fits' entry (its band: N, lo, hi)."""
    cells = list(dict.fromkeys(r["cell"] for r in rows if any(p is not None for p in r["P1_by_seed"])))
    if not cells:
        return None
    fig = Figure(figsize=(10, 4.8))
    ax = fig.subplots()
    lines, drawn = set(), set()  # drawn: "fit" and/or "joined", what the title's last line explains
    for k, cell in enumerate(cells):
        colour = LINE_COLOURS[k % len(LINE_COLOURS)]
        mine = [r for r in rows if r["cell"] == cell]
        name = cell_words(mine[0]["cell"])
        means = []  # (N, the seeds' mean P1) of each point with a reading
        for r in mine:
            seeds = [p for p in r["P1_by_seed"] if p is not None and p > 0]
            ax.scatter([r["N"]] * len(seeds), seeds, s=9, color=colour, alpha=0.45, lw=0)
            if seeds:
                mean = sum(seeds) / len(seeds)
                means.append((r["N"], mean))
                ax.errorbar([r["N"]], [mean], yerr=[[mean - min(seeds)], [max(seeds) - mean]], fmt="o", ms=5,
                            color=colour, capsize=3, mfc="white" if r.get("source") == "env" else colour)
        fit = fits.get(cell) or {}
        band = fit.get("band")
        last = max(r["N"] for r in mine)
        # a fit the report does not quote (poor, still falling steeply, ...) is drawn over its points only: past
        # them the picture would show the extrapolation the report refuses
        quoted = fit.get("quotable", True)
        if fit.get("b") is None:
            ax.plot([], [], color=colour, marker="o", label=f"{name} (no fit: < 3 points)")
        elif (fit.get("relative_rms") or 0.0) > POOR_FIT_RMS:
            # a fit far from its own points (the law cannot bend the way the points do) would draw a line the data
            # do not follow: the point means are joined instead, thin, with no band
            means.sort()
            ax.plot([n for n, _ in means], [m for _, m in means], color=colour, lw=0.8, alpha=0.7,
                    label=f"{name}: points joined (poor fit, not drawn: see report)")
            drawn.add("joined")
        else:
            drawn.add("fit")
            if band:
                keep = [k for k, x in enumerate(band["N"]) if quoted or x <= last]
                ax.fill_between([band["N"][k] for k in keep], [band["lo"][k] for k in keep],
                                [band["hi"][k] for k in keep], color=colour, alpha=0.15, lw=0)
            n = band["N"] if band else [r["N"] for r in mine]

            def law(xs):
                return [fit["c"] + fit["a"] * x ** -fit["b"] for x in xs]
            inside = [x for x in n if x <= last] + [last]
            # the floor c of a fit the report does not quote is not written here either
            label = (f"{name}: c={fit['c']:.1f}, b={fit['b']:.2f}" if quoted else
                     f"{name}: fit over its points (not extrapolated: see report)")
            ax.plot(inside, law(inside), color=colour, lw=1.3, label=label)
            beyond = [last] + [x for x in n if x > last]
            if quoted and len(beyond) > 1:  # past the last point the line is an extrapolation: dashed
                ax.plot(beyond, law(beyond), color=colour, lw=1.1, ls="--")
        line = round(0.9 * sum(r["P1_constant"] for r in mine) / len(mine), 3)
        if line not in lines:  # one preset's cells share their test set, so their line
            ax.axhline(line, color=FAIL_COLOUR, ls=":", lw=1,
                       label=f"verdict line {line:.1f} (0.9 x constant; fails above)")
            lines.add(line)
    if target is not None:
        ax.axvline(target, color="k", ls="--", lw=1, label=f"target: {target / 1e6:g} M samples (published)")
    if any(r.get("source") == "env" for r in rows):
        ax.plot([], [], "o", mfc="white", color="grey", label="live scenes (one per window)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    # plain numbers on the y axis (not 9 x 10^1); minor ticks labelled only where the axis spans about a decade or
    # less (LogFormatter's thresholds), so an extrapolated band down to 0.05 does not stack labels
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(1.2, 0.6)))
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_xlabel(n_words)
    ax.set_ylabel("P1 (lower is better)")
    protocol = rows[0].get("protocol", "")
    preset = rows[0].get("preset", "")
    # three short lines: one long line ran past the figure's left edge once the legend took the right-hand side
    title = f"Scaling study on {preset}, {axis} axis ({protocol} protocol)\npoints: each seed (dots), mean and range (bar)"
    if "fit" in drawn:
        title += "\nlines: fit P1 = c + a N^-b (dashed: extrapolated), shaded: its 90 % bootstrap band"
    if drawn == {"joined"}:  # a title naming fits and bands over a picture with neither misleads
        title += "\nthin lines: the point means joined (every fit is poor: not drawn, see the report)"
    ax.set_title(title, fontsize=9)
    # the cells first, in study order, then the reference lines
    handles, texts = ax.get_legend_handles_labels()
    order = sorted(range(len(texts)), key=lambda i: texts[i].startswith(("verdict line", "target", "live scenes")))
    ax.legend([handles[i] for i in order], [texts[i] for i in order], fontsize=7, loc="upper left",
              bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.grid(True, which="both", alpha=0.25)
    fig.tight_layout()
    return fig
