"""The study's learning curve: P1 against training steps for a few cells, each point a run with its own schedule."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from envs.atomic_files import atomic_write_text

from .errors import StudyError
from .plots import learning_curve_plot
from .run_config import TrainConfig
from .run_dir import CONFIG, RESULTS, read_json, read_run_config

CURVE_CELLS = [("random", "circular"), ("visual", "circular")]
"""(hourglass_input, padding_mode) of the curve: the row that trains slowly at cpu-sweep, and its visual baseline."""


def curve_runs(run_dirs: list[Path]) -> list[tuple[TrainConfig, dict]]:
    """(config, eval results) of every evaluated run directly under the given runs/ directories."""
    runs = []
    for parent in run_dirs:
        if not Path(parent).is_dir():
            raise StudyError(f"runs={str(parent)!r}: not a directory")
        for run in sorted(Path(parent).iterdir()):
            if (run / CONFIG).exists() and (run / RESULTS).exists():
                results = read_json(run / RESULTS, "results file").get("eval")
                if results is not None:
                    runs.append((read_run_config(run), {**results, "run": run.name}))
    return runs


def curve_label(cfg: TrainConfig) -> str:
    m = cfg.model
    return f"{m.hourglass_input} x {m.padding_mode}"


def learning_curve_report(out: Path, run_dirs: list[Path], cells: list[tuple[str, str]], seed: int = 0,
                          protocol: str = "cpu-sweep") -> Path:
    """report.md, curve.json and curve_P1.png under `out` for the (hourglass_input, padding_mode) cells, from the
    runs found under `run_dirs` (the curve's own runs and the study's shorter ones) of that seed and protocol, with
    every other knob at the study's E1 values (SimB, p = 1, bias, native numerics)."""
    out = Path(out)
    wanted = set(cells)
    points: dict[str, list[tuple[int, float]]] = {}
    rows, constants, batches = [], [], set()
    for cfg, r in curve_runs(run_dirs):
        m = cfg.model
        if ((m.hourglass_input, m.padding_mode) not in wanted or cfg.seed != seed or cfg.protocol != protocol
                or cfg.preset != "simb" or m.padding_size != 1 or not m.hourglass_bias
                or m.norm_numerics != "native" or m.padding_scope != "hourglass"):
            continue
        label = curve_label(cfg)
        points.setdefault(label, []).append((cfg.steps, r["P1"]))
        constants.append(r["P1_constant"])
        batches.add(cfg.batch_size)
        rows.append({"cell": label, "steps": cfg.steps, "P1": r["P1"], "P2": r["P2"], "P1_constant": r["P1_constant"],
                     "verdict": r.get("verdict"), "run": r["run"],
                     "train_wall_time_s": r.get("train_wall_time_s")})
    if not rows:
        raise StudyError(f"runs={[str(p) for p in run_dirs]}: no evaluated runs of the curve's cells "
                         f"{sorted(wanted)} at seed {seed}, protocol {protocol}")
    rows.sort(key=lambda x: (x["cell"], x["steps"]))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "curve.json", json.dumps(rows, indent=1))
    constant = statistics.fmean(constants)
    title = f"P1 against training ({protocol} schedule stretched; seed {seed}; SimB, bias, p = 1)"
    if len(batches) > 1:
        raise StudyError(f"runs: the curve's runs have several batch sizes ({sorted(batches)}); keep one")
    plot = learning_curve_plot(points, constant, out / "curve_P1.png", title, batches.pop())
    lines = ["# Learning curve: P1 (1000 x squared centre error) against training steps", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M')}; seed {seed}; protocol {protocol} with --steps changed "
             f"(warm-up 50 steps, cosine decay and the tau ramp follow each run's own length). Constant predictor "
             f"P1 {constant:.1f}; a run fails to encode position above {0.9 * constant:.1f}.", "",
             "| cell | steps | P1 | P2 | verdict | P1 / constant | run |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['cell']} | {r['steps']:,} | {r['P1']:.1f} | {r['P2']:.1f} | {r['verdict']} | "
              f"{r['P1'] / r['P1_constant']:.2f} | {r['run']} |" for r in rows]
    lines += ["", f"![learning curve]({plot.name})", ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))
    return report
