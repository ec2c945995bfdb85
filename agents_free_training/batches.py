"""Where windows come from: the dataset cache, training batches (a pure function of the step, so resumes repeat them,
prepared in worker processes) and the evaluation windows."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from envs.datasets.window_sources import DatasetWindows, EnvWindows
from envs.datasets.format import dataset_mismatch, generator_fingerprint, read_meta
from envs.datasets.read import check_dataset_files
from envs.datasets.write import generate_dataset
from kernels.scene_config import PRESETS
from kernels.simb_errors import SimbError

from .errors import StudyError
from .run_config import TrainConfig
from .seeds import data_order_generator, flip_generator
from .windows import flip_windows


# --------------------------------------------------------------------------------------------------
# The dataset cache
def dataset_dir(cfg: TrainConfig, split: str) -> Path:
    """The dataset a run trains or tests on: the one given, or a cached one generated on first use. A cached one is
    named by its generator code's fingerprint too, so two checkouts of other kernel code sharing a data root (a
    pinned one beside the working tree) each keep their own instead of remaking one directory under each other's
    running trainings."""
    given = cfg.train_data if split == "train" else cfg.test_data
    if given is not None:
        return Path(given)
    videos = cfg.train_videos if split == "train" else cfg.test_videos
    name = f"{cfg.preset}-{split}-v{videos}-f{cfg.frames}-s{cfg.data_seed}-g{generator_fingerprint()[:12]}"
    return Path(cfg.data_root) / name


def ensure_dataset(cfg: TrainConfig, split: str, progress: bool = True, workers: int = 2) -> Path:
    """The split's dataset, checked against the run's config; a cached one is generated when it is missing, resumed
    when unfinished, and remade when it does not fit (other generator code has a directory of its own)."""
    root = dataset_dir(cfg, split)
    given = cfg.train_data if split == "train" else cfg.test_data
    meta = read_meta(root) if root.exists() else None
    model = cfg.model
    if given is not None:
        # A dataset the user names: its scenes must be the run's (every scene parameter its metadata records), whatever
        # code made them.
        diffs = dataset_mismatch(meta, preset=cfg.preset, scene_config=PRESETS[cfg.preset], height=model.image_height,
                                 width=model.image_width, num_balls=model.num_balls, frames=cfg.frames,
                                 fingerprint=False)
        if diffs:
            raise StudyError(f"{split}_data={given!r}: does not fit the run ({'; '.join(diffs)})")
        check_dataset_files(root, f"{split}_data")  # before anything maps it, and before any work
        return root
    videos = cfg.train_videos if split == "train" else cfg.test_videos
    diffs = dataset_mismatch(meta, preset=cfg.preset, scene_config=PRESETS[cfg.preset], frames=cfg.frames,
                             videos=videos, split=split, seed=cfg.data_seed)
    if not diffs:
        check_dataset_files(root, "data_root")
        return root
    # The cache directory is simb's own: anything in it that does not fit is remade, an unfinished one resumed.
    stale = meta is not None and any(not d.startswith("complete:") for d in diffs)
    try:
        return generate_dataset(root, PRESETS[cfg.preset], cfg.preset, split, videos, cfg.frames, cfg.data_seed,
                                workers=workers, progress=progress, force=stale)
    except SimbError as e:
        # The cache's own directory is the run's --data-root, not a generate flag: say so.
        text = str(e)
        if not text.startswith("out_dir="):
            raise
        raise StudyError(f"data_root={cfg.data_root!r}: cannot hold the dataset cache "
                         f"({text[len('out_dir='):]})", exit_status=getattr(e, "exit_status", 2)) from None


# --------------------------------------------------------------------------------------------------
# Training batches
def window_indices(seed: int, step: int, batch: int, num_windows: int) -> Tensor:
    """Windows of one step: every window once per epoch, in an order drawn per epoch from (seed, epoch)."""
    first = step * batch
    out = []
    for k in range(first, first + batch):
        epoch, pos = divmod(k, num_windows)
        if not out or epoch != out[-1][0]:
            out.append((epoch, torch.randperm(num_windows, generator=data_order_generator(seed, epoch)), []))
        out[-1][2].append(out[-1][1][pos])
    return torch.stack([i for _, _, idx in out for i in idx])  # [batch]


def flip_masks(seed: int, step: int, batch: int) -> tuple[Tensor, Tensor]:
    """Which windows of a step are flipped horizontally and vertically: two [batch] bool masks."""
    flips = torch.rand(2, batch, generator=flip_generator(seed, step)) < 0.5  # [2, B]
    return flips[0], flips[1]


class StepBatches(IterableDataset):
    """Yields (step, pixels uint8 [B, L, H, W, 3], boxes [B, L, N, 4]) for steps start..steps-1.

    In a DataLoader with k workers, worker w makes steps start + w, start + w + k, ...: the loader takes one item
    from each worker in turn, so steps arrive in order and each is made exactly once.

    shard (rank, K): yield only windows [rank B/K, (rank+1) B/K) of each step's B (one process of K; distributed.py).
    """

    def __init__(self, cfg: TrainConfig, root: Path | None, start: int, shard: tuple[int, int] | None = None) -> None:
        self.cfg, self.root, self.start, self.shard = cfg, root, start, shard

    def _part(self, x):
        """This shard's contiguous share of a step's windows (dim 0), or all of them."""
        if self.shard is None:
            return x
        rank, size = self.shard
        share = self.cfg.batch_size // size
        return x[rank * share:(rank + 1) * share]

    def _maker(self):
        cfg = self.cfg
        if cfg.source == "dataset":
            windows = DatasetWindows(self.root, cfg.t_ref, cfg.t_pred)
            return lambda step: windows.get_batch(self._part(window_indices(cfg.seed, step, cfg.batch_size,
                                                                            len(windows))))
        # Live scenes: the batch of step k is episode k of the run's scenes, whichever process makes it.
        env_windows = EnvWindows(cfg.preset, cfg.batch_size, cfg.t_ref, cfg.t_pred, seed=cfg.data_seed,
                                 max_start=cfg.frames - cfg.t_ref - cfg.t_pred, start_batch=self.start)

        def make(step: int):
            env_windows.start_batch = step
            return self._part(next(iter(env_windows)))  # every shard simulates the step's whole batch

        return make

    def __iter__(self) -> Iterator[tuple[int, Tensor, Tensor]]:
        cfg = self.cfg
        info = get_worker_info()
        first, stride = (self.start, 1) if info is None else (self.start + info.id, info.num_workers)
        make = self._maker()
        for step in range(first, cfg.steps, stride):
            td = make(step)
            pixels, boxes = td["pixels"], td["boxes"]
            if cfg.flips:
                pixels, boxes = flip_windows(pixels, boxes,
                                             *map(self._part, flip_masks(cfg.seed, step, cfg.batch_size)))
            yield step, pixels.contiguous(), boxes.contiguous()


DATA_WORKER_LOST_STATUS = 4
"""Exit status of a run whose data-loader worker died (the OOM killer's SIGKILL, say); rerunning it resumes."""


def dead_workers(loader_iter, owner: str = "", wait_s: float = 2.0) -> list[str]:
    """'worker W<owner> (pid P) was killed by SIGNAL' (or 'exited with status S') for each dead worker of a DataLoader
    iterator; [] when none has died within wait_s seconds (a killed worker's pipe closes before it can be reaped, so
    the error that sends us here can come first)."""
    workers = getattr(loader_iter, "_workers", [])  # DataLoader keeps no public list of them
    deadline = time.monotonic() + wait_s
    while not any(p.exitcode for p in workers) and time.monotonic() < deadline:
        try:
            time.sleep(0.02)
        except RuntimeError:  # DataLoader's SIGCHLD handler saying what we are waiting to read
            pass
    out = []
    for w, proc in enumerate(workers):
        code = proc.exitcode
        if code is None or code == 0:
            continue
        if code < 0:
            name = signal.Signals(-code).name
            hint = " (what the OOM killer sends when memory runs out)" if -code == signal.SIGKILL else ""
            out.append(f"worker {w}{owner} (pid {proc.pid}) was killed by {name}{hint}")
        else:
            out.append(f"worker {w}{owner} (pid {proc.pid}) exited with status {code}")
    return out


class TrainBatches:
    """The training batches of a run from step `start` on, prepared `data_workers` processes ahead (shard: see
    StepBatches)."""

    def __init__(self, cfg: TrainConfig, progress: bool = True, shard: tuple[int, int] | None = None) -> None:
        self.cfg = cfg
        self.shard = shard
        self.root = ensure_dataset(cfg, "train", progress=progress) if cfg.source == "dataset" else None
        self.last_wait_s = 0.0
        self._loader = None
        self._iter = None

    def iterate(self, start: int) -> Iterator[tuple[int, tuple[Tensor, Tensor]]]:
        cfg = self.cfg
        ds = StepBatches(cfg, self.root, start, self.shard)
        if cfg.data_workers > 0:
            # Its own generator: a loader otherwise draws its base seed from torch's global RNG (seeds.py: loader).
            self._loader = DataLoader(ds, batch_size=None, num_workers=cfg.data_workers, prefetch_factor=4,
                                      worker_init_fn=_one_thread, multiprocessing_context="fork",
                                      generator=torch.Generator().manual_seed(cfg.seed))
        else:
            self._loader = ds
        it = self._iter = iter(self._loader)
        expected = start
        while True:
            t0 = time.perf_counter()
            try:
                step, pixels, boxes = next(it)
            except StopIteration:
                return
            if step != expected:
                raise StudyError(f"data_workers={cfg.data_workers}: batches arrived out of order (step {step} "
                                 f"where {expected} was due)")
            expected += 1
            self.last_wait_s = time.perf_counter() - t0
            yield step, (pixels, boxes)

    def lost_worker(self, done: int) -> StudyError | None:
        """The one-line error for a data-loader worker that died (DataLoader then raises a RuntimeError in this
        process, from its SIGCHLD handler wherever the main thread is, or from the next fetch); None if none did."""
        dead = dead_workers(self._iter, "" if self.shard is None else f" of rank {self.shard[0]}")
        if not dead:
            return None
        return StudyError(f"data_workers={self.cfg.data_workers}: data-loader {'; '.join(dead)} after "
                          f"{done} steps; the run stopped: rerun the same command to resume from its last checkpoint",
                          exit_status=DATA_WORKER_LOST_STATUS)

    def close(self) -> None:
        self._loader = self._iter = None


def _one_thread(_worker_id: int) -> None:
    torch.set_num_threads(1)
    threading.excepthook = _quiet_when_the_reader_is_gone


def _quiet_when_the_reader_is_gone(args: threading.ExceptHookArgs) -> None:
    """A worker's thread that hands batches to its process fails with a closed connection when that process died
    (killed); that death is reported where it is seen, so this thread's traceback is left out."""
    if not issubclass(args.exc_type, (ConnectionError, EOFError)):
        threading.__excepthook__(args)


# --------------------------------------------------------------------------------------------------
# Evaluation windows
class EvalWindows:
    """Test windows of t_ref + eval_t_pred frames (every `eval_window_stride`-th start of every test video)."""

    def __init__(self, cfg: TrainConfig, progress: bool = True) -> None:
        self.cfg = cfg
        self.root = ensure_dataset(cfg, "test", progress=progress)
        self.windows = DatasetWindows(self.root, cfg.t_ref, cfg.eval_t_pred)
        starts = torch.arange(0, self.windows.starts_per_video, cfg.eval_window_stride)  # [S]
        videos = torch.arange(self.windows.videos)  # [V]
        self.indices = (videos[:, None] * self.windows.starts_per_video + starts[None]).reshape(-1)  # [V * S]

    def __len__(self) -> int:
        return len(self.indices)

    def velocities(self) -> Tensor | None:
        """The generator's velocities of every window, float32 [len, L, N, 2], in batches' order; None when the dataset
        has none."""
        if "velocity" not in self.windows.data.keys():
            return None
        velocity = DatasetWindows(self.root, self.cfg.t_ref, self.cfg.eval_t_pred, keys=("velocity",))
        return velocity.get_batch(self.indices)["velocity"].as_subclass(Tensor)

    def batches(self, batch_size: int) -> Iterator[tuple[Tensor, Tensor]]:
        """(pixels uint8 [b, L, H, W, 3], boxes [b, L, N, 4]) in order, b <= batch_size."""
        for i in range(0, len(self.indices), batch_size):
            td = self.windows.get_batch(self.indices[i : i + batch_size])
            yield td["pixels"], td["boxes"]
