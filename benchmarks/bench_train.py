"""Training speed of RPCIN on 64 x 64 SimB (T_pred = 20) at batch 16 and 64, fp32 and bf16, with the share of step time spent waiting for data.

Runs the real trainer's pieces: windows gathered from a generated dataset by the worker process of TrainBatches
(flips included), the model's forward and backward (under bf16 autocast for precision bf16), Adam. The machine is
shared, so the four (batch, precision) figures are measured in alternation, `--rounds` times each, and every reading
is printed with its median. Then the published code's figures on this machine class for comparison (quoted from
rpcin-reference.md, not measured here: the published code is not part of this project), and last
`samples_per_s_b64=X`: the median at batch 64 for the default precision (TrainConfig.precision, as resolved here).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from agents_free_training.batches import TrainBatches  # noqa: E402
from agents_free_training.run_config import bf16_support, resolve_config  # noqa: E402
from agents_free_training.run_dir import build_model  # noqa: E402
from agents_free_training.seeds import random_input_seed  # noqa: E402
from agents_free_training.trainer import make_optimizer, train_step  # noqa: E402

PUBLISHED = {16: 23.0, 64: 30.0}
"""Samples/s of the published RPCIN code on a 2-core CPU (rpcin-reference.md)."""


def measure(batch: int, precision: str, steps: int, warmup: int, data_root: str, threads: int) -> tuple[float, float]:
    """Samples/s of the trainer's own train_step over `steps` steps after `warmup`, and the data-wait share."""
    cfg = resolve_config({"protocol": "cpu", "batch_size": batch, "t_pred": 20, "steps": warmup + steps,
                          "train_videos": 64, "data_root": data_root, "threads": threads, "precision": precision})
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
    p.add_argument("--steps", type=int, default=8, help="timed steps per measurement")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds over (batch, precision)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="1 round of 2 timed steps after 1 warm-up")
    a = p.parse_args()
    if a.quick:
        a.steps, a.warmup, a.rounds = 2, 1, 1
    default = resolve_config({}).precision
    precisions = ["fp32", "bf16"] if bf16_support()[0] else ["fp32"]
    if len(precisions) == 1:
        print(f"bf16: not measured, this CPU has no bf16 support ({bf16_support()[1]})")
    readings: dict[tuple[int, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            for batch in (16, 64):
                for precision in precisions:
                    sps, wait = measure(batch, precision, a.steps, a.warmup, tmp, a.threads)
                    readings.setdefault((batch, precision), []).append(sps)
                    print(f"round {r + 1}: batch {batch:>3} {precision}: {sps:7.1f} samples/s, waiting for data "
                          f"{100 * wait:.1f}% of step time ({a.steps} timed steps after {a.warmup} warm-up, "
                          f"{a.threads} torch threads + 1 data worker)", flush=True)
    medians = {k: statistics.median(v) for k, v in readings.items()}
    for (batch, precision), v in readings.items():
        print(f"batch {batch:>3} {precision}: median {medians[batch, precision]:7.1f} samples/s of "
              f"{', '.join(f'{x:.1f}' for x in v)}; {medians[batch, precision] / PUBLISHED[batch]:.2f}x the published "
              f"code's {PUBLISHED[batch]:.0f} samples/s (quoted, not measured here)")
    for batch in (16, 64):
        if (batch, "bf16") in medians:
            print(f"batch {batch:>3}: bf16 / fp32 = {medians[batch, 'bf16'] / medians[batch, 'fp32']:.2f}")
    print(f"default precision here: {default}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}")
    print(f"samples_per_s_b64={medians[64, default]:.1f}")


if __name__ == "__main__":
    main()
