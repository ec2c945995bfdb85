"""Bad-input matrix for `simb generate`, `simb verify` and `simb show`: every flag's out-of-range, wrong-type and
missing values exit 2 with one error line on stderr and write nothing. Add a row here with every new flag.

Messages are matched on the part after the field or flag ("0: must be an integer >= 1"), so they hold whether the
CLI names the flag (`--videos 0: ...`) or the library's field (`videos=0: ...`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from envs.datasets import write
from kernels import preset

def show_frames_flag() -> str:
    """The show flag that sets the contact sheet's frame count (--frames, or --sheet-frames in the newer CLI)."""
    import argparse

    from agents_free_training.cli import build_parser

    built = build_parser()
    parser = next(x for x in (built if isinstance(built, tuple) else (built,)) if isinstance(x, argparse.ArgumentParser))
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["show"]
    return next(o for a in sub._actions for o in a.option_strings if "frames" in o)


ARGPARSE = "argparse"  # argparse's own refusal: usage, then one "error:" line; exit 2 as well


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "d"
    return write.generate_dataset(root, preset("simb"), "simb", "train", 3, 4, 0, chunk_size=2, progress=False)


def run_cli(capsys, argv: list[str]) -> tuple[int, str]:
    from agents_free_training.cli import main

    try:
        code = main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    cap = capsys.readouterr()
    return code, cap.err


def check(code: int, err: str, command: str, needle: str) -> None:
    assert code == 2, (code, err)
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    errors = [ln for ln in lines if ln.startswith((f"simb {command}: error: ", "simb: error: "))]
    assert len(errors) == 1, lines
    if needle is not ARGPARSE:
        assert len(lines) == 1, lines  # our own refusals are exactly one line
    else:
        needle = ""
    assert needle in errors[0], (needle, errors[0])


