"""Where a training step's time goes: a torch.profiler breakdown of train_step at the cpu-sweep sizes, grouped.

Profiles the trainer's own train_step (batch 32, T_pred 20, 2 torch threads, fp32, ready tensors: no data worker)
for `--steps` steps after `--warmup`, and sums each operator's self CPU time into groups: matrix work (convolutions,
mm, bmm, addmm), norms, elementwise, gather/scatter (index_select/index_add_, RoIAlign), concatenation and copies,
the optimiser (every op under Adam's step) and other (pools, upsampling, reductions, Python between ops).

With `--baseline DIR` (a checkout of the code before a change, e.g. `git worktree add --detach /tmp/base main`) the
same measurements run on that code too, each in a fresh subprocess importing its checkout, alternated with this
checkout's `--rounds` times: training samples/s at batch 32 and 64 (medians of the rounds) and the profile of each;
`--fused` adds this checkout with TrainConfig.adam = "fused" (float32-rounding gap, see tests/test_train_exact.py).
Prints every reading, the machine's load, and last `matrix_share=X`: this checkout's matrix share of step time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

GROUPS = ("matrix", "norms", "elementwise", "gather/scatter", "concat/copies", "optimiser", "other")
"""The breakdown's groups, in print order."""

GROUP_OPS = {
    "matrix": {"mm", "bmm", "addmm", "baddbmm", "addbmm", "matmul", "linear", "einsum", "convolution"},
    "gather/scatter": {"index_select", "index_add", "index", "index_put", "gather", "scatter", "scatter_add", "take"},
    "concat/copies": {"cat", "stack", "copy", "fill", "zero", "zeros", "clone", "contiguous", "to", "to_copy", "flip",
                      "constant_pad_nd"},
    "elementwise": {"add", "sub", "rsub", "mul", "div", "relu", "threshold", "clamp", "clamp_min", "clamp_max",
                    "where", "pow", "sqrt", "neg", "abs", "lerp", "addcmul", "addcdiv", "exp", "nan_to_num",
                    "isfinite", "square", "maximum", "minimum"},
}
"""Each group's aten ops by stem (the name without a leading _, a trailing _ or _backward); norms and convolutions
by the words in their names (native_batch_norm, mkldnn_convolution, ...). Every other op is "other"."""
OPTIMISER_SCOPES = ("Optimizer.step", "Optimizer.zero_grad")
"""record_function names torch.optim gives its step and zero_grad: every op under them is the optimiser's."""


def group_of(name: str) -> str:
    """The group of one profiler event's name (an aten::/torchvision:: op or a record_function range)."""
    if "::" not in name:
        return "other"  # a record_function range: its self time is Python between ops
    op = name.split("::", 1)[1].lstrip("_")
    if op.startswith(("foreach_", "fused_adam")):
        return "optimiser"
    if any(word in op for word in ("batch_norm", "group_norm", "layer_norm", "var_mean", "rsqrt")):
        return "norms"
    if "conv" in op:
        return "matrix"
    if "roi_align" in op:
        return "gather/scatter"
    stem = op.removesuffix("_").removesuffix("_backward").removesuffix("_")
    return next((group for group, ops in GROUP_OPS.items() if stem in ops), "other")


def fake_batch(batch: int, frames: int, balls: int = 3, size: int = 64):
    """uint8 frames [B, L, H, W, 3] and pixel boxes [B, L, N, 4] (time does not depend on what pixels show)."""
    import torch

    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (batch, frames, size, size, 3), dtype=torch.uint8, generator=g)
    centres = torch.rand(batch, frames, balls, 2, generator=g) * (size - 24) + 12  # [B, L, N, 2]
    return pixels, torch.cat([centres - 5, centres + 5], -1)


