"""The study's P1 plot: every finished cell has a visible slot, an eval overflow included, and the title names the
study's folder (a follow-up's report must not read as the experiment's own)."""

from __future__ import annotations

import math
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg

from agents_free_training.figure_data import FeatureMapGrid, TrajectoryPanels, feature_map_grid
from agents_free_training.plots import feature_map_picture, study_figure, study_name, study_plot, trajectory_picture


def row(col: str, p1: float | None, fails: bool = False, verdict: str | None = None) -> dict:
    done = p1 is not None
    return {"cell": f"simb-ones-{col}-p1-bias", "row": "ones", "col": col, "seeds": [0] if done else [],
            "P1": p1, "P1_std": 0.0, "P1_constant": 150.7, "fails": [fails] if done else [],
            "verdicts": [verdict or ("eval overflow" if done and not math.isfinite(p1) else "fails" if fails
                                     else "learns")] if done else []}


def drawn(fig):
    """The renderer of `fig` drawn once, for asking where its artists landed, in pixels."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def title_box(fig):
    """Where the first axes' title lands in the drawn figure, in pixels."""
    return fig.axes[0].title.get_window_extent(drawn(fig))


def test_an_overflowed_last_cell_keeps_its_slot_and_label_inside_the_axes():
    """A last cell whose P1 is not finite keeps its slot: the axes do not end at the last finite bar, so that cell's
    'eval overflow' label sits inside them, not half outside the right edge."""
    rows = [row("zeros", 65.7), row("reflect", math.nan, True), row("circular", math.nan, True), row("replicate", None)]
    ax = study_figure("E1", rows).axes[0]
    left, right = ax.get_xlim()
    texts = [t for t in ax.texts if "eval overflow" in t.get_text()]
    assert len(texts) == 2
    assert all(left < t.get_position()[0] - 0.3 and t.get_position()[0] + 0.3 < right for t in texts), (left, right)
    assert len(ax.get_xticks()) == 3  # the unfinished cell has no slot


def test_the_title_names_a_follow_up_folder(tmp_path):
    rows = [row("zeros", 65.7)]
    assert study_figure("E1", rows).axes[0].get_title().startswith("E1: P1 by cell")
    assert study_figure("E1", rows, "E1-precise-bn-cpu-sweep").axes[0].get_title().startswith(
        "E1-precise-bn-cpu-sweep: P1 by cell")
    path = study_plot("E1", rows, tmp_path / "E1-precise-bn-cpu-sweep" / "E1_P1.png")
    assert path.stat().st_size > 0
    assert study_plot("E1", [row("zeros", None)], tmp_path / "x.png") is None and not (tmp_path / "x.png").exists()


def test_a_results_variant_folder_is_named_with_its_experiment_and_the_default_variant_is_the_experiment():
    assert study_name("E1", Path("results/E1/precise-bn/E1_P1.png")) == "E1/precise-bn"
    assert study_name("E1", Path("results/E1/default/E1_P1.png")) is None
    assert study_name("E1", Path("results/curve/by-ball-400/E1_P1.png")) == "curve/by-ball-400"
    assert study_name("E1", Path("studies/E1/E1_P1.png")) is None


def test_a_finite_eval_overflow_is_a_label_not_a_bar_that_flattens_the_rest():
    """A cell that overflows to a finite P1 (~1e20 under exact numerics) is a label, not a bar: as a bar it would make
    the y axis 1e20 tall and flatten every other bar and the constant predictor's line to zero."""
    rows = [row("zeros", 65.7), row("reflect", 2.6e20, True, verdict="eval overflow")]
    ax = study_figure("E1", rows).axes[0]
    assert ax.get_ylim()[1] < 1000, ax.get_ylim()
    assert [t.get_position()[0] for t in ax.texts if "eval overflow" in t.get_text()] == [1]


def test_when_every_cell_overflows_the_axes_still_hold_the_constant_line_and_the_labels():
    ax = study_figure("E1", [row("zeros", 1.3e20, True, "eval overflow"), row("reflect", math.nan, True)]).axes[0]
    bottom, top = ax.get_ylim()
    assert bottom == 0 and 150.7 < top < 200 and len(ax.texts) == 2


