"""How dataset chunks are mapped to workers: one chunk's worker body, local worker processes, or Ray tasks."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from kernels.simb_errors import SimbError
from kernels.videos import render_videos

from ..atomic_files import atomic_write_json, remove_stale_temps
from .format import CHUNK_DIR, KEYS, GenerateRequest, chunk_checksum
from .options import GENERATE_EXECUTORS

EXECUTORS = GENERATE_EXECUTORS


def _pwrite_rows(path: Path, first_row: int, arr: np.ndarray) -> None:
    """Rows first_row.. of a memmap file, by pwrite: a full disk raises OSError (a write through a mapping would
    kill the process with SIGBUS)."""
    data = memoryview(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))
    offset = first_row * (data.nbytes // len(arr))
    fd = os.open(path, os.O_WRONLY)
    try:
        while data:
            n = os.pwrite(fd, data, offset)
            data, offset = data[n:], offset + n
    finally:
        os.close(fd)


def _generate_chunk(args: tuple[str, GenerateRequest, int]) -> tuple[int, str, int]:
    """Worker body: render one chunk, write it into the memmap files, then (and only then) its marker."""
    root_s, req, c = args
    root = Path(root_s)
    start, stop = req.chunk_range(c)
    out = render_videos(req.scene_config, req.seed, req.split, start, stop, req.frames)
    for k in KEYS:
        _pwrite_rows(root / f"{k}.memmap", start, out[k].contiguous().numpy())
    checksum = chunk_checksum(TensorDict(out, [stop - start]), KEYS)
    # This chunk is this process's alone (one share a shard, under its lock): a temporary marker of it is one a
    # process killed while marking it left
    remove_stale_temps(root / CHUNK_DIR, rf"{c:06d}\.json")
    atomic_write_json(root / CHUNK_DIR / f"{c:06d}.json", {"chunk": c, "start": start, "stop": stop, "sha256": checksum})
    return c, checksum, stop - start


def _worker_init() -> None:
    # Each worker is one Warp CPU thread; keep torch from oversubscribing the cores for its copies.
    torch.set_num_threads(1)


def _import_ray():
    """Ray, imported only when asked for (it is an optional extra)."""
    try:
        import ray
    except ImportError:
        raise SimbError("executor='ray': Ray is not installed; install the cluster extra: pip install -e .[cluster]") from None
    return ray


def _run_chunks(jobs: list, workers: int | None, bar, executor: str = "local") -> None:
    if executor == "ray":
        return _run_chunks_ray(jobs, workers, bar)
    workers = workers or 1
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            bar.update(_generate_chunk(job)[2])
        return
    # concurrent.futures, not multiprocessing.Pool: a worker that dies breaks the pool (BrokenProcessPool) instead
    # of being replaced while its chunk is waited for forever.
    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"), initializer=_worker_init)
    try:
        for f in as_completed([pool.submit(_generate_chunk, job) for job in jobs]):
            bar.update(f.result()[2])
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _ray_chunk(job: tuple[str, GenerateRequest, int]) -> tuple[int, str, int]:
    """A Ray task's body: one chunk, in a worker that keeps torch to one thread like a process worker."""
    _worker_init()
    return _generate_chunk(job)


def _run_chunks_ray(jobs: list, workers: int | None, bar) -> None:
    """Each chunk a Ray task (on the cluster named by RAY_ADDRESS, or a local Ray started here and stopped after);
    at most `workers` in flight (None: as many as Ray schedules). Every node must see out_dir at the same path."""
    if not jobs:
        return
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        local = not os.environ.get("RAY_ADDRESS")
        kwargs = dict(num_cpus=workers, object_store_memory=100 << 20) if local else {}
        ray.init(include_dashboard=False, logging_level="ERROR", log_to_driver=False, **kwargs)
        started = True
    task = ray.remote(num_cpus=1)(_ray_chunk)
    cap = workers or len(jobs)
    queue, running = list(jobs), []
    try:
        while queue or running:
            while queue and len(running) < cap:
                running.append(task.remote(queue.pop(0)))
            ready, running = ray.wait(running, num_returns=1)
            try:
                bar.update(ray.get(ready[0])[2])
            except ray.exceptions.RayTaskError as e:
                cause = getattr(e, "cause", None)
                if isinstance(cause, (OSError, SimbError)):
                    raise cause from None
                raise
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as e:
                raise BrokenProcessPool(str(e)) from None
    finally:
        for ref in running:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
