"""Training speed of RPCIN on 64 x 64 SimB (T_pred = 20) at batch 16 and 64, with the share of step time spent waiting for data.

Runs the real trainer's pieces: windows gathered from a generated dataset by the worker process of TrainBatches
(flips included), the model's forward and backward, Adam. Prints samples/s per batch size, the data-wait share,
the published code's figures on this machine class for comparison (quoted from rpcin-reference.md, not measured
here: the published code is not part of this project), and last `samples_per_s_b64=X`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from agents_free_training.batches import TrainBatches  # noqa: E402
from agents_free_training.run_config import resolve_config  # noqa: E402
from agents_free_training.run_dir import build_model  # noqa: E402
from agents_free_training.seeds import random_input_seed  # noqa: E402
from agents_free_training.trainer import make_optimizer, train_step  # noqa: E402

PUBLISHED = {16: 23.0, 64: 30.0}
"""Samples/s of the published RPCIN code on a 2-core CPU (rpcin-reference.md)."""


def measure(batch: int, steps: int, warmup: int, data_root: str, threads: int) -> tuple[float, float]:
    """Samples/s of the trainer's own train_step over `steps` steps after `warmup`, and the data-wait share."""
    cfg = resolve_config({"protocol": "cpu", "batch_size": batch, "t_pred": 20, "steps": warmup + steps,
                          "train_videos": 64, "data_root": data_root, "threads": threads})
    torch.set_num_threads(threads)
    model = build_model(cfg).train()
    model.reseed_random_input(random_input_seed(cfg.seed, "train"))
    opt = make_optimizer(model, cfg)
    batches = TrainBatches(cfg, progress=False)
    t_start, waited = None, 0.0
    for step, (pixels, boxes) in batches.iterate(0):
        if step == warmup:
            t_start, waited = time.perf_counter(), 0.0
        elif t_start is not None:
            waited += batches.last_wait_s
        train_step(model, opt, cfg, step, pixels, boxes)
    elapsed = time.perf_counter() - t_start
    batches.close()
    return steps * batch / elapsed, waited / elapsed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=12, help="timed steps per batch size")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="3 timed steps, 1 warm-up")
    a = p.parse_args()
    if a.quick:
        a.steps, a.warmup = 3, 1
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for batch in (16, 64):
            sps, wait = measure(batch, a.steps, a.warmup, tmp, a.threads)
            results[batch] = sps
            print(f"batch {batch:>3}: {sps:7.1f} samples/s, waiting for data {100 * wait:.1f}% of step time "
                  f"({a.steps} timed steps after {a.warmup} warm-up, {a.threads} torch threads + 1 data worker)")
        for batch, sps in results.items():
            print(f"batch {batch:>3}: {sps / PUBLISHED[batch]:.2f}x the published code's {PUBLISHED[batch]:.0f} samples/s "
                  f"(quoted, not measured here)")
        print(f"samples_per_s_b64={results[64]:.1f}")


if __name__ == "__main__":
    main()
