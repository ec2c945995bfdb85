"""Warp kernels that simulate and render batches of SimB, SimB-Border and SimB-Split billiard scenes."""

from .config import (
    ENV_BAR,
    ENV_BORDER,
    ENV_FREE,
    PRESETS,
    SPLIT_STREAMS,
    ConfigError,
    SceneConfig,
    preset,
    split_stream,
)
from .simulator import OUTPUTS, BilliardSim, FrameBuffers, init_warp

__all__ = [
    "SceneConfig",
    "ConfigError",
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
