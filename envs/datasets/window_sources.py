"""Training windows (t_ref + t_pred consecutive frames of pixels and boxes) from a generated dataset, a live env, or a replay buffer."""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler

from kernels import SceneConfig

from ..billiards_env import BilliardsEnv, PassivePolicy
from ..env_errors import EnvError, is_int, need
from .format import FORMAT, read_meta
from .read import check_dataset_files

WINDOW_KEYS = ("pixels", "boxes")
"""The sample format shared by every source: pixels uint8 [..., L, H, W, 3] and boxes float32 [..., L, N, 4]."""

WINDOW_FRAME_KEYS = ("pixels", "boxes", "position", "velocity", "ball_mask")
"""Per-frame entries a training window may carry: those a generated dataset and the env both have, named alike."""

PROVENANCE_KEYS = ("scene_index", "episode", "step_count")
"""Stored beside the frames in a replay buffer, so every sampled frame says which scene, episode and step it is."""


def _check_window(t_ref, t_pred) -> int:
    need(is_int(t_ref) and t_ref >= 1, f"t_ref={t_ref!r}: must be an integer >= 1")
    need(is_int(t_pred) and t_pred >= 0, f"t_pred={t_pred!r}: must be an integer >= 0")
    return t_ref + t_pred


def _check_keys(keys) -> tuple[str, ...]:
    keys = (keys,) if isinstance(keys, str) else tuple(keys)
    bad = [k for k in keys if k not in WINDOW_FRAME_KEYS]
    need(keys and not bad, f"keys={list(keys)!r}: choose a non-empty subset of {', '.join(WINDOW_FRAME_KEYS)}")
    return keys


