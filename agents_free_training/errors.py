"""The error type of the study layer (configs, trainer, evaluator, probe, study, demo)."""

from __future__ import annotations

from kernels.simb_errors import SimbError


class StudyError(SimbError):
    """A config value out of range, a run directory or dataset that does not fit, or a run that cannot go on.

    One line naming the field (or file), the bad value and what is allowed or what was kept. `exit_status` is what
    the CLI exits with: 2 for bad input, 3 for a run that stopped itself (non-finite loss or gradients).
    """

    def __init__(self, message: str, exit_status: int = 2) -> None:
        super().__init__(message)
        self.exit_status = exit_status
