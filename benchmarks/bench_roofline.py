"""How fast a cpu-sweep cell could be on this machine: its floating-point work against the CPU's measured peak.

Counts the FLOPs of one cpu-sweep cell with torch's FlopCounterMode (agents_free_training/flops.py) (convolutions and matrix products, forward and
backward; RoIAlign, norms, activations and Adam are not counted, so the count is a lower bound): one real training
step of batch 32 times the protocol's steps, plus one evaluation forward per test window. Then measures what this
machine's cores reach on the best case for its math libraries, a large float32 matrix product (oneDNN/MKL run the
model's convolutions at or below that rate), at 1 thread and at all cores, and what a real training step reaches.
Prints every reading and, last, `cell_minutes_floor=X`: the cell's counted training and evaluation FLOPs divided by
the all-core matrix-product rate, i.e. the time below which no float32 implementation of this model on this machine
can go without doing less arithmetic. Issue 10's target is 1.5 min a cell.

The machine is shared: pause other jobs while it runs (it takes about a minute), or read its rates as lower bounds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from agents_free_training.flops import eval_window_flops, eval_windows, fake_batch, train_step_flops  # noqa: E402
from agents_free_training.run_config import resolve_config  # noqa: E402
from agents_free_training.run_dir import build_model  # noqa: E402
from agents_free_training.seeds import random_input_seed  # noqa: E402
from agents_free_training.trainer import make_optimizer, train_step  # noqa: E402

TARGET_CELL_MINUTES = 1.5
"""Issue 10's target for one cpu-sweep cell on this 2-core machine."""


def matmul_gflops(threads: int, n: int, repeats: int) -> float:
    """Float32 GFLOP/s of an n x n matrix product on `threads` threads, from the fastest repeat: a ceiling, and
    other jobs on the machine only ever slow a repeat down."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)  # first call: library set-up, page faults
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(times) / 1e9


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=2048, help="matrix size of the peak measurement")
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--train-steps", type=int, default=3, help="timed real training steps (after one warm-up)")
    p.add_argument("--quick", action="store_true", help="small sizes and one repeat (smoke test, not a measurement)")
    a = p.parse_args()
    if a.quick:
        a.n, a.repeats, a.train_steps = 256, 1, 1
    cores = os.cpu_count() or 1
    cfg = resolve_config({"protocol": "tiny" if a.quick else "cpu-sweep"})
    step_flops = train_step_flops(cfg)
    windows = eval_windows(cfg)
    eval_flops = eval_window_flops(cfg) * windows
    cell_flops = cfg.steps * step_flops + eval_flops
    print(f"protocol {cfg.protocol}: one training step (batch {cfg.batch_size}, T_pred {cfg.t_pred}, forward + "
          f"backward) {step_flops / 1e9:.1f} GFLOP, {step_flops / cfg.batch_size / 1e9:.2f} GFLOP a sample; "
          f"{cfg.steps} steps {cfg.steps * step_flops / 1e12:.2f} TFLOP; evaluation ({windows} windows, T_pred "
          f"{cfg.eval_t_pred}) {eval_flops / 1e12:.2f} TFLOP; the cell {cell_flops / 1e12:.2f} TFLOP (counted: "
          f"convolutions and matrix products)", flush=True)

    peak_1 = matmul_gflops(1, a.n, a.repeats)
    peak_all = matmul_gflops(cores, a.n, a.repeats)
    print(f"float32 {a.n} x {a.n} matrix product: {peak_1:.1f} GFLOP/s on 1 thread, {peak_all:.1f} GFLOP/s on "
          f"{cores} threads (fastest of {a.repeats})", flush=True)

    model = build_model(cfg).train()
    model.reseed_random_input(random_input_seed(cfg.seed, "train"))
    opt = make_optimizer(model, cfg)
    pixels, boxes = fake_batch(cfg.batch_size, cfg.t_ref + cfg.t_pred)
    torch.set_num_threads(cores)
    train_step(model, opt, cfg, 1, pixels, boxes)  # warm-up at this thread count
    times = []
    for step in range(a.train_steps):
        t = time.perf_counter()
        train_step(model, opt, cfg, 2 + step, pixels, boxes)
        times.append(time.perf_counter() - t)
    achieved = step_flops / statistics.median(times) / 1e9
    print(f"real training step on {cores} threads: {statistics.median(times):.2f} s (median of {a.train_steps}), "
          f"{achieved:.1f} GFLOP/s counted, {100 * achieved / peak_all:.0f}% of the matrix-product rate; "
          f"{cfg.batch_size / statistics.median(times):.1f} samples/s", flush=True)

    floor = cell_flops / (peak_all * 1e9) / 60
    needed = cell_flops / (TARGET_CELL_MINUTES * 60) / 1e9
    print(f"a {TARGET_CELL_MINUTES}-min cell needs {needed:.0f} GFLOP/s sustained over training and evaluation alone "
          f"(data generation and checkpoints excluded): {needed / peak_all:.2f}x this machine's all-core "
          f"matrix-product rate")
    print(f"cell_minutes_floor={floor:.2f}")


if __name__ == "__main__":
    main()
