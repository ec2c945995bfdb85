"""Floating-point work of a run's model: FLOPs of one training sample and one evaluation window, and its parameters.

Counted with torch's FlopCounterMode: convolutions and matrix products, forward and backward. RoIAlign, norms,
activations and Adam are not counted, so every count is a lower bound. Both counts are linear in the batch (every
counted operation is per sample), so they are taken on a small batch and divided by it.
"""

from __future__ import annotations

import dataclasses

import torch
from torch.utils.flop_counter import FlopCounterMode

from .run_config import TrainConfig
from .run_dir import build_model
from .seeds import random_input_seed
from .trainer import make_optimizer, train_step
from .windows import split_window

COUNT_BATCH = 2
"""Windows of the batch the counts are taken on (per-sample counts do not depend on it; a small one is fast)."""


def fake_batch(batch: int, frames: int, height: int = 64, width: int = 64, balls: int = 3
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 frames [B, L, H, W, 3] and pixel boxes [B, L, N, 4]: FLOPs do not depend on what the pixels show."""
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (batch, frames, height, width, 3), dtype=torch.uint8, generator=g)
    side = torch.tensor([width, height], dtype=torch.float32)
    centres = torch.rand(batch, frames, balls, 2, generator=g) * (side - 24) + 12  # [B, L, N, 2] px
    return pixels, torch.cat([centres - 5, centres + 5], -1)  # [B, L, N, 4]


def parameter_count(cfg: TrainConfig) -> int:
    """Trainable and frozen parameters of the run's model (every tensor of model.parameters())."""
    return sum(p.numel() for p in build_model(cfg).parameters())


def train_step_flops(cfg: TrainConfig, batch: int | None = None) -> int:
    """Counted FLOPs of one real training step (forward and backward, T_pred = cfg.t_pred) on `batch` windows
    (default the run's batch size)."""
    batch = batch or cfg.batch_size
    cfg = dataclasses.replace(cfg, batch_size=batch, device="cpu", precision="fp32")
    model = build_model(cfg).train()
    model.reseed_random_input(random_input_seed(cfg.seed, "train"))
    opt = make_optimizer(model, cfg)
    pixels, boxes = fake_batch(batch, cfg.t_ref + cfg.t_pred, cfg.model.image_height, cfg.model.image_width,
                               cfg.model.num_balls)
    with FlopCounterMode(display=False) as counter:
        train_step(model, opt, cfg, 0, pixels, boxes)
    return counter.get_total_flops()


def train_sample_flops(cfg: TrainConfig) -> float:
    """Counted training FLOPs per sample (one window, forward and backward) of the run's model."""
    return train_step_flops(cfg, COUNT_BATCH) / COUNT_BATCH


def eval_window_flops(cfg: TrainConfig) -> int:
    """Counted FLOPs of the evaluation forward pass over one test window (T_pred = cfg.eval_t_pred)."""
    model = build_model(dataclasses.replace(cfg, device="cpu", precision="fp32")).eval()
    pixels, boxes = fake_batch(1, cfg.t_ref + cfg.eval_t_pred, cfg.model.image_height, cfg.model.image_width,
                               cfg.model.num_balls)
    window = split_window(pixels, boxes, cfg.t_ref)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(window.frames, window.ref_boxes, cfg.eval_t_pred)
    return counter.get_total_flops()


def eval_windows(cfg: TrainConfig) -> int:
    """Test windows one evaluation of the run reads (every eval_window_stride-th start of each test video)."""
    per_video = (cfg.frames - (cfg.t_ref + cfg.eval_t_pred)) // cfg.eval_window_stride + 1
    return cfg.test_videos * per_video
