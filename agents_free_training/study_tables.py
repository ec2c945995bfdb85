"""The study's tables as text, from summary.json rows (study.collect): import-light (no torch), so the findings
command and the report write the same cells."""

from __future__ import annotations

import math
import statistics


def constant_by_dataset(rows: list[dict]) -> dict[str, float]:
    """Dataset (preset) -> the constant predictor's P1 on its test set, over the rows that have one. Two presets'
    test sets differ (SimB-Split's constant reads 129.3, SimB's 150.7), so one mean over both would be neither's."""
    by: dict[str, list[float]] = {}
    for r in rows:
        if r["P1_constant"] is not None:
            by.setdefault(r.get("dataset", "simb"), []).append(r["P1_constant"])
    return {name: statistics.fmean(values) for name, values in by.items()}


def every_seed_overflowed(row: dict) -> bool:
    """True when a study row (study.collect) has no P1 to show: every seed's evaluation overflowed, or its P1 is not
    finite. The report's table and its plot both print such a cell as 'eval overflow', never as a number."""
    verdicts = row.get("verdicts") or []
    return not math.isfinite(row["P1"]) or (bool(verdicts) and all(v == "eval overflow" for v in verdicts))


def cell_text(row: dict, key: str) -> str:
    if row[key] is None:
        return "–"
    verdicts = row["verdicts"]
    if every_seed_overflowed(row):
        return f"eval overflow ✗ ({len(verdicts)}/{len(verdicts)} seeds)" if len(verdicts) > 1 else "eval overflow ✗"
    read = [v for v in verdicts if v != "eval overflow"]
    fail = " ✗" if all(v == "fails" for v in read) else ""
    spread = f" ± {row[key + '_std']:.1f}" if len(read) > 1 else ""
    notes = [f"{read.count('fails')}/{len(verdicts)} seeds fail"] if "fails" in read and "learns" in read else []
    if len(read) < len(verdicts):
        notes.append(f"{len(verdicts) - len(read)}/{len(verdicts)} seeds eval overflow")
    return f"{row[key]:.1f}{spread}{fail}" + (f" ({'; '.join(notes)})" if notes else "")


def seeds_text(row: dict) -> str:
    """Each seed's P1 ('s0 65.2, s1 138.2 ✗'); an overflowed seed reads 'overflow', a failing one has ✗."""
    if not row["seeds"]:
        return "–"
    parts = []
    for seed, p1, v in zip(row["seeds"], row["P1_by_seed"], row["verdicts"]):
        parts.append(f"s{seed} " + ("overflow" if v == "eval overflow" else f"{p1:.1f}" + (" ✗" if v == "fails" else "")))
    return ", ".join(parts)


def table_markdown(rows: list[dict], key: str) -> str:
    """The experiment's grid (rows: hourglass input or preset, columns: padding); key 'P1', 'P2', 'P1_by_seed' or
    'cell' (each cell's name, as `simb study --cells` takes it)."""
    fmt = (seeds_text if key == "P1_by_seed" else (lambda row: f"`{row['cell']}`") if key == "cell"
           else (lambda row: cell_text(row, key)))
    row_labels = list(dict.fromkeys(r["row"] for r in rows))
    col_labels = list(dict.fromkeys(r["col"] for r in rows))
    by = {(r["row"], r["col"]): r for r in rows}
    lines = ["| | " + " | ".join(col_labels) + " |", "|---" * (len(col_labels) + 1) + "|"]
    for rl in row_labels:
        cells = [fmt(by[(rl, cl)]) if (rl, cl) in by else "" for cl in col_labels]
        lines.append(f"| {rl} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cell_words(cell: str, sep: str = " x ") -> str:
    """A cell as a table or plot names it: its input and padding mode (simb-border-visual-zeros-p1-bias -> visual x
    zeros); the preset and the bias are the study's."""
    for preset in ("simb-border-", "simb-split-", "simb-"):
        if cell.startswith(preset):
            cell = cell.removeprefix(preset)
            break
    return cell.removesuffix("-p1-bias").replace("-", sep, 1)
