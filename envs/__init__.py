"""Batched TorchRL environments over the Warp billiard simulator, and the training-window data sources."""

from .billiards_env import (
    ACTION_KEY,
    DEFAULT_MAX_IMPULSE,
    ENV_FRAME_KEYS,
    BilliardsEnv,
    PassivePolicy,
    make_parallel_env,
    resolve_scene_config,
)
from .env_errors import EnvError
from .window_sources import (
    WINDOW_FRAME_KEYS,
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
    "make_parallel_env",
    "resolve_scene_config",
    "EnvError",
    "ACTION_KEY",
    "DEFAULT_MAX_IMPULSE",
    "ENV_FRAME_KEYS",
    "DatasetWindows",
    "EnvWindows",
    "make_window_buffer",
    "add_rollout",
    "sample_windows",
    "WINDOW_KEYS",
    "WINDOW_FRAME_KEYS",
]
