"""Does torch.compile make RPCIN training faster on this CPU, and how far does it move the numbers?

Two copies of one model (same initialisation, same batches) train side by side: eager, and wrapped in
`torch.compile` (inductor, default mode). Their steps alternate, so a shared, noisy machine slows both alike. Prints
the compile time (first compiled step), every pair of step times, the losses of the first steps and the largest
relative parameter difference after the timed steps, then, last, `compiled_speedup=X`: the median of eager step
time / compiled step time (above 1: compiled is faster). simb keeps eager: see the README's Numbers.
"""

from __future__ import annotations

import argparse
import copy
import statistics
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


def largest_relative_difference(a: torch.nn.Module, b: torch.nn.Module) -> float:
    """max over parameter tensors of max|a - b| / max|b|."""
    return max(((x - y).abs().max() / y.abs().max().clamp_min(1e-12)).item()
               for x, y in zip(a.state_dict().values(), b.state_dict().values()) if x.is_floating_point())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--input", default="visual", help="hourglass input of the cell (default visual)")
    p.add_argument("--batch", type=int, default=32, help="batch size (default 32, the cpu-sweep protocol's)")
    p.add_argument("--rounds", type=int, default=12, help="timed (eager, compiled) step pairs (default 12)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a study cell)")
    p.add_argument("--quick", action="store_true", help="batch 4, 2 rounds (a smoke test; compiling still takes minutes)")
    a = p.parse_args()
    if a.quick:
        a.batch, a.rounds = 4, 2
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = resolve_config({"protocol": "cpu", "batch_size": a.batch, "t_pred": 20, "steps": 400, "train_videos": 64,
                              "data_root": tmp, "threads": a.threads, "precision": "fp32",
                              "model": {"hourglass_input": a.input}})
        batches = TrainBatches(cfg, progress=False)
        data = []
        for _, (pixels, boxes) in batches.iterate(0):
            data.append((pixels.clone(), boxes.clone()))
            if len(data) == 4:
                break
        batches.close()
    base = build_model(cfg).train()
    base.reseed_random_input(random_input_seed(cfg.seed, "train"))
    eager, compiled = copy.deepcopy(base), copy.deepcopy(base)
    opt_eager, opt_compiled = make_optimizer(eager, cfg), make_optimizer(compiled, cfg)
    compiled_call = torch.compile(compiled)
    losses = []
    for step in range(2):  # untimed: the first compiled step compiles
        t0 = time.perf_counter()
        loss_c = train_step(compiled_call, opt_compiled, cfg, step, *data[step]).loss
        took = time.perf_counter() - t0
        loss_e = train_step(eager, opt_eager, cfg, step, *data[step]).loss
        losses.append((loss_e, loss_c))
        print(f"step {step}: compiled step {took:.1f} s{' (compiling)' if step == 0 else ''}; loss eager "
              f"{loss_e:.7f}, compiled {loss_c:.7f}", flush=True)
    eager_s, compiled_s = [], []
    for r in range(a.rounds):
        step, batch = 2 + r, data[(2 + r) % len(data)]
        t0 = time.perf_counter()
        train_step(eager, opt_eager, cfg, step, *batch)
        eager_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        train_step(compiled_call, opt_compiled, cfg, step, *batch)
        compiled_s.append(time.perf_counter() - t0)
        print(f"round {r + 1}: eager {eager_s[-1]:.2f} s, compiled {compiled_s[-1]:.2f} s", flush=True)
    ratio = statistics.median(e / c for e, c in zip(eager_s, compiled_s))
    print(f"input {a.input}, batch {a.batch}, {a.threads} thread(s): median step eager {statistics.median(eager_s):.2f} s, "
          f"compiled {statistics.median(compiled_s):.2f} s; after {2 + a.rounds} steps the parameters differ by up to "
          f"{largest_relative_difference(compiled, eager):.3g} of their size")
    print(f"compiled_speedup={ratio:.2f}")


if __name__ == "__main__":
    main()
