"""Predictions from Python: load a trained run, roll it out from reference frames, get pixel trajectories back."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .batches import EvalWindows
from .errors import StudyError
from .model import RPCIN
from .run_config import TrainConfig, autocast
from .run_dir import load_trained_model
from .seeds import random_input_seed
from .windows import to_model_frames


@dataclass
class Run:
    """A trained run, ready to predict: its model (eval mode), config and the checkpoint's step."""

    model: RPCIN
    config: TrainConfig
    step: int
    run_dir: Path


@dataclass
class Prediction:
    """Predicted trajectories in pixels, the dataset's convention: x is the column, y the row."""

    boxes: Tensor
    """float32 [B, T, N, 4] (x1, y1, x2, y2) px of the T steps after the reference frames."""
    centres: Tensor
    """float32 [B, T, N, 2] (x, y) px: the boxes' centres."""


def load_run(run_dir: str | os.PathLike) -> Run:
    """The run in `run_dir` (its config.json and last checkpoint.pt) on the CPU; one-line StudyError when it is not a
    training run directory.

    Example:
        >>> run = load_run("runs/simb-...")  # doctest: +SKIP
        >>> predict_trajectories(run, pixels[:, :4], boxes[:, :4], 40).centres.shape  # doctest: +SKIP
        torch.Size([B, 40, 3, 2])
    """
    run_dir = Path(run_dir)
    model, cfg, step = load_trained_model(run_dir)
    return Run(model, cfg, step, run_dir)


def pixel_boxes(normalised: Tensor, height: int, width: int) -> Tensor:
    """The model's normalised (cx, cy, w, h) -> pixel (x1, y1, x2, y2): [..., 4] -> [..., 4] (windows.normalise_boxes
    inverted; a box of pixel width w spans x2 - x1 = w - 1)."""
    cx, cy, w, h = normalised.unbind(-1)
    half_w, half_h = (w * width - 1) / 2, (h * height - 1) / 2
    return torch.stack([cx * width - half_w, cy * height - half_h, cx * width + half_w, cy * height + half_h], -1)


@torch.no_grad()
def predict_trajectories(run: Run, frames: Tensor, boxes: Tensor, num_steps: int, reseed: bool = True) -> Prediction:
    """Roll the run's model out `num_steps` steps from reference frames and boxes, as its evaluation does.

    frames: uint8 [B, t_ref, H, W, 3] (the dataset's pixels); boxes: [B, t_ref, N, 4] pixel (x1, y1, x2, y2), the
    balls' boxes in those frames. t_ref, H, W and N are the run's (config.t_ref, the preset's image size and balls).
    reseed: restart a `random` input's stream at the evaluation's seed first; False continues it, so batches of one
    dataset get the draws one evaluation pass gives them.
    """
    cfg = run.config
    t_ref, height, width, balls = cfg.t_ref, cfg.model.image_height, cfg.model.image_width, cfg.model.num_balls
    if frames.dim() != 5 or tuple(frames.shape[1:]) != (t_ref, height, width, 3) or frames.dtype != torch.uint8:
        raise StudyError(f"frames={tuple(frames.shape)} {frames.dtype}: must be uint8 [B, {t_ref}, {height}, {width}, 3]")
    if tuple(boxes.shape) != (frames.shape[0], t_ref, balls, 4):
        raise StudyError(f"boxes={tuple(boxes.shape)}: must be [{frames.shape[0]}, {t_ref}, {balls}, 4] pixel boxes")
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise StudyError(f"num_steps={num_steps!r}: must be an integer >= 1")
    model = run.model.eval()
    device = next(model.parameters()).device
    if reseed:
        model.reseed_random_input(random_input_seed(cfg.seed, "eval"))  # `random` inputs: the evaluation's draws
    with autocast(cfg):
        pred = model(to_model_frames(frames.to(device)), boxes.to(device).float(), num_steps).float()  # [B, T, N, 4]
    px = pixel_boxes(pred.cpu(), height, width)  # [B, T, N, 4]
    return Prediction(px, (px[..., :2] + px[..., 2:]) / 2)


def predict_dataset(run: Run, data: str | os.PathLike, out: str | os.PathLike, num_steps: int | None = None,
                    window_stride: int | None = None, batch_size: int = 128) -> dict[str, np.ndarray]:
    """Predictions for every `window_stride`-th window of dataset `data` (default: the run's evaluation stride and
    eval_t_pred steps), written to `out` (.npz) and returned: boxes [W, T, N, 4] and centres [W, T, N, 2] predicted,
    true_boxes [W, T, N, 4], video [W] and start [W] (the window's first reference frame)."""
    out = Path(out)
    if out.suffix != ".npz":
        raise StudyError(f"out={str(out)!r}: must end in .npz")
    cfg = dataclasses.replace(run.config, test_data=str(data), eval_t_pred=num_steps or run.config.eval_t_pred,
                              eval_window_stride=window_stride or run.config.eval_window_stride)
    windows = EvalWindows(cfg, progress=False)
    boxes, true = [], []
    for k, (pixels, window_boxes) in enumerate(windows.batches(batch_size)):
        # One reseed for the whole pass, as the evaluator does: a reseed per batch would repeat the first batch's
        # `random` maps in every batch.
        boxes.append(predict_trajectories(run, pixels[:, : cfg.t_ref], window_boxes[:, : cfg.t_ref],
                                          cfg.eval_t_pred, reseed=k == 0).boxes)
        true.append(window_boxes[:, cfg.t_ref :].as_subclass(Tensor))
    px = torch.cat(boxes)  # [W, T, N, 4]
    per_video = windows.windows.starts_per_video
    result = {"boxes": px.numpy(), "centres": ((px[..., :2] + px[..., 2:]) / 2).numpy(),
              "true_boxes": torch.cat(true).numpy(), "video": (windows.indices // per_video).numpy(),
              "start": (windows.indices % per_video).numpy()}
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **result)
    return result