def setup(protocol: str, batch: int, threads: int, adam: str | None):
    """The protocol's model, optimiser and config at `batch`, and one ready batch, from whichever checkout is on
    sys.path (only interfaces that predate this benchmark are used, so older checkouts run it too; `adam`, where
    given, is TrainConfig.adam, which they lack)."""
    import torch

    from agents_free_training.run_config import resolve_config
    from agents_free_training.run_dir import build_model
    from agents_free_training.seeds import random_input_seed
    from agents_free_training.trainer import make_optimizer

    overrides = {} if adam is None else {"adam": adam}
    cfg = resolve_config({"protocol": protocol, "batch_size": batch, "threads": threads, "precision": "fp32",
                          **overrides})
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    model.reseed_random_input(random_input_seed(cfg.seed, "train"))
    return cfg, model, make_optimizer(model, cfg), fake_batch(batch, cfg.t_ref + cfg.t_pred)


def child_speed(protocol: str, batch: int, threads: int, steps: int, warmup: int, adam: str | None) -> dict:
    """Samples/s of train_step at `batch` (median step time of `steps` after `warmup`), and the process's CPU
    seconds a sample (median): on a machine that other jobs load, the wall time measures them as much as the step,
    while the CPU time, at 1 thread, counts the step's own work (at 2, it also counts OpenMP's waits)."""
    from agents_free_training.trainer import train_step

    cfg, model, opt, (pixels, boxes) = setup(protocol, batch, threads, adam)
    times, cpu = [], []
    for step in range(warmup + steps):
        t, c = time.perf_counter(), time.process_time()
        train_step(model, opt, cfg, step, pixels, boxes)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"samples_per_s": batch / statistics.median(times[warmup:]),
            "cpu_s_per_sample": statistics.median(cpu[warmup:]) / batch}


def child_profile(protocol: str, batch: int, threads: int, steps: int, warmup: int, adam: str | None) -> dict:
    """Self CPU seconds per group (and the 40 costliest ops) over `steps` profiled train_steps."""
    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from agents_free_training.trainer import train_step

    cfg, model, opt, (pixels, boxes) = setup(protocol, batch, threads, adam)
    for step in range(warmup):
        train_step(model, opt, cfg, step, pixels, boxes)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for step in range(warmup, warmup + steps):
            with record_function("train_step"):  # its self time is the Python between ops: "other"
                train_step(model, opt, cfg, step, pixels, boxes)
    groups = dict.fromkeys(GROUPS, 0.0)
    ops: dict[str, float] = {}
    for event in prof.events():
        seconds = event.self_cpu_time_total / 1e6 / steps
        scope = event
        while scope is not None and not scope.name.startswith(OPTIMISER_SCOPES):
            scope = scope.cpu_parent
        group = "optimiser" if scope is not None else group_of(event.name)
        groups[group] += seconds
        ops[event.name] = ops.get(event.name, 0.0) + seconds
    top = sorted(ops.items(), key=lambda kv: -kv[1])[:40]
    return {"groups": groups, "top": top, "torch": torch.__version__}


