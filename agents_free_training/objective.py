"""What training minimises and when: the reference's time-weighted box loss, tau and learning-rate schedules."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .run_config import TrainConfig


def time_weights(tau: float, steps: int) -> Tensor:
    """tau^t / sum_t tau^t for t = 0..steps-1: [steps]."""
    w = torch.tensor(tau, dtype=torch.float64) ** torch.arange(steps, dtype=torch.float64)
    return (w / w.sum()).float()


def tau_at(cfg: TrainConfig, step: int) -> float:
    """tau rises linearly from tau_start to 1 over training."""
    return cfg.tau_start + (1.0 - cfg.tau_start) * min(1.0, step / max(1, cfg.steps - 1))


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up from 0 over warmup_steps, then cosine decay over the whole run."""
    if step < cfg.warmup_steps:
        return cfg.lr * step / cfg.warmup_steps
    return 0.5 * cfg.lr * (1 + math.cos(math.pi * step / cfg.steps))


def prediction_loss(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Squared error summed over (cx, cy, w, h), averaged over balls and batch, weighted over steps.

    pred, target [B, T, N, 4]; weights [T] summing to 1.
    """
    per_step = (pred - target).pow(2).sum(-1).mean((0, 2))  # [T]
    return (per_step * weights).sum()
