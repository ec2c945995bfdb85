"""Every random stream of the study layer in one table: what it draws and how its seed follows from the run's seed.

Streams are derived, never shifted: nothing seeds or restores torch's global generator except `model_init`, which
seeds it once, in `run_dir.build_model`, right before the modules are constructed. The derivations keep the values
the project has always used, so runs made before this table existed train on the same data in the same order.
"""

from __future__ import annotations

import torch

FLIP_STREAM = 0xF11B
"""Tag mixed into the flip stream's seed, so flips and data order never share a stream."""

PICTURE_SCENE_SEED = 12345
"""Scene seed of the test video that the feature-map picture draws its frame from."""

PROBE_SCENE_SEED = 9_999
"""Scene seed of the test videos whose first frames `simb probe` feeds to `visual` input."""

SEED_STREAMS: dict[str, str] = {
    "model_init": "torch.manual_seed(seed) right before RPCIN is built: initial weights",
    "fixed_input": "torch.Generator().manual_seed(ModelConfig.seed): the fixed_random hourglass map (a buffer)",
    "random_input_train": "seed + 1: the model's own generator for `random` hourglass maps while training",
    "random_input_eval": "seed + 2: the same generator, reseeded at the start of every evaluation",
    "data_order": "mix(seed, epoch): a permutation of all training windows per epoch",
    "flips": f"mix(seed, step, {FLIP_STREAM:#x}): horizontal and vertical flips of each window of a step",
    "loader": "torch.Generator().manual_seed(seed): the DataLoader's base seed (workers draw nothing from it)",
    "scenes": "(preset, data_seed, split) -> kernels.split_stream: the dataset's scenes, independent of `seed`",
    "probe": "probe seed: box positions, noise frames and `random` maps of `simb probe`",
    "picture_scene": f"{PICTURE_SCENE_SEED}: the feature-map picture's test scene",
    "probe_scenes": f"{PROBE_SCENE_SEED}: the test scenes of `simb probe` for visual input",
}
"""Stream name -> what it draws and how its seed is derived."""


def mix(*values: int) -> int:
    """A 63-bit seed from several integers (splitmix64 steps), so nearby steps and epochs get unrelated streams."""
    x = 0x9E3779B97F4A7C15
    for v in values:
        x = (x ^ (v & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 31
    return x & 0x7FFFFFFFFFFFFFFF


def random_input_seed(run_seed: int, phase: str) -> int:
    """Seed of the model's `random`-input generator for `phase` ("train" or "eval")."""
    offsets = {"train": 1, "eval": 2}
    if phase not in offsets:
        raise ValueError(f"phase={phase!r} is not one of {', '.join(offsets)}")
    return run_seed + offsets[phase]


def data_order_generator(run_seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(mix(run_seed, epoch))


def flip_generator(run_seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(mix(run_seed, step, FLIP_STREAM))
