"""Precise BatchNorm statistics: population mean and variance recomputed as a cumulative average over batches."""

from __future__ import annotations

from collections.abc import Callable

import torch


@torch.no_grad()
def recompute_batchnorm_statistics(model: torch.nn.Module, run_batches: Callable[[], None]) -> int:
    """Reset every BatchNorm's running statistics, call `run_batches()` (which runs forward passes) with the model
    in train mode and each BatchNorm averaging cumulatively (momentum None), then put the momenta back and leave
    the model in eval mode. Returns how many BatchNorm layers were recomputed (0 with GroupNorm).

    With exact normalisation numerics a constant map's recomputed mean is the map itself, exactly, so eval mode
    sees no gap between the two (training's momentum updates never close it in float32).
    """
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # PyTorch's cumulative moving average
    model.train()
    try:
        run_batches()
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        model.eval()
    return len(norms)
