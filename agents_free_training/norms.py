"""Every normalisation layer of the backbone, in one place: the exact-numerics BatchNorm and GroupNorm, the norm
factory the backbone builds them with, the BatchNorms synchronised over the global batch of several processes,
and precise BatchNorm statistics (population mean and variance recomputed as a cumulative average over batches)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.optim.swa_utils import update_bn

from .errors import StudyError
from .model_config import GROUP_NORM_GROUPS

NormFactory = Callable[[int], nn.Module]


def shifted_moments(x: Tensor, dims: tuple[int, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """(x - mean, mean, biased variance) over `dims` (keepdim), computed so a constant slice gives exactly 0 and 0.

    The first element of each slice is subtracted before any sum (shifted-data statistics): a constant slice then
    becomes exact zeros, whose mean, variance and centred values are exactly 0 however ATen sums them, whereas a
    plain float sum of a constant leaves rounding residue that the norms' 1/sqrt(eps) amplifies. The shift is
    detached: it cancels algebraically, so the gradient is the plain one.
    """
    first = tuple(slice(0, 1) if d in dims else slice(None) for d in range(x.dim()))
    shift = x[first].detach()  # one element per slice, keepdim shape
    shifted = x - shift
    var, shifted_mean = torch.var_mean(shifted, dims, correction=0, keepdim=True)
    return shifted - shifted_mean, shift + shifted_mean.detach(), var


class ExactBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d computing (x - mean) * (gamma / sqrt(var + eps)) + beta with `shifted_moments` statistics.

    Same parameters, buffers and running-statistics rule as nn.BatchNorm2d (momentum, or a cumulative average when
    momentum is None; unbiased running variance), so state dicts load either way. A constant map gives exactly beta
    in training mode; in eval mode the map minus running_mean is what gets scaled.
    """

    def forward(self, x: Tensor) -> Tensor:  # [B, C, h, w] -> [B, C, h, w]
        batch, channels, height, width = x.shape
        if self.training or self.running_mean is None:
            # Statistics over the rows of a [B*h*w, C] view (free for channels_last maps): reducing its contiguous
            # dim 0 measured ~20% faster on this CPU than reducing dims (0, 2, 3) of the 4-D tensor.
            rows = x.permute(0, 2, 3, 1).reshape(-1, channels)  # [B*h*w, C]
            centred, mean, var = shifted_moments(rows, (0,))  # [B*h*w, C], [1, C], [1, C]
            if self.training and self.track_running_stats:
                self._update_running_stats(mean.view(channels), var.detach().view(channels), rows.shape[0])
            centred = centred.view(batch, height, width, channels).permute(0, 3, 1, 2)  # [B, C, h, w]
            var = var.view(1, channels, 1, 1)
        else:
            centred = x - self.running_mean.view(1, channels, 1, 1)  # [B, C, h, w]
            var = self.running_var.view(1, channels, 1, 1)
        scale = torch.rsqrt(var + self.eps)  # [1, C, 1, 1]
        if self.weight is not None:
            scale = scale * self.weight.view(1, channels, 1, 1)
        if self.bias is None:
            return centred * scale
        return torch.addcmul(self.bias.view(1, channels, 1, 1), centred, scale)  # beta + (x - mean) * scale

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, var: Tensor, count: int) -> None:
        if count < 2:
            raise ValueError(f"Expected more than 1 value per channel when training, got {count}")
        self.num_batches_tracked.add_(1)
        factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        # PyTorch's update r = (1 - f) r + f s written as r + f (s - r), with the unbiased batch variance: the same in
        # exact arithmetic, and a batch statistic equal to the running one leaves it exactly unchanged (the
        # (1 - f) form rounds c (1 - f) + c f away from c, e.g. for f = 1/3, and eval mode then amplifies that gap).
        self.running_mean.add_(mean - self.running_mean, alpha=factor)
        self.running_var.add_(var * (count / (count - 1)) - self.running_var, alpha=factor)


