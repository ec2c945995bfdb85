"""Precise BatchNorm statistics: population mean and variance recomputed as a cumulative average over batches."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch.optim.swa_utils import update_bn


class _Forward(torch.nn.Module):
    """The model with another forward pass (e.g. the backbone only), as update_bn calls `module(batch)`."""

    def __init__(self, model: torch.nn.Module, forward: Callable[[Any], Any]) -> None:
        super().__init__()
        self.model, self._forward = model, forward

    def forward(self, batch: Any) -> Any:
        return self._forward(batch)


@torch.no_grad()
def recompute_batchnorm_statistics(model: torch.nn.Module, batches: Iterable[Any], forward: Callable[[Any], Any]) -> int:
    """torch.optim.swa_utils.update_bn over `batches`, each passed to `forward(batch)` (which runs `model`): every
    BatchNorm's running statistics reset, then a cumulative average (momentum None) of the batches' statistics in
    train mode. The momenta are put back (also when a batch raises) and the model is left in eval mode. Returns how
    many BatchNorm layers were recomputed (0 with GroupNorm; then no batch is run).

    With exact normalisation numerics a constant map's recomputed mean is the map itself, exactly, so eval mode
    sees no gap between the two (training's momentum updates never close it in float32).
    """
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    try:
        # update_bn hands a tuple's first element to the module: each batch goes in whole, whatever its type.
        update_bn(((batch,) for batch in batches), _Forward(model, forward))
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        model.eval()
    return len(norms)
