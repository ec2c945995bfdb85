"""Videos of (scene config, seed, split) rendered by BilliardSim, exactly as a dataset stores them."""

from __future__ import annotations

import torch

from .scene_config import SceneConfig, split_stream
from .simb_errors import SimbError
from .simulator import BilliardSim


def placed_scenes(cfg: SceneConfig, seed: int, split: str, start: int, stop: int, frames: int, outputs: tuple[str, ...]):
    """A BilliardSim holding scenes start..stop-1 at frame 0, or SimbError when one cannot be placed."""
    sim = BilliardSim(cfg, stop - start, frames=frames, outputs=outputs)
    sim.reset(seed, split_stream(split), torch.arange(start, stop, dtype=torch.int64))
    failed = sim.failed_scenes()
    if len(failed):
        raise SimbError(
            f"num_balls={cfg.num_balls}: could not place {cfg.num_balls} balls of radius {cfg.radius:g} in scene "
            f"{start + int(failed[0])} after {cfg.init_max_tries} tries: use fewer or smaller balls"
        )
    return sim


def render_videos(cfg: SceneConfig, seed: int, split: str, start: int, stop: int, frames: int, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Videos start..stop-1 of (config, seed, split), exactly as stored in a dataset (also used by the env's tests)."""
    sim = placed_scenes(cfg, seed, split, start, stop, frames, ("pixels", "ball_mask"))
    fb = sim.run()
    B = stop - start
    return {
        "pixels": fb.pixels,
        "boxes": fb.boxes,
        "position": fb.position,
        "velocity": fb.velocity,
        "ball_mask": fb.ball_mask,
        "env_mask": sim.env_mask,
        "borders": sim.borders,
        "bar_center": sim.bar_center,
        "seed": torch.full((B,), seed, dtype=torch.int64),
        "scene_index": torch.arange(start, stop, dtype=torch.int64),
    }