class ExactGroupNorm(nn.GroupNorm):
    """GroupNorm computing (x - mean) * (gamma / sqrt(var + eps)) + beta with `shifted_moments` statistics per
    sample and group, so a constant group gives exactly beta. Same parameters as nn.GroupNorm."""

    def forward(self, x: Tensor) -> Tensor:  # [B, C, h, w] -> [B, C, h, w]
        batch, channels = x.shape[:2]
        groups = self.num_groups
        # Splitting C is a view (no copy) for both contiguous and channels_last layouts.
        grouped = x.reshape(batch, groups, channels // groups, *x.shape[2:])  # [B, G, C/G, h, w]
        centred, _, var = shifted_moments(grouped, (2, 3, 4))  # [B, G, C/G, h, w], _, [B, G, 1, 1, 1]
        scale = torch.rsqrt(var + self.eps)  # [B, G, 1, 1, 1]
        affine_shape = (1, groups, channels // groups, 1, 1)
        if self.weight is not None:
            scale = scale * self.weight.view(affine_shape)  # [B, G, C/G, 1, 1]
        if self.bias is None:
            return (centred * scale).view(x.shape)
        return torch.addcmul(self.bias.view(affine_shape), centred, scale).view(x.shape)  # beta + (x - mean) * scale


def make_norm_factory(norm: str, numerics: str = "native") -> NormFactory:
    """Return a constructor channels -> norm layer for the backbone: norm "batch" or "group", numerics "native"
    (PyTorch's kernels) or "exact" (`ExactBatchNorm2d`, `ExactGroupNorm`)."""
    if numerics not in ("native", "exact"):
        raise StudyError(f"norm_numerics={numerics!r}: must be one of native, exact")
    exact = numerics == "exact"
    if norm == "batch":
        return ExactBatchNorm2d if exact else nn.BatchNorm2d
    if norm == "group":
        group_norm = ExactGroupNorm if exact else nn.GroupNorm
        return lambda channels: group_norm(GROUP_NORM_GROUPS, channels)
    raise StudyError(f"norm={norm!r}: must be one of batch, group")


# --------------------------------------------------------------------------------------------------
# Collectives with gradients
class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks; its backward sums the incoming gradients over ranks (d sum_k L_k / d x_r)."""

    @staticmethod
    def forward(ctx, x: Tensor, group) -> Tensor:
        ctx.group = group
        out = x.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, group=group)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        grad = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(grad, group=ctx.group)
        return grad, None


def global_sum(x: Tensor, group) -> Tensor:
    return _AllReduceSum.apply(x, group)


# --------------------------------------------------------------------------------------------------
# Norms and random maps that see the global batch
class SyncBatchNorm2d(nn.BatchNorm2d):
    """nn.BatchNorm2d (native numerics) whose training statistics are those of the global batch.

    mean = sum_r sum(x_r) / N and biased var = sum_r sum((x_r - mean)^2) / N (two all-reduces, N = K * local
    count); output (x - mean) / sqrt(var + eps) * gamma + beta; running statistics (1 - f) r + f s with the unbiased
    variance, as PyTorch's kernel does. Eval mode is nn.BatchNorm2d's (running statistics, no communication).
    Same parameters and buffers, so state dicts load either way.
    """

    sync_group = None
    sync_size = 1

    def forward(self, x: Tensor) -> Tensor:  # [B, C, h, w] -> [B, C, h, w]
        if not self.training:
            return super().forward(x)
        batch, channels, height, width = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(-1, channels)  # [B*h*w, C], a view for channels_last maps
        count = rows.shape[0] * self.sync_size
        mean = global_sum(rows.sum(0), self.sync_group) / count  # [C]
        centred = rows - mean  # [B*h*w, C]
        var = global_sum(centred.square().sum(0), self.sync_group) / count  # [C]
        if self.track_running_stats:
            self._update_running_stats(mean.detach(), var.detach(), count)
        scale = torch.rsqrt(var + self.eps)  # [C]
        if self.weight is not None:
            scale = scale * self.weight
        out = centred * scale if self.bias is None else torch.addcmul(self.bias, centred, scale)
        return out.view(batch, height, width, channels).permute(0, 3, 1, 2)  # [B, C, h, w] channels_last

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, var: Tensor, count: int) -> None:
        if count < 2:
            raise ValueError(f"Expected more than 1 value per channel when training, got {count}")
        self.num_batches_tracked.add_(1)
        factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        self.running_mean.mul_(1 - factor).add_(mean, alpha=factor)
        self.running_var.mul_(1 - factor).add_(var * (count / (count - 1)), alpha=factor)


class SyncExactBatchNorm2d(ExactBatchNorm2d):
    """ExactBatchNorm2d whose training statistics are those of the global batch, with the same numerics.

    The shift is the global batch's first row (rank 0's, broadcast), so a constant map is exact zeros on every
    rank after shifting and normalises to exactly beta, as in one process; the running update is
    ExactBatchNorm2d's r + f (s - r). Eval mode is ExactBatchNorm2d's.
    """

    sync_group = None
    sync_size = 1

    def forward(self, x: Tensor) -> Tensor:  # [B, C, h, w] -> [B, C, h, w]
        if not self.training:
            return super().forward(x)
        batch, channels, height, width = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(-1, channels)  # [B*h*w, C]
        count = rows.shape[0] * self.sync_size
        shift = rows[:1].detach().clone()  # [1, C]
        dist.broadcast(shift, src=0, group=self.sync_group)
        shifted = rows - shift
        shifted_mean = global_sum(shifted.sum(0, keepdim=True), self.sync_group) / count  # [1, C]
        centred = shifted - shifted_mean  # [B*h*w, C]
        var = global_sum(centred.square().sum(0, keepdim=True), self.sync_group) / count  # [1, C]
        if self.track_running_stats:
            self._update_running_stats((shift + shifted_mean.detach()).view(channels), var.detach().view(channels),
                                       count)
        scale = torch.rsqrt(var + self.eps)  # [1, C]
        if self.weight is not None:
            scale = scale * self.weight.view(1, channels)
        out = centred * scale if self.bias is None else torch.addcmul(self.bias.view(1, channels), centred, scale)
        return out.view(batch, height, width, channels).permute(0, 3, 1, 2)  # [B, C, h, w] channels_last


# --------------------------------------------------------------------------------------------------
# Precise BatchNorm statistics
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
