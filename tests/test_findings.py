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
