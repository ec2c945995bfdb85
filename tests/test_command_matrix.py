"""Every long command that writes (train, eval, study, generate, export) against the hostile cases of the outside
world: a SIGKILL of its main process at the worst moment (a file written to its temporary, not yet renamed in place)
and then the same command again, a full disk, and a second process on the same output. Each writer is one row of
WRITERS, so the next command added is one row: the cases run for it with no new test.

Kinds of process other than the main one (a data-loader worker, a rank of --nproc) are tests/test_killed_processes.py;
damaged input datasets, tests/test_cli_damaged_datasets.py."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from agents_free_training.cli import main
from envs.datasets import verify
from envs.datasets.write import generate_dataset
from envs.dir_lock import LOCK_FILE, DirLock
from full_disk import fill, tmpfs
from kernels.scene_config import preset

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 28
"""Frames per video of the test datasets (tiny's t_ref + eval_t_pred is 28)."""
CELL = "simb-visual-zeros-p1-bias"
"""The study cell the study row trains."""


@dataclass(frozen=True)
class Writer:
    """One command that writes an output, and how each case checks it."""

    name: str
    argv: Callable[[dict, Path], list[str]]
    """The command line writing into `out`, given the module's datasets and run (ctx)."""
    finished: Callable[[dict, Path], None]
    """Asserts that `out` holds the command's whole, finished output."""
    kill_at: int
    """SIGKILL the main process at its kill_at-th os.replace (the rename that puts a written file in place): a late
    one, with most of the work done and its last file not in place."""
    prepare: Callable[[dict, Path], None] = lambda ctx, out: None
    """Lays down what the command works on in `out` (eval: a trained run)."""
    locked: Callable[[dict, Path], Path] = lambda ctx, out: out
    """The directory whose lock a process writing `out` holds."""
    room: int = 24 << 10
    """Bytes left free in the full-disk case: room for a run's config and log lines, not for a checkpoint, a chunk
    or the frames (eval writes only results.json: none)."""
    second_process: str = "refused"
    """What a second process on `out` does: "refused" (one line naming the holder, nothing written), or
    "left to it" (a study skips a run another process is training, and says so)."""


def tiny_args(ctx: dict) -> list[str]:
    return ["--protocol", "tiny", "--train-data", str(ctx["train"]), "--test-data", str(ctx["test"]),
            "--frames", str(FRAMES), "--threads", "1", "--quiet"]


def steps_and_lines(run: Path) -> tuple[int, list[int]]:
    import torch

    step = torch.load(run / "checkpoint.pt", weights_only=False)["step"]
    return step, [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def train_finished(ctx: dict, out: Path) -> None:
    assert steps_and_lines(out) == (4, [1, 2, 3, 4])  # each log line once, up to the last step


def eval_finished(ctx: dict, out: Path) -> None:
    results = json.loads((out / "results.json").read_text())["eval"]
    assert results["step"] == 2 and results["windows"] > 0 and results["P1"] > 0, results


def copy_run(ctx: dict, out: Path) -> None:
    shutil.copytree(ctx["run"], out, ignore=shutil.ignore_patterns("results.json", LOCK_FILE))


def study_finished(ctx: dict, out: Path) -> None:
    rows = json.loads((out / "summary.json").read_text())
    assert [r["seeds"] for r in rows if r["cell"] == CELL] == [[0]], rows
    assert f"`{CELL}`" in (out / "report.md").read_text()


def study_job_dir(ctx: dict, out: Path) -> Path:
    from agents_free_training.cli.config_flags import overrides_from_args
    from agents_free_training.cli.parsers import build_parser
    from agents_free_training.study import study_jobs

    a = build_parser()[0].parse_args(WRITERS_BY_NAME["study"].argv(ctx, out))
    return study_jobs("E1", out, a.seeds, overrides_from_args(a), a.cells)[1][0].job_dir


def generate_finished(ctx: dict, out: Path) -> None:
    report = verify.verify_dataset(out)
    assert report.ok and report.complete, report


def export_finished(ctx: dict, out: Path) -> None:
    import hickle

    data = hickle.load(out / "train.hkl")
    assert data["X"].shape == (2, FRAMES, 64, 64, 3) and len(list((out / "train").glob("*.pkl"))) == 2


WRITERS = (
    Writer("train", lambda ctx, out: ["train", *tiny_args(ctx), "--run-dir", str(out), "--steps", "4",
                                      "--checkpoint-every", "2", "--log-every", "1", "--no-eval"],
           train_finished, kill_at=3),  # config.json, step 2's checkpoint, then step 4's: killed as it lands
    Writer("eval", lambda ctx, out: ["eval", str(out), "--quiet"], eval_finished, kill_at=1, prepare=copy_run,
           room=0),
    Writer("study", lambda ctx, out: ["study", "--experiment", "E1", "--cells", CELL, "--seeds", "0", "--out",
                                      str(out), *tiny_args(ctx), "--steps", "2"],
           study_finished, kill_at=4, locked=study_job_dir, second_process="left to it"),
    Writer("generate", lambda ctx, out: ["generate", "--videos", "4", "--frames", "8", "--chunk-size", "1",
                                         "--out", str(out), "--quiet"], generate_finished, kill_at=3),
    Writer("export", lambda ctx, out: ["export", "--format", "rpin", str(ctx["train"]), str(out)], export_finished,
           kill_at=1),
)
WRITERS_BY_NAME = {w.name: w for w in WRITERS}
NAMES = [w.name for w in WRITERS]


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    """A small train and test dataset and a run trained on them for 2 steps."""
    base = tmp_path_factory.mktemp("matrix")
    kw = dict(scene_config=preset("simb"), preset_name="simb", frames=FRAMES, seed=0, progress=False)
    ctx = {"train": generate_dataset(base / "train", split="train", videos=2, **kw),
           "test": generate_dataset(base / "test", split="test", videos=2, **kw)}
    assert main(["train", *tiny_args(ctx), "--run-dir", str(base / "run"), "--steps", "2", "--no-eval"]) == 0
    ctx["run"] = base / "run"
    return ctx


def fingerprint(root: Path) -> dict[str, tuple[int, str]]:
    """(size, sha256) of every file under root but its lock file."""
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != LOCK_FILE) if root.exists() else []
    return {str(p.relative_to(root)): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest()) for p in files}


