"""Training windows (t_ref + t_pred consecutive frames of pixels and boxes) from a generated dataset, a live env, or a replay buffer."""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler

from kernels import SceneConfig

from .billiards_env import BilliardsEnv, PassivePolicy

WINDOW_KEYS = ("pixels", "boxes")
"""The sample format shared by every source: pixels uint8 [..., L, H, W, 3] and boxes float32 [..., L, N, 4]."""

FRAME_KEYS = ("pixels", "boxes", "position", "velocity", "ball_mask")
"""Per-frame entries a window may carry (the dataset and the env name them alike)."""

PROVENANCE_KEYS = ("scene_index", "episode", "step_count")
"""Stored beside the frames in a replay buffer, so every sampled frame says which scene, episode and step it is."""


def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_window(t_ref, t_pred) -> int:
    _need(isinstance(t_ref, int) and t_ref >= 1, f"t_ref={t_ref!r}: must be an integer >= 1")
    _need(isinstance(t_pred, int) and t_pred >= 0, f"t_pred={t_pred!r}: must be an integer >= 0")
    return t_ref + t_pred


def _check_keys(keys) -> tuple[str, ...]:
    keys = tuple(keys)
    bad = [k for k in keys if k not in FRAME_KEYS]
    _need(keys and not bad, f"keys={list(keys)!r}: choose a non-empty subset of {', '.join(FRAME_KEYS)}")
    return keys


class DatasetWindows(torch.utils.data.Dataset):
    """Every window of `t_ref + t_pred` consecutive frames, at every start, in every video of a generated dataset.

    Index i is window start `i % starts_per_video` of video `i // starts_per_video`. `ds[i]` is a TensorDict [L]
    (L = t_ref + t_pred) with `pixels` uint8 [L, H, W, 3] and `boxes` float32 [L, N, 4]; `ds.get_batch(indices)`
    gathers a TensorDict [n, L] straight from the memmap (one row gather per key). A DataLoader fetches whole batches
    through `__getitems__`: `DataLoader(ds, batch_size=64, shuffle=True, collate_fn=lambda batch: batch)`.
    """

    def __init__(self, root: str | os.PathLike, t_ref: int = 4, t_pred: int = 20, keys: Sequence[str] = WINDOW_KEYS) -> None:
        self.window = L = _check_window(t_ref, t_pred)
        self.t_ref, self.t_pred = t_ref, t_pred
        self.keys = _check_keys(keys)
        self.root = Path(root)
        _need((self.root / "meta.json").is_file(), f"root={str(root)!r}: not a tensordict memmap dataset (no meta.json)")
        self.data = TensorDict.load_memmap(self.root)
        missing = [k for k in self.keys if k not in self.data.keys()]
        _need(not missing, f"keys {missing}: not in the dataset at {str(root)!r} (it has {', '.join(sorted(self.data.keys()))})")
        self.videos, self.frames = self.data[self.keys[0]].shape[:2]
        _need(L <= self.frames, f"t_ref + t_pred = {L}: longer than the dataset's {self.frames} frames per video")
        self.starts_per_video = self.frames - L + 1
        from kernels.generate import read_meta

        self.meta = read_meta(self.root) or {}
        # Videos and frames flattened into one row axis: a window is L consecutive rows, gathered by index_select.
        self._rows = {k: self.data[k].reshape(self.videos * self.frames, *self.data[k].shape[2:]) for k in self.keys}
        self._offsets = torch.arange(L, dtype=torch.int64)  # [L]

    def __len__(self) -> int:
        return self.videos * self.starts_per_video

    def locate(self, index: int) -> tuple[int, int]:
        """(video, first frame) of window `index`."""
        n = len(self)
        _need(-n <= index < n, f"index={index}: out of range for {n} windows")
        index %= n
        return index // self.starts_per_video, index % self.starts_per_video

    def __getitem__(self, index: int) -> TensorDict:
        video, start = self.locate(int(index))
        out = {k: self.data[k][video, start : start + self.window].clone() for k in self.keys}
        return TensorDict(out, batch_size=[self.window])

    def get_batch(self, indices: Sequence[int] | torch.Tensor) -> TensorDict:
        """Windows `indices` as one TensorDict [n, L]."""
        idx = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)  # [n]
        n = len(self)
        _need(
            idx.numel() == 0 or (int(idx.min()) >= -n and int(idx.max()) < n),
            f"indices span [{int(idx.min()) if idx.numel() else 0}, {int(idx.max()) if idx.numel() else 0}]: out of range for {n} windows",
        )
        idx = idx % n
        video, start = idx // self.starts_per_video, idx % self.starts_per_video  # [n], [n]
        rows = (video * self.frames + start)[:, None] + self._offsets  # [n, L]
        flat = rows.reshape(-1)  # [n * L]
        out = {k: torch.index_select(r, 0, flat).reshape(len(idx), self.window, *r.shape[1:]) for k, r in self._rows.items()}
        return TensorDict(out, batch_size=[len(idx), self.window])

    __getitems__ = get_batch


