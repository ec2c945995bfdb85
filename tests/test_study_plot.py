"""The study's P1 plot: every finished cell has a visible slot, an eval overflow included, and the title names the
study's folder (a follow-up's report must not read as the experiment's own)."""

from __future__ import annotations

import math

from agents_free_training.plots import study_figure, study_plot


def row(col: str, p1: float | None, fails: bool = False) -> dict:
    return {"cell": f"simb-ones-{col}-p1-bias", "row": "ones", "col": col, "seeds": [0] if p1 is not None else [],
            "P1": p1, "P1_std": 0.0, "P1_constant": 150.7, "fails": [fails] if p1 is not None else [],
            "verdicts": []}


def test_an_overflowed_last_cell_keeps_its_slot_and_label_inside_the_axes():
    """The defect: with the last cell's P1 not finite, the axes ended at the last finite bar, and that cell's
    'eval overflow' label sat on the right edge, half outside."""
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
