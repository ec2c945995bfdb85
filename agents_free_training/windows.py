"""Window maths shared by training, evaluation, pictures and benchmarks: frames to model input, boxes, flips, splits."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


def normalise_boxes(boxes: Tensor, height: int, width: int) -> Tensor:
    """Pixel (x1, y1, x2, y2) -> the reference's normalised (cx, cy, w, h): [..., 4] -> [..., 4]."""
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack([(x1 + x2) / 2 / width, (y1 + y2) / 2 / height, (x2 - x1 + 1) / width, (y2 - y1 + 1) / height], -1)


def flip_windows(frames: Tensor, boxes: Tensor, flip_x: Tensor, flip_y: Tensor) -> tuple[Tensor, Tensor]:
    """Flip whole windows: frames [B, T, H, W, 3], boxes [B, T, N, 4] px; flip_x, flip_y [B] bool.

    A pixel column c maps to W - 1 - c, so a point x maps to W - x (and a box's x1, x2 swap roles).
    """
    H, W = frames.shape[2], frames.shape[3]
    frames = torch.where(flip_x[:, None, None, None, None], frames.flip(3), frames)
    frames = torch.where(flip_y[:, None, None, None, None], frames.flip(2), frames)
    x1, y1, x2, y2 = boxes.unbind(-1)
    fx, fy = flip_x[:, None, None], flip_y[:, None, None]
    boxes = torch.stack([torch.where(fx, W - x2, x1), torch.where(fy, H - y2, y1),
                         torch.where(fx, W - x1, x2), torch.where(fy, H - y1, y2)], -1)
    return frames, boxes


def to_model_frames(pixels: Tensor) -> Tensor:
    """uint8 [B, T, H, W, 3] -> float32 [B, T, 3, H, W] in [0, 1]."""
    return pixels.permute(0, 1, 4, 2, 3).float().div_(255.0)


class Window(NamedTuple):
    """One batch of windows as the model consumes them."""

    frames: Tensor
    """float32 [B, t_ref, 3, H, W] in [0, 1]: the reference frames."""
    ref_boxes: Tensor
    """float32 [B, t_ref, N, 4] pixel (x1, y1, x2, y2): where the model pools object states from."""
    targets: Tensor
    """float32 [B, T, N, 4] normalised (cx, cy, w, h) of the T frames after the references."""


def split_window(pixels: Tensor, boxes: Tensor, t_ref: int) -> Window:
    """uint8 pixels [B, L, H, W, 3] and pixel boxes [B, L, N, 4] -> the model's input and the targets.

    Only the reference frames are converted to floats: the predicted frames' pixels are never looked at.
    """
    height, width = pixels.shape[2], pixels.shape[3]
    return Window(
        frames=to_model_frames(pixels[:, :t_ref]),  # [B, t_ref, 3, H, W]
        ref_boxes=boxes[:, :t_ref],  # [B, t_ref, N, 4]
        targets=normalise_boxes(boxes[:, t_ref:], height, width),  # [B, L - t_ref, N, 4]
    )
