"""Batched TorchRL environments over the Warp billiard simulator, and the training-window data sources."""

from .billiards_env import ACTION_KEY, BilliardsEnv, PassivePolicy, resolve_scene_config
from .window_sources import (
    FRAME_KEYS,
    WINDOW_KEYS,
    DatasetWindows,
    EnvWindows,
    add_rollout,
    make_window_buffer,
    sample_windows,
)

__all__ = [
    "BilliardsEnv",
    "PassivePolicy",
    "resolve_scene_config",
    "ACTION_KEY",
    "DatasetWindows",
    "EnvWindows",
    "make_window_buffer",
    "add_rollout",
    "sample_windows",
    "WINDOW_KEYS",
    "FRAME_KEYS",
]
