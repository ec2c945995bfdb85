"""Frames per second of BilliardsEnv.rollout against driving BilliardSim directly, and of a 2-worker MultiSyncCollector."""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs import BilliardsEnv, PassivePolicy  # noqa: E402
from kernels import BilliardSim, preset, split_stream  # noqa: E402


def bench_kernels(cfg, scenes: int, steps: int, seed: int) -> float:
    """The env's work without TorchRL: reset + render, then steps x (step + render + the copies the env makes)."""
    sim = BilliardSim(cfg, scenes, frames=1, outputs=("pixels",))
    impulse = torch.zeros(scenes, cfg.num_balls, 2)  # [B, N, 2]
    fb = sim.buffers
    kept = []

    def record():
        # The env returns copies of pixels, boxes, position and velocity each step; keep them as a rollout does.
        kept.append((fb.pixels[:, 0].clone(), fb.boxes[:, 0].clone(), fb.position[:, 0].clone(), fb.velocity[:, 0].clone()))

    t0 = time.perf_counter()
    sim.reset(seed, split_stream("train"), torch.arange(scenes))
    sim.render(0)
    record()
    for _ in range(steps):
        sim.step(impulse)
        sim.render(0)
        record()
    elapsed = time.perf_counter() - t0
    return scenes * steps / elapsed


def bench_env(name: str, scenes: int, steps: int, seed: int, **rollout_kwargs) -> tuple[float, torch.Size]:
    env = BilliardsEnv(name, num_scenes=scenes, seed=seed, max_steps=steps, pixels=True, masks=False)
    policy = PassivePolicy(env)
    t0 = time.perf_counter()
    rollout = env.rollout(steps, policy=policy, break_when_any_done=False, **rollout_kwargs)
    elapsed = time.perf_counter() - t0
    return scenes * steps / elapsed, rollout.batch_size


def bench_env_steps(name: str, scenes: int, steps: int, seed: int) -> float:
    """env.rollout's own loop (reset, then policy + step_and_maybe_reset, keeping every step) without its final stack."""
    env = BilliardsEnv(name, num_scenes=scenes, seed=seed, max_steps=steps, pixels=True, masks=False)
    policy = PassivePolicy(env)
    kept = []
    t0 = time.perf_counter()
    td = env.reset()
    for _ in range(steps):
        step, td = env.step_and_maybe_reset(policy(td))
        kept.append(step)
    elapsed = time.perf_counter() - t0
    return scenes * steps / elapsed


def bench_single_collector(name: str, scenes: int, steps: int, seed: int, batches: int, compact_obs: bool) -> float:
    """An in-process Collector (it writes every step into one preallocated [B, T] buffer); frames/s after a warm-up."""
    from torchrl.collectors import Collector

    env = BilliardsEnv(name, num_scenes=scenes, seed=seed, max_steps=steps, pixels=True, masks=False)
    frames_per_batch = scenes * steps
    collector = Collector(env, PassivePolicy(env), frames_per_batch=frames_per_batch, total_frames=frames_per_batch * (batches + 1),
                          compact_obs=compact_obs, auto_register_policy_transforms=False)
    try:
        it = iter(collector)
        next(it)
        t0 = time.perf_counter()
        n = sum(batch.numel() for batch in it)
        elapsed = time.perf_counter() - t0
    finally:
        collector.shutdown()
    return n / elapsed


