"""Batched TorchRL environments over the Warp billiard simulator, the datasets (envs.datasets) and the training-window
data sources, and the file locks and atomic writes every layer above the kernels uses."""

import importlib

_LAZY = {
    **dict.fromkeys(("ACTION_KEY", "DEFAULT_MAX_IMPULSE", "ENV_FRAME_KEYS", "BilliardsEnv", "PassivePolicy",
                     "make_parallel_env", "resolve_scene_config"), "billiards_env"),
    "EnvError": "env_errors",
    **dict.fromkeys(("WINDOW_FRAME_KEYS", "WINDOW_KEYS", "DatasetWindows", "EnvWindows", "add_rollout",
                     "make_window_buffer", "sample_windows"), "datasets.window_sources"),
}
"""Loaded from their modules on first use: torch, torchrl and warp take seconds to import, and `envs.dir_lock`,
`envs.atomic_files` and `envs.datasets.options` (which the `simb` parser reads) must not pay for them."""


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = list(_LAZY)
