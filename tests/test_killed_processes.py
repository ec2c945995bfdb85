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
from agents_free_training.cli import main
from test_distributed import data_root, fork_ranks  # noqa: F401 (data_root: the module's dataset fixture)
from test_distributed import train_args as dist_train_args


def train_args(data_root, run_dir, *extra) -> list[str]:
    return dist_train_args(data_root, run_dir, "--checkpoint-every", "2", *extra)


def worker_killed_at(monkeypatch, step: int, rank: int | None = None) -> None:
    """Make the data-loader worker that prepares `step` (of `rank`, under several processes) SIGKILL itself, as the
    OOM killer would."""
    real = batches.StepBatches._maker

    def maker(self):
        make = real(self)
        mine = rank is None or (self.shard is not None and self.shard[0] == rank)

        def dies(s):
            if mine and s == step and get_worker_info() is not None:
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


@pytest.mark.parametrize("rank", [0, 1])
def test_a_data_worker_killed_on_one_of_two_ranks_is_one_line_naming_it(rank, tmp_path, data_root, capfd,
                                                                        monkeypatch):
    from agents_free_training import distributed

    worker_killed_at(monkeypatch, 3, rank)
    monkeypatch.setenv(distributed.LAUNCHER_PID_ENV, str(os.getpid()))  # the ranks' launcher: this process
    codes = fork_ranks(train_args(data_root, tmp_path / "run", "--steps", "6", "--data-workers", "1"), timeout=120)
    err = capfd.readouterr().err
    lines = err.strip().splitlines()
    assert sorted(codes) == sorted([batches.DATA_WORKER_LOST_STATUS, distributed.PEER_LOST_STATUS]), (codes, err)
    assert codes[rank] == batches.DATA_WORKER_LOST_STATUS
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"data-loader worker 0 of rank {rank} (pid " in lines[0] and "was killed by SIGKILL" in lines[0], lines


def rank_pid(launcher: int, rank: int, timeout_s: float = 120) -> int:
    """The pid of `rank` among the processes `simb train --nproc` (pid `launcher`) started."""
    want = {f"RANK={rank}".encode(), f"SIMB_TORCHRUN_PID={launcher}".encode()}
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit():
                try:
                    if want <= set((proc / "environ").read_bytes().split(b"\0")):
                        return int(proc.name)
                except OSError:
                    continue
        time.sleep(0.05)
    raise AssertionError(f"rank {rank} of launcher {launcher} never started")


@pytest.mark.slow  # about 25 s: the real launcher and two ranks, each importing torch
def test_sigkill_of_rank_1_names_rank_1_and_the_signal(tmp_path, data_root):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "agents_free_training.cli", *train_args(data_root, run, "--steps", "400"),
           "--nproc", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        victim = rank_pid(p.pid, 1)
        deadline = time.time() + 120
        while time.time() < deadline and not (run / "metrics.jsonl").exists() and p.poll() is None:
            time.sleep(0.05)  # both ranks are training
        os.kill(victim, signal.SIGKILL)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    lines = err.strip().splitlines()
    assert p.returncode == 128 + signal.SIGKILL and len(lines) == 1 and "Traceback" not in err, (p.returncode, err)
    assert lines[0].startswith("simb train: error: rank 1 of 2 was killed by SIGKILL"), lines


def test_a_bad_collective_timeout_under_nproc_is_one_line(tmp_path, data_root, capfd, monkeypatch):
    monkeypatch.setenv("SIMB_DIST_TIMEOUT_S", "abc")
    assert main(train_args(data_root, tmp_path / "run", "--steps", "2", "--nproc", "2")) == 2
    err = capfd.readouterr().err
    assert err == "simb train: error: SIMB_DIST_TIMEOUT_S='abc': must be a number of seconds > 0\n", err
    assert not (tmp_path / "run").exists()


class Failure:
    def __init__(self, exitcode: int) -> None:
        self.exitcode = exitcode


@pytest.mark.parametrize("codes, blamed, status", [
    ({0: -signal.SIGTERM, 1: -signal.SIGKILL}, "rank 1 of 2 was killed by SIGKILL", 137),  # the launcher stopped 0
    ({0: 5, 1: -signal.SIGKILL}, "rank 1 of 2 was killed by SIGKILL", 137),  # 0 lost its peer
    ({0: 5, 1: -signal.SIGSEGV}, "rank 1 of 2 was killed by SIGSEGV", 128 + signal.SIGSEGV),
    ({0: -signal.SIGTERM, 1: 1}, "rank 1 of 2 exited with status 1 (its output is above)", 1),
    ({0: 5, 1: 4}, None, 4),  # rank 1 printed its own line (its data worker died)
    ({0: 2, 1: -signal.SIGTERM}, None, 2),
])
def test_the_launcher_blames_the_rank_that_died(codes, blamed, status):
    from agents_free_training.distributed import failure_report

    line, code = failure_report({r: Failure(c) for r, c in codes.items()}, 2)
    assert code == status and (line is None if blamed is None else line.startswith(blamed)), line
