"""Position-information probe: how well box centres can be read linearly from RoI-pooled feature maps.

RPCIN sees positions only through *where* RoIAlign pools. This probe pools a map at many random
ball-sized boxes, fits a ridge regression from the pooled features to the normalised box centres
on half the boxes and reports the held-out R^2: near 1 means the map tells a box where it is,
near 0 (or below) means pooled features look alike wherever the box is.

What is pooled: the RoIAlign output of the probed map (C x 3 x 3, the model's RoIAlign settings),
flattened. The model's object-state convs are left out on purpose: they act on each box's pooled
features alone, so they can only lose position information, never add it, and at random init they
would just mix it through an arbitrary non-linearity.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterable

import torch
from torch import Tensor
from torchvision.ops import roi_align

from kernels.videos import render_videos
from kernels.scene_config import PRESETS

from .cli_choices import NORM_STATISTICS, PROBE_SOURCES
from .errors import StudyError
from .model import RPCIN
from .model_config import ModelConfig
from .norms import recompute_batchnorm_statistics
from .run_dir import init_model
from .seeds import PROBE_SCENE_SEED

FeatureFn = Callable[[int, torch.Generator], Tensor]
"""(batch, generator) -> feature maps [batch, C, h, w]."""

FramesFn = Callable[[int, torch.Generator], Tensor]
"""(batch, generator) -> float32 frames [batch, 3, H, W] in [0, 1]."""

CALIBRATION_BATCHES = 4
"""Probe batches whose statistics become a fresh model's BatchNorm statistics (norm_statistics="calibrated")."""
BALL_RADIUS = 2.0  # SimB ball radius in pixels: boxes are 2r = 4 px wide


def random_ball_boxes(count: int, height: int, width: int, generator: torch.Generator) -> Tensor:
    """[count, 4] pixel boxes (x1, y1, x2, y2), 4 px wide, centres uniform over where a SimB ball's
    centre may lie (r <= x <= W - 1 - r, r <= y <= H - 1 - r)."""
    r = BALL_RADIUS
    unit = torch.rand(count, 2, generator=generator)  # [count, 2]
    cx = r + unit[:, 0] * (width - 1 - 2 * r)
    cy = r + unit[:, 1] * (height - 1 - 2 * r)
    return torch.stack([cx - r, cy - r, cx + r, cy + r], dim=1)


def pooled_box_features(
    maps: Tensor, boxes: Tensor, spatial_scale: float, roi_size: int = 3, sampling_ratio: int = 1
) -> Tensor:
    """RoIAlign (aligned=False, as the model) of maps [B, C, h, w] at boxes [B, M, 4] -> [B*M, C*S*S]."""
    images, per_image, _ = boxes.shape
    image_index = torch.arange(images, dtype=boxes.dtype).repeat_interleave(per_image)  # [B*M]
    rois = torch.cat([image_index[:, None], boxes.reshape(-1, 4)], dim=1).to(maps.device, maps.dtype)
    pooled = roi_align(
        maps, rois, output_size=(roi_size, roi_size), spatial_scale=spatial_scale,
        sampling_ratio=sampling_ratio, aligned=False,
    )  # [B*M, C, S, S]
    return pooled.flatten(1)


