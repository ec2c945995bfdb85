"""Progress bars that read well both on a terminal and in a log file: tqdm's bar on a TTY, one line per update
(at most one every LINE_EVERY_S seconds, and the last) when stderr goes to a file or a pipe."""

from __future__ import annotations

import sys
from functools import cache

LINE_EVERY_S = 30.0
"""Off a terminal, the least time between two progress lines: a 15-minute run logs ~30 lines, not thousands."""

LINE_WIDTH = 100
"""Off a terminal, the width of a progress line (there is no screen to measure)."""


CURSOR_UP = "\x1b[A"
"""The escape tqdm moves a nested bar's line with (a study's bar above its run's): meaningless in a file."""


class LineStream:
    """A text stream that turns tqdm's in-place updates ("\\r" + bar + padding) into one line each. tqdm rewrites its
    line with a carriage return and pads it with spaces, which a file keeps: piped to a file, every update of a run
    would pile up on one long line."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> int:
        line = text.replace("\r", "").replace(CURSOR_UP, "").rstrip()
        if line:  # tqdm's bare "\r" or "\n" (clearing, closing) carries no new state: no empty line
            self.stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def _is_tty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


@cache
def _line_bar():
    """tqdm, less the repeat of its last line: on close tqdm redraws the final state, which a terminal draws over
    and a file would keep twice."""
    from tqdm import tqdm  # imported here: commands that show no bar (and --help) do not load it

    class LineBar(tqdm):
        def close(self) -> None:
            if not self.disable and self.last_print_n == self.n:  # the final state is printed already
                self.leave = False  # (tqdm then clears the line: nothing reaches the LineStream)
            super().close()

    return LineBar


def progress_bar(*args, disable: bool = False, **kwargs):
    """tqdm(*args, **kwargs) on stderr, in line form (LineStream, ASCII, LINE_EVERY_S apart) when stderr is no TTY."""
    from tqdm import tqdm  # imported here: commands that show no bar (and --help) do not load it

    stream = sys.stderr
    if disable or _is_tty(stream):
        return tqdm(*args, disable=disable, file=stream, **kwargs)
    kwargs.pop("dynamic_ncols", None)  # no screen to follow
    return _line_bar()(*args, file=LineStream(stream), ascii=True, ncols=LINE_WIDTH, mininterval=LINE_EVERY_S,
                maxinterval=LINE_EVERY_S, **kwargs)  # tqdm's monitor would refresh every maxinterval (10 s) too
