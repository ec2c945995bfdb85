"""Batches for training and evaluation: deterministic by step (so resumes repeat them), prepared in worker processes."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, IterableDataset

from .run_config import TrainConfig


def dataset_dir(cfg: TrainConfig, split: str) -> Path:
    """The dataset a run trains or tests on: the one given, or a cached one generated on first use."""
    given = cfg.train_data if split == "train" else cfg.test_data
    if given is not None:
        return Path(given)
    videos = cfg.train_videos if split == "train" else cfg.test_videos
    return Path(cfg.data_root) / f"{cfg.preset}-{split}-v{videos}-f{cfg.frames}-s{cfg.data_seed}"


def ensure_dataset(cfg: TrainConfig, split: str, progress: bool = True, workers: int = 2) -> Path:
    """Generate the split's dataset unless it is complete already (generation itself resumes)."""
    from kernels.scene_config import PRESETS
    from kernels.generate import generate_dataset, read_meta

    root = dataset_dir(cfg, split)
    given = cfg.train_data if split == "train" else cfg.test_data
    meta = read_meta(root) if root.exists() else None
    if meta is not None and meta.get("complete"):
        return root
    if given is not None:
        raise FileNotFoundError(f"{split}_data={given!r}: not a complete simb dataset (run `simb generate` first)")
    videos = cfg.train_videos if split == "train" else cfg.test_videos
    return generate_dataset(root, PRESETS[cfg.preset], cfg.preset, split, videos, cfg.frames, cfg.data_seed,
                            workers=workers, progress=progress)


def _mix(*values: int) -> int:
    """A 63-bit seed from several integers (splitmix64 steps), so nearby steps get unrelated streams."""
    x = 0x9E3779B97F4A7C15
    for v in values:
        x = (x ^ (v & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 31
    return x & 0x7FFFFFFFFFFFFFFF


def window_indices(seed: int, step: int, batch: int, num_windows: int) -> torch.Tensor:
    """Windows of one step: every window once per epoch, in an order drawn per epoch from (seed, epoch)."""
    first = step * batch
    out = []
    for k in range(first, first + batch):
        epoch, pos = divmod(k, num_windows)
        if not out or epoch != out[-1][0]:
            perm = torch.randperm(num_windows, generator=torch.Generator().manual_seed(_mix(seed, epoch)))
            out.append((epoch, perm, []))
        out[-1][2].append(perm[pos])
    return torch.stack([i for _, _, idx in out for i in idx])  # [batch]


def flip_masks(seed: int, step: int, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(_mix(seed, step, 0xF11B))
    flips = torch.rand(2, batch, generator=g) < 0.5  # [2, B]
    return flips[0], flips[1]


class _StepBatches(IterableDataset):
    """Yields (step, pixels uint8 [B, L, H, W, 3], boxes [B, L, N, 4]) for steps start..stop-1."""

    def __init__(self, cfg: TrainConfig, root: Path | None, start: int) -> None:
        self.cfg, self.root, self.start = cfg, root, start

    def __iter__(self):
        from .trainer import flip_windows

        cfg = self.cfg
        if cfg.source == "dataset":
            from envs.window_sources import DatasetWindows

            windows = DatasetWindows(self.root, cfg.t_ref, cfg.t_pred)
            make = lambda step: windows.get_batch(window_indices(cfg.seed, step, cfg.batch_size, len(windows)))  # noqa: E731
        else:
            from envs.window_sources import EnvWindows

            # Live scenes: batch k is episode k of the run's scenes, so step k is the same batch on every resume.
            env_windows = EnvWindows(cfg.preset, cfg.batch_size, cfg.t_ref, cfg.t_pred, seed=cfg.data_seed,
                                     max_start=cfg.frames - cfg.t_ref - cfg.t_pred, start_batch=self.start)
            it = iter(env_windows)
            make = lambda step: next(it)  # noqa: E731
        for step in range(self.start, cfg.steps):
            td = make(step)
            pixels, boxes = td["pixels"], td["boxes"]
            if cfg.flips:
                fx, fy = flip_masks(cfg.seed, step, cfg.batch_size)
                pixels, boxes = flip_windows(pixels, boxes, fx, fy)
            yield step, pixels.contiguous(), boxes.contiguous()


class TrainBatches:
    """The training batches of a run from step `start` on, prepared `data_workers` processes ahead."""

    def __init__(self, cfg: TrainConfig, progress: bool = True) -> None:
        self.cfg = cfg
        self.root = ensure_dataset(cfg, "train", progress=progress) if cfg.source == "dataset" else None
        self.last_wait_s = 0.0
        self._loader = None

    def iterate(self, start: int):
        cfg = self.cfg
        ds = _StepBatches(cfg, self.root, start)
        if cfg.data_workers > 0:
            # Its own generator: a loader otherwise draws its base seed from torch's global RNG, which the model's
            # `random` hourglass input uses too, and a resumed run would then see another stream of inputs.
            self._loader = DataLoader(ds, batch_size=None, num_workers=cfg.data_workers, prefetch_factor=4,
                                      worker_init_fn=_one_thread, multiprocessing_context="fork",
                                      generator=torch.Generator().manual_seed(cfg.seed))
        else:
            self._loader = ds
        it = iter(self._loader)
        while True:
            t0 = time.perf_counter()
            try:
                step, pixels, boxes = next(it)
            except StopIteration:
                return
            self.last_wait_s = time.perf_counter() - t0
            yield step, (pixels, boxes)

    def close(self) -> None:
        self._loader = None


def _one_thread(_worker_id: int) -> None:
    torch.set_num_threads(1)


class EvalWindows:
    """Test windows of t_ref + eval_t_pred frames (every `eval_window_stride`-th start of every test video)."""

    def __init__(self, cfg: TrainConfig, progress: bool = True) -> None:
        from envs.window_sources import DatasetWindows

        self.cfg = cfg
        self.root = ensure_dataset(cfg, "test", progress=progress)
        self.windows = DatasetWindows(self.root, cfg.t_ref, cfg.eval_t_pred)
        starts = torch.arange(0, self.windows.starts_per_video, cfg.eval_window_stride)  # [S]
        videos = torch.arange(self.windows.videos)  # [V]
        self.indices = (videos[:, None] * self.windows.starts_per_video + starts[None]).reshape(-1)  # [V * S]

    def __len__(self) -> int:
        return len(self.indices)

    def batches(self, batch_size: int):
        for i in range(0, len(self.indices), batch_size):
            td = self.windows.get_batch(self.indices[i : i + batch_size])
            yield td["pixels"], td["boxes"]