def test_a_bar_far_above_the_constant_is_cut_at_the_cap_with_its_value_written_on_it():
    """A bar far above the constant predictor is cut at P1_AXIS_CAP with its value written on it, so it does not squeeze
    every other bar and the constant predictor's line into the bottom of the plot."""
    from agents_free_training.plots import P1_AXIS_CAP
    rows = [row("zeros", 65.7), row("reflect", 1126.6, True, "fails"), row("circular", 138.2, True)]
    ax = study_figure("E1", rows).axes[0]
    assert ax.get_ylim()[1] == P1_AXIS_CAP * 150.7
    assert [t.get_text() for t in ax.texts] == ["1,126.6 ↑"]
    ax = study_figure("E1", [row("zeros", 65.7), row("circular", 138.2, True)]).axes[0]
    assert ax.get_ylim()[1] < 170 and not ax.texts  # nothing above the cap: the axis fits the bars as before


def test_the_title_says_which_seeds_how_many_cells_have_when_cells_differ():
    """Where cells ran at different seeds, the title says which seeds how many cells have, so a reader need not guess
    what the other cells had."""
    rows = [row("zeros", 65.7), row("reflect", 66.1)]
    rows[0].update(seeds=[0, 1], fails=[False, False], verdicts=["learns", "learns"], P1_std=0.6)
    title = study_figure("E1", rows).axes[0].get_title()
    assert "each cell's mean ± std over its seeds: 0 and 1 (1 cell), 0 (1 cell);\nred" in title, title
    rows[1].update(seeds=[0, 1], fails=[False, False], verdicts=["learns", "learns"])
    assert "(mean ± std over seeds 0, 1; red" in study_figure("E1", rows).axes[0].get_title()


def test_the_seeds_note_groups_cells_by_their_seeds_most_seeds_first():
    from agents_free_training.plots import seeds_note
    # the E2 padding-scope folder as of 2026-12-19: reflect at three seeds, replicate and circular at two, the rest one
    by_cell = [[0]] * 7 + [[0, 1], [0, 1, 2], [1, 0]]
    note, long_note = seeds_note(by_cell)
    assert long_note and note == ("each cell's mean ± std over its seeds: 0, 1 and 2 (1 cell), 0 and 1 (2 cells), "
                                  "0 (7 cells)")
    assert seeds_note([[0, 2], [0]]) == ("each cell's mean ± std over its seeds: 0 and 2 (1 cell), 0 (1 cell)", True)
    assert seeds_note([[1], [1]]) == ("seed 1", False)
    assert seeds_note([[0], [1]]) == ("one run per cell, at seed 0 or 1", False)
    assert seeds_note([[0, 1, 2]] * 3) == ("mean ± std over seeds 0, 1, 2", False)


def test_a_flat_feature_map_panel_says_whether_it_is_constant_or_non_finite():
    """Without a note, a constant map (the zeros and ones rows under reflect padding) and an overflowed one look the
    same as a dark map with structure."""
    import torch

    from agents_free_training.plots import flat_map_note
    assert flat_map_note(torch.zeros(8, 8)) == "constant"
    assert flat_map_note(torch.full((8, 8), 3.5)) == "constant"
    assert flat_map_note(torch.tensor([[0.0, float("inf")], [1.0, 2.0]])) == "non-finite"
    assert flat_map_note(torch.tensor([[0.0, float("nan")], [0.0, 0.0]])) == "non-finite"
    assert flat_map_note(torch.tensor([[0.0, 1e-7], [0.0, 0.0]])) is None


def test_untrained_feature_maps_use_batch_statistics_so_exact_constant_inputs_draw_constant_maps(tmp_path):
    """Untrained models are drawn with batch statistics, as in training: eval mode's fresh running statistics (0 and 1)
    barely normalise, so a constant input under exact numerics would show a zero-padding border pattern that
    training never sees (a trained exact run's maps are exactly constant)."""
    pic = feature_map_picture(feature_map_grid(model_overrides={"norm_numerics": "exact"}), tmp_path / "maps.png")
    assert pic.path.stat().st_size > 10_000
    assert set(pic.sources.values()) == {"initialisation, batch statistics"}
    for mode in ("zeros", "reflect", "replicate", "circular"):
        for constant in ("zeros", "ones"):
            assert pic.flat[(constant, mode)] == ["constant"] * 3, (constant, mode, pic.flat[(constant, mode)])
        assert pic.flat[("visual", mode)] == [None] * 3 and pic.flat[("random", mode)] == [None] * 3