def ridge_heldout_r2(
    train_x: Tensor, train_y: Tensor, test_x: Tensor, test_y: Tensor, ridge: float = 1e-3
) -> Tensor:
    """Held-out R^2 per target column of a closed-form ridge regression (float64).

    Features are standardised with the training mean/std (constant columns become 0); a bias
    column is added and left unpenalised; columns constant up to rounding are dropped; the penalty is ridge * n_train on each standardised
    weight, i.e. `ridge` is relative to unit feature variance. R^2 = 1 - SSE / SST on the test
    half, SST about the test mean, so predicting the mean scores ~0 and worse scores < 0.
    """
    train_x, test_x = train_x.double(), test_x.double()
    train_y, test_y = train_y.double(), test_y.double()
    mean = train_x.mean(0)
    std = train_x.std(0, unbiased=False)
    # A column whose spread is at float32-rounding level relative to the features' own scale is
    # constant: standardising it would blow rounding noise up into a spurious signal.
    magnitude = (mean.abs() + std).max().clamp_min(1e-30)
    scale = torch.where(std > 1e-5 * magnitude, 1.0 / std, torch.zeros_like(std))
    design = torch.cat([(train_x - mean) * scale, torch.ones(len(train_x), 1, dtype=torch.float64)], 1)
    penalty = torch.full((design.shape[1],), ridge * len(train_x), dtype=torch.float64)
    penalty[-1] = 0.0  # the bias is free
    gram = design.t() @ design + torch.diag(penalty)  # [d+1, d+1]
    weights = torch.linalg.solve(gram, design.t() @ train_y)  # [d+1, k]
    test_design = torch.cat([(test_x - mean) * scale, torch.ones(len(test_x), 1, dtype=torch.float64)], 1)
    residual = test_y - test_design @ weights
    sse = (residual**2).sum(0)
    sst = ((test_y - test_y.mean(0)) ** 2).sum(0)
    return 1.0 - sse / sst.clamp_min(1e-300)


class _SpatialVariation:
    """Accumulates spatial_std = sqrt(mean over maps & channels of the variance across positions /
    mean over channels of the variance across maps & positions). In [0, 1] by the law of total
    variance: 0 when every map is constant in space, 1 when maps differ only across space."""

    def __init__(self) -> None:
        self.within_sum = 0.0
        self.maps = 0
        self.sum: Tensor | None = None
        self.sum_sq: Tensor | None = None
        self.count = 0

    def add(self, maps: Tensor) -> None:  # [B, C, h, w]
        maps = maps.double()
        self.within_sum += maps.var(dim=(2, 3), unbiased=False).mean(1).sum().item()
        self.maps += maps.shape[0]
        per_channel = maps.transpose(0, 1).reshape(maps.shape[1], -1)  # [C, B*h*w]
        total, total_sq = per_channel.sum(1), (per_channel**2).sum(1)
        self.sum = total if self.sum is None else self.sum + total
        self.sum_sq = total_sq if self.sum_sq is None else self.sum_sq + total_sq
        self.count += per_channel.shape[1]

    def value(self, eps: float = 1e-12) -> float:
        assert self.sum is not None and self.sum_sq is not None
        mean = self.sum / self.count
        total_var = (self.sum_sq / self.count - mean**2).clamp_min(0).mean().item()
        within = self.within_sum / self.maps
        return math.sqrt(within / (total_var + eps)) if total_var > eps else 0.0


