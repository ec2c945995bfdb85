"""`simb`'s entry point: parse, hand the flags to the subcommand's function, and turn a user error into one line."""

from __future__ import annotations

import sys

from envs.atomic_files import is_disk_full
from kernels.simb_errors import SimbError

from .config_flags import flag_for_fields, message_for_cli
from .parsers import build_parser

LIBRARY_FIELD_FLAGS = {
    "generate": {"out_dir": "--out", "num_balls": "--balls", "chunk_size": "--chunk-size",
                 "border_range": "--border-min/--border-max", "bar_center_range": "--bar-min/--bar-max"},
    "show": {"root": "", "frames": "--sheet-frames", "video": "--video", "out": "--out"},
    "verify": {"root": ""},
    "train": {"run_dir": "--run-dir"},
    "eval": {"run_dir": ""},
    "export": {"root": "", "out": "", "chunk_videos": "--chunk-videos"},
    "predict": {"run_dir": "", "test_data": "--data", "eval_t_pred": "--steps", "eval_window_stride": "--window-stride"},
}
"""Library field names that are not a flag's dest, by command ("" for a positional argument: the name is dropped)."""



def disk_full_line(e: BaseException) -> str:
    """One line for a full disk, naming the file being written where the error knows it."""
    where = f" (writing {e.filename})" if isinstance(e, OSError) and e.filename else ""
    return f"No space left on device{where}; free some space, then rerun the same command"


def main(argv: list[str] | None = None) -> int:
    parser, subparsers = build_parser()
    try:
        a = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a flag argparse refused (one line already printed)
        return int(e.code or 0)
    try:
        from . import commands  # the library behind the commands: loaded only once one runs, so --help is instant

        return int(commands.COMMANDS[a.command](a, subparsers[a.command]) or 0)
    except SimbError as e:
        flags = {**flag_for_fields(subparsers[a.command]), **LIBRARY_FIELD_FLAGS.get(a.command, {})}
        message = message_for_cli(str(e), flags)
        print(f"simb {a.command}: error: {message}", file=sys.stderr)
        return getattr(e, "exit_status", 2)
    except (OSError, RuntimeError) as e:
        if not is_disk_full(e):
            raise
        print(f"simb {a.command}: error: {disk_full_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"simb {a.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: nothing left to say
        return 141