class EnvWindows:
    """Endless batches of windows from passive rollouts of a live BilliardsEnv, in the DatasetWindows format.

    Each batch is a TensorDict [batch_size, L] (L = t_ref + t_pred) of `keys` (default pixels and boxes). Batch k
    holds episode k of scenes `scene_offset .. scene_offset + batch_size - 1` of (preset, seed, split): fresh scenes
    every batch, the same batches whenever the iterator is restarted. Windows start at frame 0 of their episode,
    or, with `max_start > 0`, at a frame drawn uniformly from 0..max_start per scene (deterministic from the seed and
    the batch number); `max_start = F - L` samples windows as uniformly over starts as DatasetWindows over F-frame
    videos does, at the cost of rolling out up to max_start more steps per batch. Iteration starts at batch
    `start_batch` (to resume a run) and stops before batch `num_batches` (None: endless).
    """

    def __init__(
        self,
        preset: str = "simb-split",
        batch_size: int = 64,
        t_ref: int = 4,
        t_pred: int = 20,
        seed: int = 0,
        split: str = "train",
        scene_offset: int = 0,
        max_start: int = 0,
        device: str | torch.device = "cpu",
        scene_config: SceneConfig | Mapping | None = None,
        keys: Sequence[str] = WINDOW_KEYS,
        num_batches: int | None = None,
        start_batch: int = 0,
    ) -> None:
        self.window = L = _check_window(t_ref, t_pred)
        self.keys = _check_keys(keys)
        _need(isinstance(max_start, int) and max_start >= 0, f"max_start={max_start!r}: must be an integer >= 0")
        _need(num_batches is None or (isinstance(num_batches, int) and num_batches >= 1), f"num_batches={num_batches!r}: must be None (endless) or an integer >= 1")
        _need(isinstance(start_batch, int) and start_batch >= 0, f"start_batch={start_batch!r}: must be an integer >= 0")
        self.seed, self.max_start, self.num_batches, self.start_batch = seed, max_start, num_batches, start_batch
        self.env = BilliardsEnv(
            preset,
            num_scenes=batch_size,
            seed=seed,
            split=split,
            device=device,
            max_steps=max(1, L - 1 + max_start),
            scene_offset=scene_offset,
            pixels="pixels" in self.keys,
            masks="ball_mask" in self.keys,
            scene_config=scene_config,
        )
        self.policy = PassivePolicy(self.env)
        self.batch_size = batch_size

    def __iter__(self) -> Iterator[TensorDict]:
        # Batch k is episode k: a restarted iterator repeats its batches, and start_batch resumes without replaying.
        self.env.set_seed(self.seed)
        self.env.set_next_episode(self.start_batch)
        k = self.start_batch
        while self.num_batches is None or k < self.num_batches:
            yield self._batch(k)
            k += 1

    def __len__(self) -> int:
        if self.num_batches is None:
            raise TypeError("EnvWindows is endless (num_batches=None)")
        return max(0, self.num_batches - self.start_batch)

    def _starts(self, batch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed((self.seed * 1_000_003 + batch) % 2**63)
        return torch.randint(0, self.max_start + 1, (self.batch_size,), generator=g)  # [B]

    def _batch(self, batch: int) -> TensorDict:
        env, L = self.env, self.window
        starts = self._starts(batch) if self.max_start else None
        last = L - 1 + (int(starts.max()) if starts is not None else 0)
        td = env.reset()
        frames = [td.select(*self.keys)]
        for _ in range(last):
            td = env.step(self.policy(td)).get("next")
            frames.append(td.select(*self.keys))
        rollout = torch.stack(frames, 1)  # [B, last + 1]
        if starts is None:
            return rollout
        t = starts.to(env.device)[:, None] + torch.arange(L, device=env.device)  # [B, L]
        b = torch.arange(self.batch_size, device=env.device)[:, None]  # [B, 1]
        return rollout[b, t]


# --------------------------------------------------------------------------------------------------
def make_window_buffer(
    max_size: int,
    t_ref: int = 4,
    t_pred: int = 20,
    scratch_dir: str | os.PathLike | None = None,
) -> ReplayBuffer:
    """A replay buffer of env rollouts [B, T] that samples windows of t_ref + t_pred frames inside one episode.

    The storage is a LazyMemmapStorage with ndim=2 (scene, time), so `max_size` counts frames (scenes x steps);
    SliceSampler cuts slices of `t_ref + t_pred` at ("next", "done"), which the env sets at every truncation and
    `add_rollout` sets at the last step of every rollout.
    """
    L = _check_window(t_ref, t_pred)
    _need(isinstance(max_size, int) and max_size >= L, f"max_size={max_size!r}: must be an integer >= t_ref + t_pred = {L}")
    return ReplayBuffer(
        storage=LazyMemmapStorage(max_size, scratch_dir=scratch_dir, ndim=2),
        sampler=SliceSampler(slice_len=L, end_key=("next", "done"), strict_length=True, output_layout="batch_time"),
    )


def add_rollout(
    buffer: ReplayBuffer,
    env: BilliardsEnv,
    steps: int,
    policy=None,
    keys: Sequence[str] = WINDOW_KEYS,
) -> TensorDictBase:
    """Roll `env` out for `steps` steps (passive unless a policy is given), store its frames in `buffer`, return what was stored.

    The rollout starts with a reset (new episodes) and its last step is marked done, so no window joins two
    rollouts. A stored step keeps its root frame (frame t of its episode); the final frame of an episode lives only
    in ("next", ...), so windows are drawn from frames 0 .. max_steps - 1 of each episode.
    """
    keys = _check_keys(keys)
    _need(isinstance(steps, int) and steps >= 1, f"steps={steps!r}: must be an integer >= 1")
    policy = PassivePolicy(env) if policy is None else policy
    rollout = env.rollout(steps, policy=policy, break_when_any_done=False, set_truncated=True)  # [B, steps]
    stored = rollout.select(*keys, *PROVENANCE_KEYS, ("next", "done"), ("next", "truncated"))
    buffer.extend(stored)
    return stored


def sample_windows(buffer: ReplayBuffer, num_windows: int) -> TensorDictBase:
    """`num_windows` windows [num_windows, L] from a buffer made by make_window_buffer."""
    L = buffer.sampler.slice_len
    _need(isinstance(num_windows, int) and num_windows >= 1, f"num_windows={num_windows!r}: must be an integer >= 1")
    return buffer.sample(num_windows * L)


__all__ = [
    "DatasetWindows",
    "EnvWindows",
    "make_window_buffer",
    "add_rollout",
    "sample_windows",
    "WINDOW_KEYS",
    "FRAME_KEYS",
]
