"""The error type of the envs layer."""

from __future__ import annotations

from kernels.errors import SimbError


class EnvError(SimbError):
    """Bad input to an env or a window source (actions, reset masks, seeds, keys, window sizes); one line that names
    the field, the bad value and what is allowed."""