def run_child(root: Path, adam: str | None, kind: str, batch: int, a: argparse.Namespace) -> dict:
    """One measurement in a fresh interpreter importing the checkout at `root`."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, "--root", str(root), "--batch", str(batch),
           "--protocol", a.protocol,
           "--threads", str(a.threads), "--steps", str(a.steps), "--warmup", str(a.warmup)]
    if adam is not None:
        cmd += ["--adam", adam]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    reading = json.loads(out.strip().splitlines()[-1])
    if Path(reading["code"]) != root:
        raise RuntimeError(f"the child meant to run {root} imported {reading['code']}")
    return reading


def print_profile(label: str, prof: dict) -> float:
    total = sum(prof["groups"].values())
    print(f"{label}: {1000 * total:.0f} ms of self CPU time a step, by group:")
    for g in GROUPS:
        print(f"  {g:<15} {1000 * prof['groups'][g]:8.1f} ms  {100 * prof['groups'][g] / total:5.1f}%")
    print("  costliest ops: " + ", ".join(f"{name} {1000 * s:.0f} ms" for name, s in prof["top"][:12]))
    share = prof["groups"]["matrix"] / total
    print(f"  matrix share {share:.3f}")
    return share


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path, help="checkout of the code to compare with (run in subprocesses)")
    p.add_argument("--rounds", type=int, default=3, help="alternating speed rounds (with --baseline)")
    p.add_argument("--steps", type=int, default=3, help="timed or profiled steps per measurement")
    # Two: the first steps still touch fresh pages (batch 64, 1 thread: 351k, 89k, then 8-9k page faults a step;
    # 2.58, 2.01, then 1.85-1.87 CPU s), and the profile sums every profiled step.
    p.add_argument("--warmup", type=int, default=2, help="untimed steps before the measured ones")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32, help="batch of the profile (child: of the measurement)")
    p.add_argument("--speed-batches", type=int, nargs="+", default=[32, 64])
    p.add_argument("--fused", action="store_true", help="also measure this checkout with adam=fused (with --baseline)")
    p.add_argument("--protocol", default="cpu-sweep", help="the training sizes (batch aside)")
    p.add_argument("--quick", action="store_true", help="tiny sizes, 1 step, 1 round (smoke test, not a reading)")
    p.add_argument("--adam", help=argparse.SUPPRESS)
    p.add_argument("--child", choices=("speed", "profile"), help=argparse.SUPPRESS)
    p.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.quick:
        a.protocol, a.batch, a.speed_batches, a.steps, a.warmup, a.rounds = "tiny", 2, [2], 1, 0, 1
    if a.child:
        sys.path.insert(0, str(a.root))
        measure = child_speed if a.child == "speed" else child_profile
        import agents_free_training

        code = str(Path(agents_free_training.__file__).resolve().parents[1])
        print(json.dumps({**measure(a.protocol, a.batch, a.threads, a.steps, a.warmup, a.adam), "code": code}))
        return
    codes = {"this": (ROOT, None)} if a.baseline is None else {"before": (a.baseline.resolve(), None),
                                                                "after": (ROOT, None)}
    if a.baseline is not None and a.fused:
        codes["after+fused"] = (ROOT, "fused")
    print(f"load average at the start: {load()}; {a.threads} torch threads; codes: "
          + ", ".join(f"{k} = {root}" for k, (root, _) in codes.items()), flush=True)
    speeds: dict[tuple[str, int], list[float]] = {}
    cpu: dict[tuple[str, int], list[float]] = {}
    if a.baseline is not None:
        for r in range(a.rounds):
            for batch in a.speed_batches:
                for label, (root, adam) in codes.items():
                    reading = run_child(root, adam, "speed", batch, a)
                    sps, cps = reading["samples_per_s"], reading["cpu_s_per_sample"]
                    speeds.setdefault((label, batch), []).append(sps)
                    cpu.setdefault((label, batch), []).append(cps)
                    print(f"round {r + 1}: {label:<11} batch {batch:>3}: {sps:6.1f} samples/s, {1000 * cps:6.1f} "
                          f"CPU ms a sample (medians of {a.steps} steps after {a.warmup}; load {load()})", flush=True)
    print(f"profile: protocol {a.protocol}, batch {a.batch}, {a.steps} steps after {a.warmup}", flush=True)
    shares = {}
    for label, (root, adam) in codes.items():
        shares[label] = print_profile(f"{label} ({root})", run_child(root, adam, "profile", a.batch, a))
    for batch in a.speed_batches:
        for label in [k for k in codes if k != "before" and ("before", batch) in speeds]:
            before, after = (statistics.median(speeds[k, batch]) for k in ("before", label))
            cpu_before, cpu_after = (statistics.median(cpu[k, batch]) for k in ("before", label))
            print(f"batch {batch:>3}: before median {before:.1f} samples/s, {label} {after:.1f}: "
                  f"{after / before:.2f}x; CPU time a sample {1000 * cpu_before:.1f} ms -> {1000 * cpu_after:.1f} "
                  f"ms: {cpu_before / cpu_after:.2f}x")
    print(f"load average at the end: {load()}")
    print(f"matrix_share={shares['this' if a.baseline is None else 'after']:.3f}")


if __name__ == "__main__":
    main()
