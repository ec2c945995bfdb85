"""Frames per second of rendering SimB frames (uint8 pixels + boxes) for a dataset, against a memory-write baseline.

Prints, one figure a line:
  (a) warp_1proc_fps        BilliardSim(cfg, B, frames=T, outputs=("pixels",)); reset (untimed), then time sim.run()
                            (render + step per frame; the CPU render writes each frame whole); best of --repeats runs
                            after one warm-up run (which also faults in every page of the buffers). Its repeats
                            alternate with those of (d), so that the ratio compares runs under the same load.
  (b) warp_2workers_fps     the same B scenes split over 2 spawned worker processes (B/2 each, disjoint scene ranges;
                            --worker-scenes full gives each worker all B). Each worker warms up, then per repeat: reset
                            (untimed), barrier, time its sim.run(). A repeat's figure is (frames of both workers) /
                            (latest end - earliest start over both workers, on the shared monotonic clock); best of
                            --repeats.
  (c) numpy_reference_fps   tests/reference.py: step_frame (batched over the scenes) + render + to_u8 of each scene
                            frame, on a few scenes; one timed run after a warm-up frame.
  (d) write_baseline_fps    filling B*T*(H*W*3 + N*16) bytes (the pixels + boxes of the same frames) of a preallocated
                            numpy uint8 array with ndarray.fill; best of --repeats after a warm-up fill.
  (e) write_2proc_fps       (d) split over 2 spawned processes (half the bytes each), timed like (b): how far the
                            memory-bound part of (b) can scale on this machine.
  (f) cpu_2proc_scaling     a pure-Python loop in 2 spawned processes at once against the same loop alone: ~2x on an
                            idle 2-core machine, ~1x when other processes hold a core (then (b) cannot scale either).
  (g) write_streaming_fps   (d)'s bytes written by a Warp kernel with the streaming (non-temporal) stores the render
                            uses: numpy's fill is not the fastest way to write memory, so this shows the headroom.
then the per-frame cost of each phase in one process (on the CPU run() renders in one pass, background included;
fill_background is timed as the cost a separate fill would have), the 2-worker speed-up (b)/(a),
and as the last line ratio_to_write_baseline=(a)/(d). The first line shows the 1-minute load average: other processes
on the machine share its cores and memory bandwidth, and every figure here moves with them.

Everything runs on the CPU with one torch thread per process (Warp CPU kernels are single-threaded), so (a) and (d)
are one-core figures.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from kernels import BilliardSim, preset, split_stream  # noqa: E402

SEED = 0


def make_sim(cfg, scenes: int, frames: int, offset: int = 0) -> BilliardSim:
    sim = BilliardSim(cfg, scenes, frames=frames, outputs=("pixels",))
    sim.reset(SEED, split_stream("train"), torch.arange(offset, offset + scenes))
    assert len(sim.failed_scenes()) == 0
    return sim


def reset(sim: BilliardSim, offset: int = 0) -> None:
    sim.reset(SEED, split_stream("train"), torch.arange(offset, offset + sim.num_scenes))


def bench_one_process_and_write(cfg, scenes: int, frames: int, repeats: int) -> tuple[list[float], list[float]]:
    """(a) and (d), one of each per repeat, alternating, so that both see the same load on the machine.

    (a): frames/s of sim.run() (fill + render/step of every frame), after a warm-up run.
    (d): frames/s of writing the same frames' output bytes (pixels + boxes) into a preallocated numpy array.
    """
    sim = make_sim(cfg, scenes, frames)
    sim.run()  # warm-up: kernel load, page faults of the output buffers
    per_frame = cfg.height * cfg.width * 3 + cfg.num_balls * 4 * 4
    buf = np.empty(scenes * frames * per_frame, np.uint8)
    buf.fill(0)  # warm-up: fault in every page
    fps_a, fps_d = [], []
    for k in range(repeats):
        reset(sim)
        t0 = time.perf_counter()
        sim.run()
        fps_a.append(scenes * frames / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        buf.fill(k + 1)
        fps_d.append(scenes * frames / (time.perf_counter() - t0))
    return fps_a, fps_d


def bench_phases(cfg, scenes: int, frames: int, repeats: int) -> dict[str, float]:
    """Microseconds per frame of each phase of sim.run(), timed separately (best of repeats).

    On the CPU sim.run() renders in one pass (background and balls together), so its phases are render and step;
    fill_background is timed too, as what a separate fill would cost (the form other devices use).
    """
    sim = make_sim(cfg, scenes, frames)
    sim.run()
    n = scenes * frames
    best = {"fill_background (not in run on cpu)" if sim.one_pass else "fill_background": float("inf"),
            "render (one pass, background included)" if sim.one_pass else "render": float("inf"),
            "step": float("inf")}
    k_fill, k_render, k_step = best
    for _ in range(repeats):
        reset(sim)
        t0 = time.perf_counter()
        sim.fill_background()
        t1 = time.perf_counter()
        tr = ts = 0.0
        for t in range(frames):
            a = time.perf_counter()
            sim.render(t, fill=False)
            b = time.perf_counter()
            if t + 1 < frames:
                sim.step()
            c = time.perf_counter()
            tr += b - a
            ts += c - b
        best[k_fill] = min(best[k_fill], (t1 - t0) / n * 1e6)
        best[k_render] = min(best[k_render], tr / n * 1e6)
        best[k_step] = min(best[k_step], ts / n * 1e6)
    return best


def bench_streaming_write(cfg, scenes: int, frames: int, repeats: int) -> float:
    """(g): frames/s of writing the same bytes with the render kernel's streaming stores (native_copies.copy_bytes
    from a one-frame source), for comparison: numpy's fill in (d) is not the fastest way to write memory here."""
    import warp as wp

    from kernels.warp_kernels import native_copies as K

    @wp.kernel
    def stream_frames(dst: wp.array2d(dtype=wp.uint8), src: wp.array(dtype=wp.uint8), n: wp.int64):
        f = wp.tid()
        K.copy_bytes(dst, f, src, wp.int64(0), n, 1)

    per_frame = cfg.height * cfg.width * 3 + cfg.num_balls * 4 * 4
    dst = torch.zeros(scenes * frames, per_frame, dtype=torch.uint8)
    src = torch.ones(per_frame, dtype=torch.uint8)
    w_dst, w_src = wp.from_torch(dst), wp.from_torch(src)
    fps = []
    for _ in range(repeats + 1):  # the first run compiles and warms up
        t0 = time.perf_counter()
        wp.launch(stream_frames, dim=scenes * frames, inputs=[w_dst, w_src, per_frame], device="cpu")
        fps.append(scenes * frames / (time.perf_counter() - t0))
    assert int(dst[-1, -1]) == 1
    return max(fps[1:])


