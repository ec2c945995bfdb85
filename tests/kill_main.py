"""Test helper: run `simb ARGS` in this process and SIGKILL it at the N-th call of one function, a chosen worst moment.

    python tests/kill_main.py os.replace 3 train --run-dir R ...   # dies at the third os.replace, as a kill would
"""

from __future__ import annotations

import importlib
import os
import signal
import sys


def kill_at_call(target: str, n: int) -> None:
    """Make the n-th call of target ("module.function", looked up on the module at each call) SIGKILL this process
    before it does anything."""
    module_name, name = target.rsplit(".", 1)
    module = importlib.import_module(module_name)
    real, calls = getattr(module, name), [0]

    def dies(*args, **kwargs):
        calls[0] += 1
        if calls[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)

    setattr(module, name, dies)


if __name__ == "__main__":
    kill_at_call(sys.argv[1], int(sys.argv[2]))
    from agents_free_training.cli import main

    sys.exit(main(sys.argv[3:]))
