"""The README's main job: generate SimB, train two contrasting study cells briefly, evaluate both, draw trajectories."""

from __future__ import annotations

import json
import time
from pathlib import Path

from envs.atomic_files import atomic_write_text

from .evaluate import evaluate_run
from .figure_data import trajectory_panels
from .plots import trajectory_picture
from .run_config import resolve_config
from .run_dir import run_name
from .trainer import Trainer

DEMO_CELLS = {
    # The baseline: visual input, so the map carries the balls' appearance and position.
    "visual-zeros": {"hourglass_input": "visual", "padding_mode": "zeros"},
    # Fresh noise instead of the image, and a padding without borders: nothing in the hourglass tells positions.
    # (ones + replicate makes the map exactly constant, and BatchNorm's eval mode then diverges: see the README.)
    "random-circular": {"hourglass_input": "random", "padding_mode": "circular"},
}

DEMO_PROTOCOL = dict(protocol="cpu", batch_size=16, steps=300, t_pred=10, train_videos=200, test_videos=20,
                     warmup_steps=30, eval_window_stride=8, checkpoint_every=50, log_every=10)
"""Small enough for a laptop CPU in minutes; large enough that the two cells come apart."""


def run_demo(out: str | Path = "demo", steps: int | None = None, progress: bool = True, extra: dict | None = None) -> dict:
    """Train and evaluate the two demo cells under `out`, draw their predicted paths; returns the summary."""
    out = Path(out)
    t0 = time.time()
    base = {**DEMO_PROTOCOL, "data_root": str(out / "data"), **(extra or {})}
    if steps is not None:
        base["steps"] = steps
    configs = {name: resolve_config({**base, "model": knobs}) for name, knobs in DEMO_CELLS.items()}
    results, run_dirs = {}, []
    for name, cfg in configs.items():
        run_dir = out / "runs" / run_name(cfg)
        if progress:
            print(f"== {name}: {cfg.steps} steps of batch {cfg.batch_size} on {cfg.train_videos} SimB videos")
        Trainer(cfg, run_dir, progress=progress).run()
        results[name] = evaluate_run(run_dir, progress=progress)
        run_dirs.append(run_dir)
    titles = [f"{name}: P1 {r['P1']:.1f} ({r['verdict']}; constant predictor {r['P1_constant']:.1f})"
              for name, r in results.items()]
    picture = trajectory_picture(trajectory_panels(run_dirs, titles=titles), out / "trajectories.png")
    summary = {"cells": {k: {m: v[m] for m in ("P1", "P2", "P1_constant", "P2_constant", "fails_to_encode_position")}
                         for k, v in results.items()},
               "wall_time_s": round(time.time() - t0, 1), "picture": str(picture)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def format_side_by_side(summary: dict) -> str:
    names = list(summary["cells"])
    w = max(len(n) for n in names) + 2
    lines = [f"{'cell':<{w}}{'P1':>9}{'P2':>9}   verdict"]
    for n in names:
        r = summary["cells"][n]
        verdict = "fails to encode position" if r["fails_to_encode_position"] else "encodes position"
        lines.append(f"{n:<{w}}{r['P1']:>9.2f}{r['P2']:>9.2f}   {verdict}")
    any_r = summary["cells"][names[0]]
    lines.append(f"{'constant':<{w}}{any_r['P1_constant']:>9.2f}{any_r['P2_constant']:>9.2f}   (predicts the mean centre)")
    return "\n".join(lines)