class DatasetWindows(torch.utils.data.Dataset):
    """Every window of `t_ref + t_pred` consecutive frames, at every start, in every video of a generated dataset.

    Index i is window start `i % starts_per_video` of video `i // starts_per_video`. `ds[i]` is a TensorDict [L]
    (L = t_ref + t_pred) with `pixels` uint8 [L, H, W, 3] and `boxes` float32 [L, N, 4]; `ds.get_batch(indices)`
    gathers a TensorDict [n, L] straight from the memmap (one row gather per key). A DataLoader fetches whole batches
    through `__getitems__`: `DataLoader(ds, batch_size=64, shuffle=True, collate_fn=lambda batch: batch)`.

    Args:
        root: a directory written by `simb generate` (a tensordict memmap dataset).
        t_ref: reference frames a window starts with, an integer >= 1 (defaults to 4).
        t_pred: frames to predict after them, an integer >= 0 (defaults to 20).
        keys: per-frame entries to load, a non-empty subset of WINDOW_FRAME_KEYS (defaults to pixels and boxes).

    Example:
        >>> import tempfile
        >>> from kernels import preset
        >>> from envs.datasets.write import generate_dataset
        >>> root = generate_dataset(tempfile.mkdtemp() + "/simb", preset("simb"), "simb", "train", videos=2,
        ...                         frames=10, seed=0, progress=False)
        >>> ds = DatasetWindows(root, t_ref=2, t_pred=3)
        >>> len(ds), ds.locate(7)
        (12, (1, 1))
        >>> ds.get_batch([0, 7])["pixels"].shape
        torch.Size([2, 5, 64, 64, 3])
    """

    def __init__(self, root: str | os.PathLike, t_ref: int = 4, t_pred: int = 20, keys: Sequence[str] = WINDOW_KEYS) -> None:
        self.window = L = _check_window(t_ref, t_pred)
        self.t_ref, self.t_pred = t_ref, t_pred
        self.keys = _check_keys(keys)
        self.root = Path(root)
        need((self.root / "meta.json").is_file(), f"root={str(root)!r}: not a tensordict memmap dataset (no meta.json)")
        self.meta = read_meta(self.root) or {}
        if self.meta.get("format") == FORMAT:
            check_dataset_files(self.root)  # a file of another size than recorded is refused before it is mapped
        try:
            # Read-only (copy-on-write) mappings: nothing a reader does reaches the files, and a short file is an
            # error here instead of being extended with zeros.
            self.data = TensorDict.load_memmap(self.root, mode="r")
        except (RuntimeError, OSError, ValueError, KeyError) as e:
            raise EnvError(f"root={str(root)!r}: cannot be mapped ({' '.join(str(e).split())})") from None
        missing = [k for k in self.keys if k not in self.data.keys()]
        need(not missing, f"keys={list(self.keys)!r}: {missing} not in the dataset at {str(root)!r} (it has {', '.join(sorted(self.data.keys()))})")
        self.videos, self.frames = self.data[self.keys[0]].shape[:2]
        need(L <= self.frames, f"t_ref={t_ref}, t_pred={t_pred}: t_ref + t_pred = {L} is longer than the dataset's {self.frames} frames per video")
        self.starts_per_video = self.frames - L + 1
        # Videos and frames flattened into one row axis: a window is L consecutive rows, gathered by index_select.
        self._rows = {k: self.data[k].reshape(self.videos * self.frames, *self.data[k].shape[2:]) for k in self.keys}
        self._offsets = torch.arange(L, dtype=torch.int64)  # [L]

    def __len__(self) -> int:
        return self.videos * self.starts_per_video

    def locate(self, index: int) -> tuple[int, int]:
        """(video, first frame) of window `index`."""
        n = len(self)
        need(-n <= index < n, f"index={index}: out of range for {n} windows (allowed -{n}..{n - 1})")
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
        if idx.numel():
            lo, hi = int(idx.min()), int(idx.max())
            need(lo >= -n and hi < n, f"indices=[{lo} .. {hi}] (min .. max): out of range for {n} windows (allowed -{n}..{n - 1})")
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

    Args:
        preset: scene family, "simb", "simb-border" or "simb-split".
        batch_size: windows a batch, the env's num_scenes (defaults to 64).
        t_ref: reference frames a window starts with, an integer >= 1 (defaults to 4).
        t_pred: frames to predict after them, an integer >= 0 (defaults to 20).
        seed: dataset seed, as `simb generate --seed` (defaults to 0).
        split: "train", "test" or "val".
        scene_offset: first scene of every batch (defaults to 0).
        max_start: latest window start, an integer >= 0 (defaults to 0: every window starts at frame 0).
        device: the env's device ("cpu" or "cuda[:k]").
        scene_config: None, a mapping of SceneConfig fields to replace in the preset, or a whole SceneConfig.
        keys: per-frame entries, a non-empty subset of WINDOW_FRAME_KEYS (defaults to pixels and boxes).
        num_batches: stop before this batch, None for endless (defaults to None).
        start_batch: first batch, to resume (defaults to 0).

    Example:
        >>> windows = EnvWindows("simb", batch_size=2, t_ref=2, t_pred=3, num_batches=2)
        >>> [batch["boxes"].shape for batch in windows]
        [torch.Size([2, 5, 3, 4]), torch.Size([2, 5, 3, 4])]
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
        need(is_int(batch_size) and batch_size >= 1, f"batch_size={batch_size!r}: must be an integer >= 1")
        need(is_int(max_start) and max_start >= 0, f"max_start={max_start!r}: must be an integer >= 0")
        need(num_batches is None or (is_int(num_batches) and num_batches >= 1), f"num_batches={num_batches!r}: must be None (endless) or an integer >= 1")
        need(is_int(start_batch) and start_batch >= 0, f"start_batch={start_batch!r}: must be an integer >= 0")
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

    Args:
        max_size: frames the buffer holds (scenes x steps), an integer >= t_ref + t_pred.
        t_ref, t_pred: the window, t_ref + t_pred consecutive frames of one episode.
        scratch_dir: where the memmap storage lives (None: a temporary directory).

    Example:
        >>> from envs import BilliardsEnv
        >>> buffer = make_window_buffer(1000, t_ref=2, t_pred=3)
        >>> stored = add_rollout(buffer, BilliardsEnv("simb", num_scenes=2, max_steps=8), steps=8)
        >>> sample_windows(buffer, 4)["pixels"].shape
        torch.Size([4, 5, 64, 64, 3])
    """
    L = _check_window(t_ref, t_pred)
    need(is_int(max_size) and max_size >= L, f"max_size={max_size!r}: must be an integer >= t_ref + t_pred = {L}")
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
    need(is_int(steps) and steps >= 1, f"steps={steps!r}: must be an integer >= 1")
    policy = PassivePolicy(env) if policy is None else policy
    rollout = env.rollout(steps, policy=policy, break_when_any_done=False, set_truncated=True)  # [B, steps]
    stored = rollout.select(*keys, *PROVENANCE_KEYS, ("next", "done"), ("next", "truncated"))
    buffer.extend(stored)
    return stored


def sample_windows(buffer: ReplayBuffer, num_windows: int) -> TensorDictBase:
    """`num_windows` windows [num_windows, L] from a buffer made by make_window_buffer."""
    L = buffer.sampler.slice_len
    need(is_int(num_windows) and num_windows >= 1, f"num_windows={num_windows!r}: must be an integer >= 1")
    return buffer.sample(num_windows * L)


__all__ = [
    "DatasetWindows",
    "EnvWindows",
    "make_window_buffer",
    "add_rollout",
    "sample_windows",
    "WINDOW_KEYS",
    "WINDOW_FRAME_KEYS",
]
