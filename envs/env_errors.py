"""The error type of the envs layer, and the one check helper its modules share."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from kernels.simb_errors import SimbError


class EnvError(SimbError):
    """Bad input to an env or a window source (actions, reset masks, seeds, keys, window sizes); one line that names
    the field, the bad value and what is allowed."""


def need(ok: bool, message: str) -> None:
    """Raise EnvError(message) unless `ok`; messages read ``field=value: what is allowed``."""
    if not ok:
        raise EnvError(message)


def is_int(value) -> bool:
    """A plain integer (bool is not one)."""
    return isinstance(value, int) and not isinstance(value, bool)


@contextmanager
def as_env_errors() -> Iterator[None]:
    """Re-raise the kernels layer's SimbError for an env argument (preset, split, scene config) as an EnvError."""
    try:
        yield
    except EnvError:
        raise
    except SimbError as err:
        raise EnvError(str(err)) from None
