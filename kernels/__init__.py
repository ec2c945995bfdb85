"""Warp kernels that simulate and render batches of SimB, SimB-Border and SimB-Split billiard scenes."""

from .simb_errors import SimbError
from .scene_config import (
    ENV_BAR,
    ENV_BORDER,
    ENV_FREE,
    PRESETS,
    SPLIT_STREAMS,
    SceneConfig,
    preset,
    split_stream,
)
from .simulator import OUTPUTS, BilliardSim, FrameBuffers, init_warp

__all__ = [
    "SceneConfig",
    "SimbError",
    "PRESETS",
    "preset",
    "split_stream",
    "SPLIT_STREAMS",
    "ENV_FREE",
    "ENV_BORDER",
    "ENV_BAR",
    "BilliardSim",
    "FrameBuffers",
    "init_warp",
    "OUTPUTS",
]
