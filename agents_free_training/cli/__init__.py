"""The `simb` command line: the parser, one function per subcommand (parsers), the entry point (entry), the
commands' bodies (commands, imported once a command runs) and the flags made from the config dataclasses
(config_flags). `simb = "agents_free_training.cli:main"`; `python -m agents_free_training.cli` runs it too."""

from .entry import main
from .parsers import build_parser

__all__ = ["main", "build_parser"]
