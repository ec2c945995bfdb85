"""simb from Python: train one tiny cell, evaluate it, and plot one predicted trajectory against the true one.

    PYTHONPATH=. python examples/quickstart.py OUT_DIR [STEPS]

tests/test_quickstart.py runs it at a few steps, so it cannot rot.
"""

from __future__ import annotations

import sys
from pathlib import Path


def quickstart(out_dir: str, steps: int = 300) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents_free_training.batches import EvalWindows
    from agents_free_training.evaluate import evaluate_run
    from agents_free_training.predict import load_run, predict_trajectories
    from agents_free_training.run_config import resolve_config
    from agents_free_training.trainer import Trainer

    out = Path(out_dir)
    # One cell of the study: the tiny protocol (seconds), random hourglass input, zero padding.
    cfg = resolve_config({"protocol": "tiny", "steps": steps, "data_root": str(out / "data"), "threads": 1,
                          "model": {"hourglass_input": "random", "padding_mode": "zeros"}})
    Trainer(cfg, out / "run", progress=False).run()
    results = evaluate_run(out / "run", progress=False)  # also written to run/results.json
    print(f"P1 {results['P1']:.1f} (constant predictor {results['P1_constant']:.1f}), P2 {results['P2']:.1f}")

    run = load_run(out / "run")
    pixels, boxes = next(EvalWindows(run.config, progress=False).batches(1))  # one test window: [1, L, H, W, 3]
    t_ref = run.config.t_ref
    pred = predict_trajectories(run, pixels[:, :t_ref], boxes[:, :t_ref], num_steps=20)
    true_centres = (boxes[0, t_ref : t_ref + 20, :, :2] + boxes[0, t_ref : t_ref + 20, :, 2:]) / 2  # [20, N, 2]

    fig, ax = plt.subplots(figsize=(4, 4))
    ax.imshow(pixels[0, t_ref - 1].numpy())  # the last reference frame
    for n in range(pred.centres.shape[2]):
        line = ax.plot(*true_centres[:, n].T, "-", lw=1.5, label="true" if n == 0 else None)[0]
        ax.plot(*pred.centres[0, :, n].T, "--", color=line.get_color(), lw=1.5, label="predicted" if n == 0 else None)
    ax.set_title(f"20 steps after the reference frames (P1 {results['P1']:.0f})", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_axis_off()
    fig.savefig(out / "prediction.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return {"results": results, "prediction": pred, "plot": out / "prediction.png"}


if __name__ == "__main__":
    quickstart(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 300)
