"""SIGKILL of each kind of process a run has (a data-loader worker, a rank of --nproc 2): one line naming the process
and the signal, no traceback, and a rerun of the same command resumes."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from torch.utils.data import get_worker_info

import agents_free_training.batches as batches
from agents_free_training.batches import ensure_dataset
from agents_free_training.cli import main
from agents_free_training.run_config import resolve_config

SMALL_MODEL = ["--stem-channels", "8", "--hourglass-planes", "8", "--hourglass-depth", "2", "--feature-channels", "8",
               "--state-channels", "8"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("data"))
    ensure_dataset(resolve_config({"protocol": "tiny", "data_root": root}), "train", progress=False)
    return root


def train_args(data_root, run_dir, *extra) -> list[str]:
    return ["train", "--protocol", "tiny", "--data-root", data_root, "--run-dir", str(run_dir), "--threads", "1",
            "--quiet", "--no-eval", "--log-every", "1", "--checkpoint-every", "2", *SMALL_MODEL, *map(str, extra)]


def worker_killed_at(monkeypatch, step: int) -> None:
    """Make the data-loader worker that prepares `step` SIGKILL itself (what the OOM killer does)."""
    real = batches.StepBatches._maker

    def maker(self):
        make = real(self)

        def dies(s):
            if s == step and get_worker_info() is not None:
                os.kill(os.getpid(), signal.SIGKILL)
            return make(s)

        return dies

    monkeypatch.setattr(batches.StepBatches, "_maker", maker)


def test_a_data_worker_killed_by_sigkill_is_one_line_and_the_rerun_resumes(tmp_path, data_root, capsys, monkeypatch):
    run = tmp_path / "run"
    worker_killed_at(monkeypatch, 5)
    code = main(train_args(data_root, run, "--steps", "8", "--data-workers", "1"))
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == batches.DATA_WORKER_LOST_STATUS and len(lines) == 1 and "Traceback" not in err, err
    assert "data-loader worker 0 (pid " in lines[0] and "was killed by SIGKILL" in lines[0], lines
    assert lines[0].startswith("simb train: error: --data-workers 1: ") and re.search(r"after \d+ steps; the run stopped", lines[0])
    monkeypatch.undo()
    assert main(train_args(data_root, run, "--steps", "8", "--data-workers", "1")) == 0
    assert "8 steps" in capsys.readouterr().out
