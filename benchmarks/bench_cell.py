"""Wall time of one study cell end to end: cpu-sweep protocol, fresh data root, as `simb study` runs a cell.

Times the phases a cell pays for in order: generating its train and test datasets (first use, in a fresh temporary
data root), training (400 steps of batch 32 with its data worker and checkpoints), and evaluation (P1/P2 on every
4th test window, T_pred 40). Prints each phase and, last, `cell_minutes=X` for the whole. The cell is visual input
with zero padding at the default precision unless flags say otherwise; --quick runs the tiny protocol instead (a
smoke test, not a measurement).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents_free_training.batches import ensure_dataset  # noqa: E402
from agents_free_training.evaluate import evaluate_run  # noqa: E402
from agents_free_training.run_config import CHOICES, resolve_config  # noqa: E402
from agents_free_training.run_dir import run_name  # noqa: E402
from agents_free_training.trainer import Trainer  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--precision", choices=CHOICES["precision"], default=None,
                   help="default: TrainConfig's default precision")
    p.add_argument("--hourglass-input", default="visual")
    p.add_argument("--padding-mode", default="zeros")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: the protocol's)")
    p.add_argument("--quick", action="store_true", help="the tiny protocol (smoke test, not a measurement)")
    a = p.parse_args()
    overrides = {"protocol": "tiny" if a.quick else "cpu-sweep", "seed": a.seed,
                 "model": {"hourglass_input": a.hourglass_input, "padding_mode": a.padding_mode}}
    for name in ("precision", "threads"):
        if getattr(a, name) is not None:
            overrides[name] = getattr(a, name)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = resolve_config({**overrides, "data_root": str(Path(tmp) / "data")})
        run_dir = Path(tmp) / "runs" / run_name(cfg)
        print(f"cell {run_name(cfg)}: {cfg.steps} steps of batch {cfg.batch_size}, precision {cfg.precision}, "
              f"{cfg.threads} torch threads, {cfg.data_workers} data worker(s), OMP_WAIT_POLICY="
              f"{os.environ.get('OMP_WAIT_POLICY', 'unset')}", flush=True)
        t0 = time.perf_counter()
        ensure_dataset(cfg, "train", progress=False)
        ensure_dataset(cfg, "test", progress=False)
        t1 = time.perf_counter()
        print(f"data generation (train {cfg.train_videos} + test {cfg.test_videos} videos of {cfg.frames} frames): "
              f"{t1 - t0:.1f} s", flush=True)
        result = Trainer(cfg, run_dir, progress=False).run()
        t2 = time.perf_counter()
        print(f"training: {t2 - t1:.1f} s ({result.samples_per_s:.1f} samples/s in the steps, data wait "
              f"{100 * result.data_wait_fraction:.1f}% of step time)", flush=True)
        results = evaluate_run(run_dir, progress=False)
        t3 = time.perf_counter()
        print(f"evaluation ({results['windows']} windows, T_pred {results['eval_t_pred']}): {t3 - t2:.1f} s; "
              f"P1 {results['P1']:.2f} (constant predictor {results['P1_constant']:.2f})", flush=True)
    print(f"whole cell: {t3 - t0:.1f} s")
    print(f"cell_minutes={(t3 - t0) / 60:.2f}")


if __name__ == "__main__":
    main()