def bench_collector(name: str, scenes: int, steps: int, seed: int, batches: int) -> float:
    """2 worker processes of scenes/2 scenes each (disjoint scene ranges); frames/s over `batches` after a warm-up."""
    from torchrl.collectors import MultiSyncCollector

    per_worker = max(1, scenes // 2)
    make = [
        functools.partial(BilliardsEnv, name, num_scenes=per_worker, seed=seed, max_steps=steps, scene_offset=w * per_worker,
                          pixels=True, masks=False)
        for w in range(2)
    ]
    template = BilliardsEnv(name, num_scenes=per_worker, seed=seed, max_steps=steps, pixels=True, masks=False)
    frames_per_batch = 2 * per_worker * steps
    collector = MultiSyncCollector(
        make,
        policy=PassivePolicy(template),
        frames_per_batch=frames_per_batch,
        total_frames=frames_per_batch * (batches + 1),
        compact_obs=False,
    )
    del template
    try:
        it = iter(collector)
        next(it)  # worker start-up and first batch: not timed
        t0 = time.perf_counter()
        n = 0
        for batch in it:
            n += batch.numel()
        elapsed = time.perf_counter() - t0
    finally:
        collector.shutdown()
    return n / elapsed


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="simb", help="scene preset (simb-split at 1024 x 100 needs ~17 GB for a rollout)")
    p.add_argument("--scenes", type=int, default=1024)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each path; figures are medians (the machine is shared)")
    p.add_argument("--collector-batches", type=int, default=3)
    p.add_argument("--no-collector", action="store_true")
    p.add_argument("--quick", action="store_true", help="small sizes (64 scenes x 20 steps) for a smoke run")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.steps, args.repeats, args.collector_batches = 64, 20, 2, 2
    cfg = preset(args.preset)
    print(f"preset={args.preset} scenes={args.scenes} steps={args.steps} torch_threads={torch.get_num_threads()} "
          f"cpus={os.cpu_count()} device=cpu")

    # Warm-up: Warp module load, allocator, page cache.
    bench_kernels(cfg, args.scenes, 2, args.seed)
    bench_env(args.preset, args.scenes, 2, args.seed)

    kernel_fps, env_fps, generic_fps, step_fps = [], [], [], []
    for _ in range(args.repeats):  # interleaved, so drifts in machine load hit every path alike
        kernel_fps.append(bench_kernels(cfg, args.scenes, args.steps, args.seed))
        fps, shape = bench_env(args.preset, args.scenes, args.steps, args.seed)
        env_fps.append(fps)
        # return_contiguous=True takes TorchRL's generic loop + stack (separate root and next copies of every frame).
        generic_fps.append(bench_env(args.preset, args.scenes, args.steps, args.seed, return_contiguous=True)[0])
        step_fps.append(bench_env_steps(args.preset, args.scenes, args.steps, args.seed))

    def runs(xs):
        return f"median of {len(xs)}: {', '.join(f'{x:.0f}' for x in xs)}"

    # Medians: on a shared machine a single quiet (or busy) moment must not decide the ratio.
    k, e = statistics.median(kernel_fps), statistics.median(env_fps)
    print(f"kernels_direct_fps={k:.0f}  (BilliardSim step+render+the env's copies, {runs(kernel_fps)})")
    print(f"env_rollout_fps={e:.0f}  (env.rollout({args.steps}) -> {list(shape)}, shared-frame path, {runs(env_fps)})")
    print(f"env_rollout_generic_fps={statistics.median(generic_fps):.0f}  (env.rollout({args.steps}, return_contiguous=True): TorchRL's loop + stack, {runs(generic_fps)})")
    print(f"env_steps_without_final_stack_fps={statistics.median(step_fps):.0f}  (step_and_maybe_reset loop keeping every step, no stack, {runs(step_fps)})")
    if not args.no_collector:
        for compact in (False, True):
            c = bench_single_collector(args.preset, args.scenes, args.steps, args.seed, args.collector_batches, compact)
            print(f"collector_1_process_compact_obs={compact}_fps={c:.0f}")
        c = bench_collector(args.preset, args.scenes, args.steps, args.seed, args.collector_batches)
        print(f"multisync_collector_2_workers_fps={c:.0f}  ({args.scenes // 2} scenes per worker)")
    # The env's step bookkeeping alone, then the figure asked for (env.rollout as a user calls it).
    print(f"ratio_env_steps_to_kernels={statistics.median(step_fps) / k:.3f}")
    print(f"ratio_env_to_kernels={e / k:.3f}")


if __name__ == "__main__":
    main()