def assert_unfinished(writer: Writer, ctx: dict, out: Path) -> None:
    """The output is not whole: missing, or failing the row's check (a case whose command finished anyway would
    test nothing)."""
    with pytest.raises((AssertionError, OSError, KeyError, ValueError)):
        writer.finished(ctx, out)


def no_traceback(command: str, err: str) -> None:
    """Every line the command printed on stderr is its own (`simb CMD: ...`), none a traceback's."""
    assert "Traceback" not in err and all(line.startswith(f"simb {command}: ") for line in err.strip().splitlines()), err


# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.slow  # two fresh processes per row (each imports torch): about 20 s a row on 2 cores
@pytest.mark.parametrize("name", NAMES)
def test_sigkill_of_the_main_process_then_the_same_command_finishes_the_output(name, ctx, tmp_path):
    writer = WRITERS_BY_NAME[name]
    out = tmp_path / "out"
    writer.prepare(ctx, out)
    argv = writer.argv(ctx, out)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    killed = subprocess.run([sys.executable, str(ROOT / "tests" / "kill_main.py"), "os.replace", str(writer.kill_at),
                             *argv], capture_output=True, text=True, env=env, timeout=300)
    assert killed.returncode == -signal.SIGKILL, (killed.returncode, killed.stderr[-2000:])  # it died where meant
    assert_unfinished(writer, ctx, out)  # the killed command's output is not finished
    rerun = subprocess.run([sys.executable, "-m", "agents_free_training.cli", *argv], capture_output=True, text=True,
                           env=env, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    no_traceback(name, rerun.stderr)
    writer.finished(ctx, out)


# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_a_full_disk_is_one_line_and_the_same_command_then_finishes(name, ctx, tmp_path, capsys, monkeypatch):
    """The output's filesystem full mid-write: one line naming the full disk (no traceback), no temporary left
    behind, nothing half-written taken as finished; once there is room, the same command finishes the output."""
    writer = WRITERS_BY_NAME[name]
    with tmpfs(tmp_path / "mnt", "64m") as mnt:
        out = mnt / "out"
        writer.prepare(ctx, out)
        filler = fill(mnt, writer.room)
        # generate checks the free space before it writes (its own test); here the space goes while it writes.
        monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 40, 0, 1 << 40))
        code = main(writer.argv(ctx, out))
        err = capsys.readouterr().err
        assert code != 0, err
        no_traceback(name, err)
        assert "No space left on device" in err, err
        assert not [p for p in mnt.rglob("*") if p.name.endswith((".tmp", ".partial"))], list(mnt.rglob("*"))
        assert_unfinished(writer, ctx, out)
        filler.unlink()
        monkeypatch.undo()
        assert main(writer.argv(ctx, out)) == 0, capsys.readouterr().err
        writer.finished(ctx, out)


# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_a_second_process_on_the_same_output_is_refused_or_left_to_it(name, ctx, tmp_path, capsys):
    """Another process holds the output's lock (a first run of the same command): the second refuses in one line
    naming that process and writes nothing, or (a study) leaves that run to it and says so."""
    writer = WRITERS_BY_NAME[name]
    out = tmp_path / "out"
    writer.prepare(ctx, out)
    locked = writer.locked(ctx, out)
    locked.mkdir(parents=True, exist_ok=True)
    before = fingerprint(out)
    with DirLock(locked, "the first process"):
        code = main(writer.argv(ctx, out))
        captured = capsys.readouterr()
    no_traceback(name, captured.err)
    if writer.second_process == "refused":
        lines = captured.err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (code, captured.err)
        assert "in use by another simb process (pid " in lines[0] and "the first process" in lines[0], lines
        assert fingerprint(out) == before
    else:
        assert code == 0 and "1 running elsewhere" in captured.out, (code, captured.out, captured.err)
        assert not (out / "runs").is_dir() or not any((out / "runs").iterdir())  # its run is left to the holder