def test_a_norm_shift_draws_the_zero_padding_border_of_constant_inputs_and_the_title_names_it(tmp_path):
    """Under exact numerics a shifted constant input varies only where zero padding marks the border; the title must
    name the knobs given beside the grid (a shifted picture read like a plain one before)."""
    grid = feature_map_grid(model_overrides={"norm_numerics": "exact", "norm_shift_init": 0.01})
    pic = feature_map_picture(grid, tmp_path / "maps.png")
    for constant in ("zeros", "ones"):
        assert pic.flat[(constant, "zeros")] == [None] * 3
        for mode in ("reflect", "replicate", "circular"):
            assert pic.flat[(constant, mode)] == ["constant"] * 3, (constant, mode)
    assert "norm_numerics=exact, norm_shift_init=0.01" in pic.title


def test_a_cell_whose_seeds_disagree_says_so_under_its_bar():
    """A cell with one seed that learns and one that fails says so under its bar: one bar with a wide error bar alone
    would not show that one seed fails."""
    r = row("zeros", 109.4)
    r.update(seeds=[0, 1], verdicts=["learns", "fails"], fails=[False, True], P1_std=62.3)
    ax = study_figure("E1", [r, row("reflect", 66.1)]).axes[0]
    assert ax.get_xticklabels()[0].get_text() == "ones\nzeros\n1/2 seeds fail"
    assert ax.get_xticklabels()[1].get_text() == "ones\nreflect"


def test_a_long_title_stays_inside_the_figure():
    """A long title stays inside the figure, so the saved PNG does not cut it at the right edge."""
    first = row("zeros", 113.3)
    first.update(seeds=[0, 1], verdicts=["learns", "learns"], fails=[False, False], P1_std=1.4)
    fig = study_figure("E2", [first, row("reflect", 66.1)], "E2-precise-bn-cpu-sweep")
    box = title_box(fig)
    assert 0 <= box.x0 and box.x1 <= fig.bbox.width, (box, fig.bbox.width)


def test_a_three_group_seeds_note_stays_inside_the_figure():
    """The seeds' note of a padding-scope folder (three groups of cells) on its own line fits the figure's width."""
    rows = [row(mode, 110.0 + k) for k, mode in enumerate(("zeros", "reflect", "replicate", "circular"))]
    rows[1].update(seeds=[0, 1, 2], verdicts=["learns"] * 3, fails=[False] * 3, P1_std=1.0)
    rows[2].update(seeds=[0, 1], verdicts=["learns"] * 2, fails=[False] * 2, P1_std=1.0)
    fig = study_figure("E2", rows, "E2-backbone-cpu-sweep")
    box = title_box(fig)
    assert 0 <= box.x0 and box.x1 <= fig.bbox.width, (box, fig.bbox.width)
    assert fig.axes[0].get_title().count("\n") == 2


def test_e3_lines_are_not_drawn_in_the_red_that_marks_a_failing_cell():
    """E3's lines avoid red, which the title reserves for 'fails to encode position' (matplotlib's fourth default
    colour is red)."""
    from matplotlib.colors import to_hex

    from agents_free_training.plots import FAIL_COLOUR
    rows = [{**row(f"p={p}", 64.0 + p, fails=(mode == "circular" and p == 4)), "row": mode, "col": f"p={p}"}
            for mode in ("zeros", "reflect", "replicate", "circular") for p in (1, 2, 3, 4)]
    ax = study_figure("E3", rows).axes[0]
    lines = [c.lines[0] for c in ax.containers]  # each mode's errorbar: its data line
    assert len(lines) == 4 and to_hex(FAIL_COLOUR) not in {to_hex(line.get_color()) for line in lines}
    assert [c.get_label() for c in ax.containers][3] == "circular"
    assert to_hex(lines[3].get_color()) != "#d62728"  # not matplotlib's default red
    marks = [c for c in ax.collections if c.get_offsets().shape == (1, 2)]  # the failing cell's red x
    assert len(marks) == 1 and tuple(marks[0].get_offsets()[0]) == (4, 68.0)
    assert to_hex(marks[0].get_facecolor()[0]) == to_hex(FAIL_COLOUR)
    assert "red x: fails to encode position" in ax.get_title()


