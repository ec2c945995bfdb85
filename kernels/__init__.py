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

_SIMULATOR_NAMES = ("BilliardSim", "FrameBuffers", "init_warp", "OUTPUTS")
"""Loaded from .simulator on first use: importing warp and torch takes seconds, and `kernels.scene_config` (which
the `simb` parser reads) must not pay for them."""


def __getattr__(name: str):
    if name in _SIMULATOR_NAMES:
        from . import simulator  # on first use: warp and torch take seconds to import

        return getattr(simulator, name)
    raise AttributeError(f"module 'kernels' has no attribute {name!r}")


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