def _worker(wid: int, preset_name: str, scenes: int, offset: int, frames: int, repeats: int, barrier, queue) -> None:
    torch.set_num_threads(1)
    cfg = preset(preset_name)
    sim = make_sim(cfg, scenes, frames, offset)
    sim.run()  # warm-up
    spans = []
    for _ in range(repeats):
        reset(sim, offset)
        barrier.wait()
        t0 = time.perf_counter()  # CLOCK_MONOTONIC: comparable across processes
        sim.run()
        spans.append((t0, time.perf_counter()))
    queue.put((wid, scenes * frames, spans))


def bench_two_workers(preset_name: str, scenes: int, frames: int, repeats: int, full_each: bool) -> list[float]:
    """(b): frames/s of 2 worker processes together, one per repeat (see the module docstring)."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    queue = ctx.Queue()
    per = scenes if full_each else scenes // 2
    procs = [
        ctx.Process(target=_worker, args=(w, preset_name, per, w * per, frames, repeats, barrier, queue))
        for w in range(2)
    ]
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"worker exited with {p.exitcode}")
    total = sum(r[1] for r in results)
    fps = []
    for k in range(repeats):
        start = min(r[2][k][0] for r in results)
        end = max(r[2][k][1] for r in results)
        fps.append(total / (end - start))
    return fps


def bench_reference(cfg, scenes: int, frames: int) -> float:
    """(c): frames/s of the NumPy reference (step + render + to_u8)."""
    import reference as ref

    sim = make_sim(cfg, scenes, 1)
    pos = sim.state_position.numpy().copy()
    vel = sim.state_velocity.numpy().copy()
    borders, bar = sim.borders.numpy().copy(), sim.bar_center.numpy().copy()
    masks = [ref.env_mask(cfg, borders[s], int(bar[s])) for s in range(scenes)]
    out = np.zeros((scenes, frames, cfg.height, cfg.width, 3), np.uint8)
    ref.to_u8(ref.render(cfg, pos[0], masks[0]))  # warm-up
    t0 = time.perf_counter()
    for t in range(frames):
        for s in range(scenes):
            out[s, t] = ref.to_u8(ref.render(cfg, pos[s], masks[s]))
        if t + 1 < frames:
            pos, vel = ref.step_frame(cfg, pos, vel, borders, bar)
    return scenes * frames / (time.perf_counter() - t0)


def _write_worker(nbytes: int, repeats: int, barrier, queue) -> None:
    buf = np.empty(nbytes, np.uint8)
    buf.fill(0)
    spans = []
    for k in range(repeats):
        barrier.wait()
        t0 = time.perf_counter()
        buf.fill(k + 1)
        spans.append((t0, time.perf_counter()))
    queue.put(spans)


def bench_write_two_processes(cfg, scenes: int, frames: int, repeats: int) -> list[float]:
    """(e): frames/s of (d)'s bytes written by 2 processes at once, half each; wall from a shared barrier."""
    per_frame = cfg.height * cfg.width * 3 + cfg.num_balls * 4 * 4
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_write_worker, args=(scenes // 2 * frames * per_frame, repeats, barrier, queue))
             for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    total = 2 * (scenes // 2) * frames
    return [total / (max(r[k][1] for r in results) - min(r[k][0] for r in results)) for k in range(repeats)]


def _spin(n: int) -> int:
    x = 0
    for k in range(n):
        x += k
    return x


def _spin_worker(n: int, barrier, queue) -> None:
    _spin(10_000)
    barrier.wait()
    t0 = time.perf_counter()
    _spin(n)
    queue.put((t0, time.perf_counter()))


def bench_cpu_scaling(n: int = 4_000_000) -> float:
    """(f): work rate of 2 processes spinning at once over one spinning alone."""
    t0 = time.perf_counter()
    _spin(n)
    alone = time.perf_counter() - t0
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_spin_worker, args=(n, barrier, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    spans = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return 2 * alone / (max(e for _, e in spans) - min(s for s, _ in spans))


def _fmt(xs) -> str:
    return ", ".join(f"{x:.0f}" for x in xs)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="simb")
    p.add_argument("--scenes", type=int, default=1024, help="B, scenes in one process (split over the 2 workers)")
    p.add_argument("--frames", type=int, default=100, help="T, frames per scene (buffers hold B*T frames)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ref-scenes", type=int, default=4)
    p.add_argument("--ref-frames", type=int, default=25)
    p.add_argument("--worker-scenes", choices=["half", "full"], default="half",
                   help="half: each worker renders B/2 scenes (the same work split); full: each renders B")
    p.add_argument("--no-workers", action="store_true")
    p.add_argument("--quick", action="store_true", help="smoke run: B=256, T=20, 2 repeats, a small reference")
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.frames, args.repeats, args.ref_scenes, args.ref_frames = 256, 20, 2, 2, 5
    torch.set_num_threads(1)
    cfg = preset(args.preset)
    B, T = args.scenes, args.frames
    frame_bytes = cfg.height * cfg.width * 3 + cfg.num_balls * 16
    print(f"preset={args.preset} {cfg.height}x{cfg.width} balls={cfg.num_balls} B={B} T={T} "
          f"bytes/frame={frame_bytes} (pixels+boxes) repeats={args.repeats} cpus={os.cpu_count()} torch_threads=1 "
          f"device=cpu loadavg_1min={os.getloadavg()[0]:.2f}")

    a, d = bench_one_process_and_write(cfg, B, T, args.repeats)
    phases = bench_phases(cfg, B, T, args.repeats)
    g = bench_streaming_write(cfg, B, T, args.repeats)
    c = bench_reference(cfg, args.ref_scenes, args.ref_frames)
    fa, fd = max(a), max(d)
    print(f"(a) warp_1proc_fps={fa:.0f} frames/s  (B={B}, sim.run(), best of {len(a)}: {_fmt(a)}; "
          f"median {statistics.median(a):.0f})")
    if not args.no_workers:
        b = bench_two_workers(args.preset, B, T, args.repeats, args.worker_scenes == "full")
        per = B if args.worker_scenes == "full" else B // 2
        fb = max(b)
        print(f"(b) warp_2workers_fps={fb:.0f} frames/s  (2 processes x B={per}, total frames / wall from barrier, "
              f"best of {len(b)}: {_fmt(b)}; median {statistics.median(b):.0f})")
    print(f"(c) numpy_reference_fps={c:.1f} frames/s  ({args.ref_scenes} scenes x {args.ref_frames} frames, one run)")
    print(f"(d) write_baseline_fps={fd:.0f} frames/s  ({fd * frame_bytes / 1e9:.2f} GB/s, ndarray.fill of "
          f"{B * T * frame_bytes / 1e6:.0f} MB, best of {len(d)}: {_fmt(d)})")
    if not args.no_workers:
        e = bench_write_two_processes(cfg, B, T, args.repeats)
        fe = max(e)
        print(f"(e) write_2proc_fps={fe:.0f} frames/s  ({fe * frame_bytes / 1e9:.2f} GB/s together, "
              f"{fe / fd:.2f}x of (d), best of {len(e)}: {_fmt(e)})")
        print(f"(f) cpu_2proc_scaling={bench_cpu_scaling():.2f}x  (2 processes spinning at once vs one alone)")
    print(f"(g) write_streaming_fps={g:.0f} frames/s  ({g * frame_bytes / 1e9:.2f} GB/s, the same bytes by the "
          f"render kernel's 16-byte streaming stores; (a)/(g) = {fa / g:.3f}; for comparison, not the baseline)")
    for name, us in phases.items():
        print(f"phase_{name}_us_per_frame={us:.3f} us  (one process, best of {args.repeats})")
    print(f"write_baseline_us_per_frame={1e6 / fd:.3f} us")
    if not args.no_workers:
        print(f"speedup_2workers={fb / fa:.2f}x  (target >= 1.7x)")
    print(f"ratio_to_write_baseline={fa / fd:.3f}")


if __name__ == "__main__":
    main()