def probe_from_feature_fn(
    feature_fn: FeatureFn,
    height: int,
    width: int,
    num_boxes: int = 4096,
    batch: int = 32,
    boxes_per_image: int = 16,
    seed: int = 0,
    ridge: float = 1e-3,
    spatial_scale: float = 0.25,
    roi_size: int = 3,
    sampling_ratio: int = 1,
) -> dict[str, float | int]:
    """Probe any map source: feature_fn(batch, generator) -> maps [batch, C, h, w] of H x W images.

    Draws ceil(num_boxes / boxes_per_image) maps in batches of `batch`, pools each at
    `boxes_per_image` random ball boxes, fits ridge on the first half of the maps' boxes and tests
    on the second half (so the test maps are unseen). Returns r2 (mean over cx, cy), r2_cx, r2_cy,
    spatial_std (see `_SpatialVariation`), num_train, num_test, feature_dim.
    """
    for name, value in (("num_boxes", num_boxes), ("batch", batch), ("boxes_per_image", boxes_per_image)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise StudyError(f"{name}={value!r}: must be an integer >= 1")
    generator = torch.Generator().manual_seed(seed)
    num_maps = max(2, math.ceil(num_boxes / boxes_per_image))
    features, targets = [], []
    variation = _SpatialVariation()
    done = 0
    while done < num_maps:
        size = min(batch, num_maps - done)
        maps = feature_fn(size, generator)  # [size, C, h, w]
        boxes = torch.stack([random_ball_boxes(boxes_per_image, height, width, generator) for _ in range(size)])
        features.append(pooled_box_features(maps, boxes, spatial_scale, roi_size, sampling_ratio).cpu())
        centres = torch.stack(
            [(boxes[..., 0] + boxes[..., 2]) / 2 / width, (boxes[..., 1] + boxes[..., 3]) / 2 / height], dim=-1
        )  # [size, M, 2] normalised (cx, cy)
        targets.append(centres.reshape(-1, 2))
        variation.add(maps.detach().cpu())
        done += size
    x, y = torch.cat(features), torch.cat(targets)  # [n, d], [n, 2]
    half = (num_maps // 2) * boxes_per_image
    r2 = ridge_heldout_r2(x[:half], y[:half], x[half:], y[half:], ridge)
    return {
        "r2": r2.mean().item(),
        "r2_cx": r2[0].item(),
        "r2_cy": r2[1].item(),
        "spatial_std": variation.value(),
        "num_train": half,
        "num_test": len(x) - half,
        "feature_dim": x.shape[1],
    }


def uniform_noise_frames(height: int, width: int) -> FramesFn:
    """Frames of i.i.d. uniform [0, 1) pixels: image content with no position cue of its own."""
    return lambda count, generator: torch.rand(count, 3, height, width, generator=generator)


def probe_position(
    config: ModelConfig,
    model: RPCIN | None = None,
    num_boxes: int = 4096,
    batch: int = 32,
    seed: int = 0,
    ridge: float = 1e-3,
    frames_fn: FramesFn | None = None,
    source: str = "features",
    boxes_per_image: int = 16,
    norm_statistics: str = "running",
) -> dict[str, object]:
    """Position information in an RPCIN backbone's maps (eval mode, no grad).

    model: probed if given (must be built from a config equal to `config`), else a fresh
    RPCIN(config) initialised from `seed`; its `random` input generator is reseeded with `seed` either way.
    source: "features" (the map boxes are pooled from; default), "hourglass_output" or
    "hourglass_input".
    frames_fn(batch, generator) supplies the frames for `visual` input; when None, frames are
    uniform random pixel noise, so any position signal comes from the network (padding, input
    variation), not from the image. Synthetic inputs ignore frames, and `random` input draws fresh
    values every batch. norm_statistics: "calibrated" first recomputes every BatchNorm's statistics
    from CALIBRATION_BATCHES batches of the same frames (precise BatchNorm; a fresh model's running
    statistics are 0 and 1, which no trained model has), "running" uses the statistics the model has;
    both probe in eval mode, so every batch is normalised alike. The model's state is restored
    afterwards.
    Returns probe_from_feature_fn's dict plus the config's knobs, `source`, `frames` (how frames
    were made) and `norm_statistics`.
    """
    if source not in PROBE_SOURCES:
        raise StudyError(f"source={source!r}: not one of {', '.join(PROBE_SOURCES)}")
    if model is not None and model.config != config:
        raise StudyError("model: built from a different ModelConfig than the one passed")
    height, width = config.image_height, config.image_width
    if config.hourglass_input != "visual":
        frames_kind = "unused (synthetic hourglass input)"
    else:
        frames_kind = "frames_fn" if frames_fn is not None else "uniform noise"
    make_frames = frames_fn if frames_fn is not None else uniform_noise_frames(height, width)
    if norm_statistics not in NORM_STATISTICS:
        raise StudyError(f"norm_statistics={norm_statistics!r}: not one of {', '.join(NORM_STATISTICS)}")
    probed = model if model is not None else init_model(config, seed)
    probed.reseed_random_input(seed)  # seeds.py: probe
    was_training = probed.training
    saved = {k: v.clone() for k, v in probed.state_dict().items() if isinstance(v, Tensor)}
    device = next(probed.parameters()).device

    def feature_fn(count: int, generator: torch.Generator) -> Tensor:
        frames = make_frames(count, generator).to(device)  # [count, 3, H, W]
        return probed.feature_maps(frames)[source]  # [count, C, H/4, W/4]

    try:
        if norm_statistics == "calibrated":
            generator = torch.Generator().manual_seed(seed + 1)  # other frames than the probed ones
            recompute_batchnorm_statistics(probed, range(CALIBRATION_BATCHES), lambda _: feature_fn(batch, generator))
        probed.eval()
        with torch.no_grad():
            result = probe_from_feature_fn(
                feature_fn, height, width, num_boxes=num_boxes, batch=batch,
                boxes_per_image=boxes_per_image, seed=seed, ridge=ridge,
                spatial_scale=config.spatial_scale, roi_size=config.roi_size,
                sampling_ratio=config.roi_sampling_ratio,
            )
    finally:
        probed.load_state_dict({**probed.state_dict(), **saved})  # batch statistics must not move running ones
        probed.train(was_training)
    return {
        "hourglass_input": config.hourglass_input,
        "padding_mode": config.padding_mode,
        "padding_size": config.padding_size,
        "hourglass_bias": config.hourglass_bias,
        "norm": config.norm,
        "source": source,
        "frames": frames_kind,
        "norm_numerics": config.norm_numerics,
        "norm_statistics": norm_statistics,
        **result,
    }


def probe_grid(
    base: ModelConfig,
    inputs: Iterable[str],
    padding_modes: Iterable[str],
    biases: Iterable[bool],
    **kw: object,
) -> list[dict[str, object]]:
    """probe_position for every (hourglass_input, padding_mode, hourglass_bias) combination of `base`;
    keyword arguments (num_boxes, seed, frames_fn, source, ...) go to probe_position."""
    rows = []
    modes, bias_values = list(padding_modes), list(biases)
    for hourglass_input in inputs:
        for padding_mode in modes:
            for bias in bias_values:
                config = dataclasses.replace(
                    base, hourglass_input=hourglass_input, padding_mode=padding_mode, hourglass_bias=bias
                )
                rows.append(probe_position(config, **kw))  # type: ignore[arg-type]
    return rows


def format_probe_table(rows: list[dict[str, object]]) -> str:
    """A fixed-width text table of probe rows (one line per configuration)."""
    header = f"{'input':<13} {'padding':<10} {'p':>2} {'bias':<5} {'norm':<6} {'numerics':<8} {'stats':<7} " \
             f"{'source':<17} {'R2(cx)':>7} {'R2(cy)':>7} {'R2':>7} {'spatial_std':>11}"
    lines = [header, "-" * len(header)]
    for row in rows:
        lines.append(
            f"{row['hourglass_input']!s:<13} {row['padding_mode']!s:<10} {row['padding_size']!s:>2} "
            f"{'yes' if row['hourglass_bias'] else 'no':<5} {row['norm']!s:<6} {row['norm_numerics']!s:<8} "
            f"{row['norm_statistics']!s:<7} {row['source']!s:<17} "
            f"{row['r2_cx']:>7.3f} {row['r2_cy']:>7.3f} {row['r2']:>7.3f} {row['spatial_std']:>11.3f}"
        )
    return "\n".join(lines)


def scene_frames(preset_name: str) -> FramesFn:
    """Frames for `visual` input: first frames of consecutive test scenes of the preset (seeds.py: probe_scenes)."""
    scene = PRESETS[preset_name]
    counter = {"next": 0}

    def frames(count: int, generator: torch.Generator) -> Tensor:
        k = counter["next"]
        counter["next"] += count
        pixels = render_videos(scene, PROBE_SCENE_SEED, "test", k, k + count, 1)["pixels"][:, 0]  # [count, H, W, 3]
        return pixels.permute(0, 3, 1, 2).float().div_(255.0)

    return frames