GENERATE_BAD = [
    # (extra arguments, what the error line must say)
    (["--preset", "nope"], "'nope'"),  # "unknown; choose one of ..." or argparse's "invalid choice"
    (["--preset"], "expected one argument"),
    (["--height", "0"], "0: must be an integer >= 4"),
    (["--height", "3"], "3: must be an integer >= 4"),
    (["--height", "x"], "invalid int value: 'x'"),
    (["--height", "64.5"], "invalid int value: '64.5'"),
    (["--height"], "expected one argument"),
    (["--height", "100000", "--width", "100000"], "not enough free space"),
    (["--width", "-1"], "-1: must be an integer >= 4"),
    (["--width", "x"], "invalid int value: 'x'"),
    (["--width"], "expected one argument"),
    (["--balls", "0"], "0: must be an integer in 1..64"),
    (["--balls", "65"], "65: must be an integer in 1..64"),
    (["--balls", "two"], "invalid int value: 'two'"),
    (["--balls"], "expected one argument"),
    (["--balls", "60", "--radius", "5"], "cannot fit"),
    (["--balls", "20", "--radius", "6"], "could not place 20 balls"),
    (["--radius", "0"], "0.0: must be a positive finite number"),
    (["--radius", "-2"], "-2.0: must be a positive finite number"),
    (["--radius", "nan"], "nan: must be a positive finite number"),
    (["--radius", "inf"], "inf: must be a positive finite number"),
    (["--radius", "40"], "40.0: too large for the table"),
    (["--radius", "big"], "invalid float value: 'big'"),
    (["--radius"], "expected one argument"),
    (["--preset", "simb-border", "--border-min", "-1"], "need 0 <= min <= max"),
    (["--preset", "simb-border", "--border-min", "9", "--border-max", "3"], "need 0 <= min <= max"),
    (["--preset", "simb-border", "--border-max", "50"], "too large for the table"),
    (["--border-min", "x"], "invalid int value: 'x'"),
    (["--border-max"], "expected one argument"),
    (["--preset", "simb-split", "--bar-min", "1", "--bar-max", "100"], "bar outside the table"),
    (["--preset", "simb-split", "--bar-min", "120", "--bar-max", "70"], "need min <= max"),
    (["--bar-min", "30"], "needs both"),
    (["--bar-max", "x"], "invalid int value: 'x'"),
    (["--bar-min"], "expected one argument"),
    (["--split", "dev"], "'dev'"),
    (["--split"], "expected one argument"),
    (["--videos", "0"], "0: must be an integer >= 1"),
    (["--videos", "-5"], "-5: must be an integer >= 1"),
    (["--videos", "1000000000"], "not enough free space"),
    (["--videos", "1.5"], "invalid int value: '1.5'"),
    (["--videos"], "expected one argument"),
    (["--frames", "0"], "0: must be an integer >= 1"),
    (["--frames", "ten"], "invalid int value: 'ten'"),
    (["--frames"], "expected one argument"),
    (["--seed", "-1"], "-1: must be an integer in [0, 2**32)"),
    (["--seed", "4294967296"], "4294967296: must be an integer in [0, 2**32)"),
    (["--seed", "0x1"], "invalid int value: '0x1'"),
    (["--seed"], "expected one argument"),
    (["--workers", "0"], "0: must be an integer >= 1"),
    (["--workers", "-2"], "-2: must be an integer >= 1"),
    (["--workers", "many"], "invalid int value: 'many'"),
    (["--workers"], "expected one argument"),
    (["--chunk-size", "0"], "0: must be an integer >= 1"),
    (["--chunk-size", "-3"], "-3: must be an integer >= 1"),
    (["--chunk-size", "x"], "invalid int value: 'x'"),
    (["--chunk-size"], "expected one argument"),
    (["--force=yes"], "ignored explicit argument 'yes'"),
    (["--quiet=no"], "ignored explicit argument 'no'"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
]


@pytest.mark.parametrize("extra,needle", GENERATE_BAD, ids=[" ".join(a) for a, _ in GENERATE_BAD])
def test_generate_bad_input(tmp_path, capsys, extra, needle):
    out = tmp_path / "out"
    code, err = run_cli(capsys, ["generate", "--videos", "2", "--frames", "2", "--out", str(out), *extra])
    check(code, err, "generate", ARGPARSE if needle.startswith(("expected one", "invalid", "ignored", "unrecog")) else needle)
    assert needle in err
    assert not out.exists()


@pytest.mark.parametrize("where,needle", [
    ("missing", "the following arguments are required: --out"),
    ("no value", "expected one argument"),
    ("/proc/simb-bad", "virtual file system"),
    ("/sys/simb-bad", "virtual file system"),
    ("a file", "exists and is not a directory"),
    ("under a file", "is a file, not a directory"),
    ("a user's directory", "not empty and not a simb dataset (holds notes.txt)"),
    ("empty string", "not empty and not a simb dataset"),
])
def test_generate_bad_out(tmp_path, capsys, monkeypatch, where, needle):
    (tmp_path / "file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    (tmp_path / "cwd").mkdir()
    (tmp_path / "cwd" / "project.txt").write_text("x")
    monkeypatch.chdir(tmp_path / "cwd")  # --out "" means the current directory: refused, since it holds files
    out = {"missing": [], "no value": ["--out"], "a file": ["--out", str(tmp_path / "file")],
           "under a file": ["--out", str(tmp_path / "file" / "d")], "a user's directory": ["--out", str(tmp_path / "mine")],
           "empty string": ["--out", ""]}.get(where, ["--out", where])
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code, err = run_cli(capsys, ["generate", "--videos", "2", "--frames", "2", *out])
    check(code, err, "generate", ARGPARSE if where in ("missing", "no value") else needle)
    assert needle in err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("args,needle", [
    ([], "the following arguments are required: dir"),
    (["{missing}"], "not a simb dataset (no such directory)"),
    (["{file}"], "not a simb dataset"),
    (["{empty}"], "not a simb dataset (no simb entry in its meta.json)"),
    (["{dataset}", "extra"], "unrecognized arguments: extra"),
    (["{dataset}", "--fast"], "unrecognized arguments: --fast"),
])
def test_verify_bad_input(tmp_path, capsys, dataset, args, needle):
    (tmp_path / "file").write_text("x")
    (tmp_path / "empty").mkdir()
    paths = dict(missing=tmp_path / "missing", file=tmp_path / "file", empty=tmp_path / "empty", dataset=dataset)
    code, err = run_cli(capsys, ["verify", *[a.format(**paths) for a in args]])
    check(code, err, "verify", ARGPARSE if not args or "unrecognized" in needle else needle)
    assert needle in err


SHOW_BAD = [
    ([], "the following arguments are required: dir"),
    (["{dataset}"], "the following arguments are required: --out"),
    (["{dataset}", "--out"], "expected one argument"),
    (["{dataset}", "--out", "{tmp}/s.jpg"], "must end in .png (contact sheet) or .gif (animation)"),
    (["{dataset}", "--out", "/proc/simb-bad.png"], "cannot write it"),
    (["{dataset}", "--out", "{tmp}/file/s.png"], "cannot write it"),
    (["{dataset}", "--out", "{tmp}/s.png", "--video", "-1"], "-1: the dataset holds videos 0..2"),
    (["{dataset}", "--out", "{tmp}/s.png", "--video", "3"], "3: the dataset holds videos 0..2"),
    (["{dataset}", "--out", "{tmp}/s.png", "--video", "one"], "invalid int value: 'one'"),
    (["{dataset}", "--out", "{tmp}/s.png", "--video"], "expected one argument"),
    (["{dataset}", "--out", "{tmp}/s.png", "{frames}", "0"], "0: must be an integer >= 1"),
    (["{dataset}", "--out", "{tmp}/s.png", "{frames}", "-4"], "-4: must be an integer >= 1"),
    (["{dataset}", "--out", "{tmp}/s.png", "{frames}", "2.5"], "invalid int value: '2.5'"),
    (["{dataset}", "--out", "{tmp}/s.png", "{frames}"], "expected one argument"),
    (["{tmp}/missing", "--out", "{tmp}/s.png"], "not a simb dataset (no such directory)"),
    (["{tmp}", "--out", "{tmp}/s.png"], "not a simb dataset"),
]


@pytest.mark.parametrize("args,needle", SHOW_BAD, ids=[" ".join(a) for a, _ in SHOW_BAD])
def test_show_bad_input(tmp_path, capsys, dataset, args, needle):
    (tmp_path / "file").write_text("x")
    code, err = run_cli(capsys, ["show", *[a.format(dataset=dataset, tmp=tmp_path, frames=show_frames_flag()) for a in args]])
    argparse_error = needle.startswith(("the following", "expected one", "invalid"))
    check(code, err, "show", ARGPARSE if argparse_error else needle)
    assert needle in err
    assert not (tmp_path / "s.png").exists() and not list(tmp_path.glob("*.tmp"))


def test_exit_status_and_one_line_as_subprocesses(tmp_path, dataset):
    """The same refusals from a real `simb` process: exit 2, one line, no traceback, nothing written."""
    for argv, needle in [
        (["generate", "--videos", "1000000000", "--out", str(tmp_path / "huge")], "not enough free space"),
        (["show", str(dataset), "--out", str(tmp_path / "s.png"), show_frames_flag(), "0"], "0: must be an integer >= 1"),
    ]:
        r = subprocess.run([sys.executable, "-m", "agents_free_training.cli", *argv], capture_output=True, text=True,
                           timeout=120)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], (r.returncode, r.stderr)
    assert not (tmp_path / "huge").exists() and not (tmp_path / "s.png").exists()
