"""The README's main job: generate SimB, train two contrasting study cells briefly, evaluate both, draw trajectories."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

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
    from .run_config import resolve_config
    from .evaluate import evaluate_run
    from .trainer import Trainer

    out = Path(out)
    t0 = time.time()
    base = {**DEMO_PROTOCOL, "data_root": str(out / "data"), **(extra or {})}
    if steps is not None:
        base["steps"] = steps
    results = {}
    for name, knobs in DEMO_CELLS.items():
        cfg = resolve_config({**base, "model": knobs})
        run_dir = out / "runs" / name
        if progress:
            print(f"== {name}: {cfg.steps} steps of batch {cfg.batch_size} on {cfg.train_videos} SimB videos")
        Trainer(cfg, run_dir, progress=progress).run()
        results[name] = evaluate_run(run_dir, progress=progress)
    picture = trajectory_picture(out / "runs", list(DEMO_CELLS), out / "trajectories.png")
    summary = {"cells": {k: {m: v[m] for m in ("P1", "P2", "P1_constant", "P2_constant", "fails_to_encode_position")}
                         for k, v in results.items()},
               "wall_time_s": round(time.time() - t0, 1), "picture": str(picture)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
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


@torch.no_grad()
def trajectory_picture(runs: Path, names: list[str], out: Path, window: int = 0) -> Path:
    """One test window: the first frame, the true centre paths, and each model's predicted paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .batches import EvalWindows
    from .trainer import load_trained_model, normalise_boxes, to_model_frames

    models = [load_trained_model(runs / n) for n in names]
    cfg = models[0][1]
    windows = EvalWindows(cfg, progress=False)
    pixels, boxes = next(windows.batches(window + 1))
    pixels, boxes = pixels[window : window + 1], boxes[window : window + 1]
    H, W = cfg.model.image_height, cfg.model.image_width
    truth = normalise_boxes(boxes[:, cfg.t_ref :], H, W)[0]  # [T, N, 4]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.4))
    styles = ["o-", "s-", "^-"]
    for ax, name, (model, mcfg, step) in zip(axes, names, models):
        torch.manual_seed(0)
        pred = model(to_model_frames(pixels[:, : cfg.t_ref]), boxes[:, : cfg.t_ref], cfg.eval_t_pred)[0]  # [T, N, 4]
        ax.imshow(pixels[0, cfg.t_ref - 1].numpy(), extent=(0, W, H, 0))
        for i in range(truth.shape[1]):
            colour = ["r", "lime", "deepskyblue", "y", "c", "m"][i % 6]
            ax.plot(truth[:, i, 0] * W, truth[:, i, 1] * H, "-", color=colour, lw=1.5, alpha=0.9)
            ax.plot(pred[:, i, 0] * W, pred[:, i, 1] * H, styles[i % 3][0] + "--", color=colour, ms=2.5, lw=1)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_title(f"{name} ({step} steps)\nsolid: truth, dashed: predicted ({cfg.eval_t_pred} steps)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")  # two-line titles: tight_layout alone clipped their top
    plt.close(fig)
    return out
