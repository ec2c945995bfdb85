"""Every command that reads a dataset against every kind of damaged dataset: exit 2, one line, no traceback, and not a
byte of the dataset changed (a reader that mapped a short file shared would extend it with zeros)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest

from agents_free_training.cli import main
from envs.datasets.write import generate_dataset
from kernels.scene_config import preset

FRAMES = 28
"""Frames per video of the test datasets (tiny's t_ref + eval_t_pred is 28)."""


def tiny_args(train: Path, test: Path) -> list[str]:
    return ["--protocol", "tiny", "--train-data", str(train), "--test-data", str(test), "--frames", str(FRAMES),
            "--threads", "1", "--steps", "2", "--quiet"]


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """A small train and test dataset and a run trained on them (with results.json)."""
    base = tmp_path_factory.mktemp("damage")
    kw = dict(scene_config=preset("simb"), preset_name="simb", frames=FRAMES, seed=0, progress=False)
    train = generate_dataset(base / "train", split="train", videos=2, **kw)
    test = generate_dataset(base / "test", split="test", videos=2, **kw)
    run = base / "run"
    assert main(["train", *tiny_args(train, test), "--run-dir", str(run), "--eval"]) == 0
    return dict(train=train, test=test, run=run, base=base)


def fingerprint(root: Path) -> dict[str, tuple[int, str]]:
    """(size, sha256) of every file under root, or of root itself when it is a file."""
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file() and p.name != ".simb.lock")
    return {str(p): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest()) for p in files}


def damage(kind: str, good: Path, where: Path) -> Path:
    """A damaged copy of the dataset `good` at `where`."""
    if kind == "foreign":  # a file where a dataset belongs
        where.write_text("not a dataset\n")
        return where
    shutil.copytree(good, where)
    if kind == "truncated":  # cut, as a full disk or an interrupted copy leaves it
        os.truncate(where / "pixels.memmap", (where / "pixels.memmap").stat().st_size // 2)
        os.truncate(where / "boxes.memmap", 0)
    elif kind == "extended":  # longer than its metadata says
        with open(where / "boxes.memmap", "ab") as f:
            f.write(b"\0" * 100)
    elif kind == "corrupt":  # metadata cut mid-file
        meta = (where / "meta.json").read_text()
        (where / "meta.json").write_text(meta[: len(meta) // 2])
    elif kind == "foreign-dir":  # another program's tensordict directory: no simb entry
        meta = json.loads((where / "meta.json").read_text())
        meta.pop("simb")
        (where / "meta.json").write_text(json.dumps(meta))
    return where


KINDS = ("truncated", "extended", "corrupt", "foreign", "foreign-dir")
COMMANDS = ("train", "eval", "show", "verify")


def command_line(command: str, data: Path, sets: dict, tmp_path: Path) -> list[str]:
    if command == "train":
        return ["train", *tiny_args(data, sets["test"]), "--run-dir", str(tmp_path / "new-run")]
    if command == "eval":
        return ["eval", str(sets["run"]), "--test-data", str(data), "--quiet"]
    if command == "show":
        return ["show", str(data), "--out", str(tmp_path / "sheet.png")]
    return ["verify", str(data)]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", COMMANDS)
def test_a_damaged_dataset_is_refused_in_one_line_and_left_as_it_is(command, kind, sets, tmp_path, capsys):
    data = damage(kind, sets["train" if command == "train" else "test"], tmp_path / "data")
    before = fingerprint(data)
    results = (sets["run"] / "results.json").read_bytes()
    code = main(command_line(command, data, sets, tmp_path))
    err = capsys.readouterr().err
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"simb {command}: error: ") and "Traceback" not in err, err
    assert fingerprint(data) == before  # sizes and bytes
    assert (sets["run"] / "results.json").read_bytes() == results
    assert not (tmp_path / "new-run").exists() and not (tmp_path / "sheet.png").exists()
    if kind in ("truncated", "extended"):
        # The message names each file of the wrong size, with its size and the recorded one.
        if kind == "truncated":
            half = (data / "pixels.memmap").stat().st_size
            assert f"pixels.memmap is truncated ({half} of {2 * half} bytes)" in err, err
            assert "boxes.memmap is truncated (0 of " in err, err
        else:
            assert "boxes.memmap is too long (" in err and "--force" in err, err


def test_dataset_windows_map_the_files_read_only(sets):
    from envs.datasets.window_sources import DatasetWindows

    before = fingerprint(sets["test"])
    windows = DatasetWindows(sets["test"], t_ref=2, t_pred=2)
    windows.data["pixels"][0, 0] = 7  # a stray in-place write stays in this process
    windows.data["boxes"][0, 0] = -1.0
    assert fingerprint(sets["test"]) == before


@pytest.mark.parametrize("tail", ['{"step": 3, "lo', "5", '{"step": 3, "nonfinite_grad_steps": "x"}'])
def test_eval_refuses_a_damaged_metrics_log_before_evaluating(tail, sets, tmp_path, capsys, monkeypatch):
    import agents_free_training.evaluate as evaluate

    run = tmp_path / "run"
    shutil.copytree(sets["run"], run)
    bad_line = len((run / "metrics.jsonl").read_text().splitlines()) + 1
    with open(run / "metrics.jsonl", "a") as f:
        f.write(tail + "\n")
    before = fingerprint(run)
    monkeypatch.setattr(evaluate, "evaluate_model", lambda *a, **kw: pytest.fail("evaluated a run with a bad log"))
    assert main(["eval", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "metrics.jsonl" in err[0] and f"line {bad_line} is not a metrics record" in err[0], err
    assert fingerprint(run) == before


def test_a_dataset_of_other_scene_parameters_is_refused_naming_each(sets, tmp_path, capsys):
    """Only the preset name, image size and ball count used to be checked: a --radius 3 dataset trained a simb run."""
    other = generate_dataset(tmp_path / "r3", preset("simb", radius=3.0, speeds=(2.0, 4.0)), "simb", "train", 2,
                             FRAMES, 0, progress=False)
    assert main(["train", *tiny_args(other, sets["test"]), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--train-data" in err and "does not fit the run" in err, err
    assert "radius: dataset has 3.0, expected 2.0" in err and "speeds: dataset has [2.0, 4.0]" in err, err
    assert not (tmp_path / "run").exists()
