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
    return warmup_cosine(cfg.lr, cfg.warmup_steps, cfg.steps, step)


def warmup_cosine(lr: float, warmup_steps: int, steps: int, step: int) -> float:
    """The reference's rate at `step`: lr * step / warmup_steps while warming up, then 0.5 lr (1 + cos(pi step / steps))."""
    if step < warmup_steps:
        return lr * step / warmup_steps
    return 0.5 * lr * (1 + math.cos(math.pi * step / steps))


class WarmupCosineLR(torch.optim.lr_scheduler.LRScheduler):
    """The reference's schedule as a torch scheduler: `step()` after each optimiser step sets the next step's rate.

    The rate is the closed form warmup_cosine(lr, warmup_steps, steps, last_epoch), not a product of factors applied
    step after step (torch's LinearLR + CosineAnnealingLR chain): a resumed run gets the very floats an uninterrupted
    one does. Its state_dict (plain numbers) goes into the checkpoint and restores the position with the optimiser's.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> None:
        # Plain numbers, not the config: the state_dict is loaded with torch.load(weights_only=True).
        self.peak_lr, self.warmup_steps, self.total_steps = float(cfg.lr), int(cfg.warmup_steps), int(cfg.steps)
        super().__init__(optimizer)

    def rate(self, step: int) -> float:
        return warmup_cosine(self.peak_lr, self.warmup_steps, self.total_steps, step)

    def get_lr(self) -> list[float]:
        return [self.rate(self.last_epoch) for _ in self.optimizer.param_groups]

    def seek(self, step: int) -> None:
        """Put the schedule at `step` (the next optimiser step runs at rate(step)): for a checkpoint that holds no
        scheduler state (written before the schedule was an lr_scheduler)."""
        self.last_epoch = step
        for g in self.optimizer.param_groups:
            g["lr"] = self.rate(step)
        self._last_lr = [g["lr"] for g in self.optimizer.param_groups]


def prediction_loss(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Squared error summed over (cx, cy, w, h), averaged over balls and batch, weighted over steps.

    pred, target [B, T, N, 4]; weights [T] summing to 1.
    """
    per_step = (pred - target).pow(2).sum(-1).mean((0, 2))  # [T]
    return (per_step * weights).sum()
