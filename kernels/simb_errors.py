"""The one error type of simb's kernels layer, and the base of every layer's error (so the CLI catches one thing)."""

from __future__ import annotations


class SimbError(ValueError):
    """Bad input or an unusable file or directory.

    Messages are one line and start with the field and the bad value (``videos=0: must be an integer >= 1``), then
    say what is allowed. Library code names fields, never command-line flags: the CLI rewrites a leading ``field=``
    into the flag that sets it. Each layer above raises its own subclass (envs: ``EnvError``,
    agents_free_training: ``StudyError``).
    """
