"""A kill mid-run for the trainer's resume tests: the n-th call of one of its functions raises KeyboardInterrupt."""

from __future__ import annotations

import agents_free_training.trainer as train_mod


def interrupt_at_call(monkeypatch, n: int, name: str = "train_step"):
    """Make the trainer's n-th call of `name` (train_step, prediction_loss, ...) raise KeyboardInterrupt; returns the
    real function, for monkeypatch.setattr(train_mod, name, real) before the resume."""
    real, calls = getattr(train_mod, name), {"n": 0}

    def dies(*a, **kw):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(train_mod, name, dies)
    return real