def test_e3_has_a_panel_zoomed_to_its_cells():
    """E3 has a panel zoomed to its cells: on an axis reaching to the constant predictor's line, cells a few P1 apart
    lie on one another. The zoom panel's axis spans the cells (error bars included) and not the constant's line,
    and its modes sit apart at each p."""
    rows = [{**row(f"p={p}", 64.0 + 0.1 * p + 0.2 * k), "row": mode, "col": f"p={p}", "seeds": [0, 1],
             "P1_std": 0.3}
            for k, mode in enumerate(("zeros", "reflect", "replicate", "circular")) for p in (1, 2, 3, 4)]
    fig = study_figure("E3", rows)
    assert len(fig.axes) == 2
    full, zoom = fig.axes
    bottom, top = zoom.get_ylim()
    assert bottom <= 64.1 - 0.3 and 64.4 + 0.6 + 0.3 <= top < 150.7 and top - bottom < 5, (bottom, top)
    assert full.get_ylim()[1] > 150.7  # the left panel still shows the constant predictor
    xs = [c.lines[0].get_xdata()[0] for c in zoom.containers]  # each mode's point at p = 1
    assert len(set(xs)) == 4 and max(xs) - min(xs) < 0.5
    FigureCanvasAgg(fig).draw()


def test_the_legend_covers_no_bar():
    """The legend covers no bar, even when overflowed cells' labels take the left corners and the constant predictor's
    line the top (where matplotlib's "best" place lands on a bar)."""
    rows = [row(f"{c}-{m}", math.nan, True, "eval overflow")
            for c in ("zeros", "ones") for m in ("reflect", "replicate", "circular")]
    rows += [row("random-zeros", 66.1), row("random-reflect", 141.6, True, "fails"), row("random-replicate", 108.1),
             row("random-circular", 150.8, True, "fails")]
    fig = study_figure("E1", rows, "E1-backbone-cpu-sweep")
    renderer = drawn(fig)
    ax = fig.axes[0]
    legend = ax.get_legend().get_window_extent(renderer)
    bars = [p.get_window_extent(renderer) for p in ax.patches if p.get_height() > 0]
    assert len(bars) == 4
    assert not [b for b in bars if b.overlaps(legend)], legend
    assert 0 <= legend.x0 and legend.x1 <= fig.bbox.width and legend.y1 <= fig.bbox.height


def test_the_model_pictures_draw_what_they_are_handed(tmp_path):
    """feature_map_picture and trajectory_picture take arrays, not models or datasets: a hand-made grid and hand-made
    paths are drawn as given (a constant channel is marked, a varying one is not)."""
    import torch

    maps = {("ones", "zeros"): torch.stack([torch.ones(4, 4), torch.arange(16.0).view(4, 4)])}  # [2, 4, 4]
    grid = FeatureMapGrid("simb", 0, ("ones",), ("zeros",), 2, torch.tensor([[0.0, 0.0, 8.0, 8.0]]), maps,
                          {("ones", "zeros"): "trained 5 steps"}, {"norm_numerics": "exact"})
    pic = feature_map_picture(grid, tmp_path / "maps.png")
    assert pic.flat == {("ones", "zeros"): ["constant", None]} and pic.path.stat().st_size > 1000
    assert "trained 5 steps" in pic.title and "norm_numerics=exact" in pic.title
    centres = torch.linspace(2, 12, 6 * 2 * 2).view(6, 2, 2)  # [L, N, 2] px
    panels = TrajectoryPanels(torch.zeros(16, 16, 3, dtype=torch.uint8), centres, 4, 2, [centres[4:] + 1], ["a"], [3])
    assert trajectory_picture(panels, tmp_path / "paths.png").stat().st_size > 1000
