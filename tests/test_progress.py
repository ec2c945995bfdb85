"""Progress bars piped to a file: one line per update, a few lines a run, not tqdm's carriage-return updates piled up
on one long line; on a terminal tqdm's own bar."""

from __future__ import annotations

import io

from envs import progress
from envs.datasets import write
from envs.progress import progress_bar
from kernels import preset


def test_generating_with_stderr_in_a_file_writes_whole_lines(tmp_path, capsys):
    """What `simb generate ... 2>log` leaves in the log (capsys's stderr, like a file, is no TTY)."""
    write.generate_dataset(tmp_path / "d", preset("simb"), "simb", "train", videos=4, frames=3, seed=0, chunk_size=1)
    err = capsys.readouterr().err
    assert "\r" not in err and err.endswith("\n"), repr(err)
    lines = err.splitlines()
    assert lines[0].startswith("generate simb/train:   0%") and lines[-1].startswith("generate simb/train: 100%"), lines
    assert " 4/4 " in lines[-1] and all(len(line) <= progress.LINE_WIDTH for line in lines), lines


def test_off_a_terminal_a_line_comes_at_most_every_so_often_and_the_last_one_always(monkeypatch, capsys):
    bar = progress_bar(total=1000, desc="train", unit="step")
    for _ in range(1000):
        bar.update(1)
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "0/1000" in lines[0] and "1000/1000" in lines[1], lines  # well inside LINE_EVERY_S
    monkeypatch.setattr(progress, "LINE_EVERY_S", 0.0)
    bar = progress_bar(total=3, desc="eval", unit="window", miniters=1)  # (else tqdm may skip a line at 0 s apart)
    for _ in range(3):
        bar.set_postfix(loss="0.5", refresh=False)
        bar.update(1)
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert [line.split("|")[0] for line in lines] == ["eval:   0%", "eval:  33%", "eval:  67%", "eval: 100%"], lines


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_the_bar_updates_in_place(monkeypatch):
    monkeypatch.setattr("sys.stderr", term := Terminal())
    bar = progress_bar(total=2, desc="train", mininterval=0)
    bar.update(2)
    bar.close()
    assert term.getvalue().count("\r") >= 2 and term.getvalue().count("\n") == 1, repr(term.getvalue())
