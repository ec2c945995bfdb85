"""The `simb` command line: one entry point, one subcommand per job (generate, verify, show, train, eval, probe, study, ...)."""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from kernels.config import PRESETS, ConfigError, SPLIT_STREAMS, preset


class CliError(Exception):
    """Bad input from the command line: printed as one line, exit status 2."""


def add_scene_arguments(p: argparse.ArgumentParser, default_preset: str = "simb") -> None:
    g = p.add_argument_group("scene")
    g.add_argument("--preset", default=default_preset, help=f"scene family: {', '.join(PRESETS)} (default {default_preset})")
    g.add_argument("--height", type=int, help="canvas height (overrides the preset)")
    g.add_argument("--width", type=int, help="canvas width (overrides the preset)")
    g.add_argument("--balls", type=int, help="balls per scene (overrides the preset)")
    g.add_argument("--radius", type=float, help="ball radius in px (overrides the preset)")
    g.add_argument("--border-min", type=int, help="smallest border width (with --border-max)")
    g.add_argument("--border-max", type=int, help="largest border width (with --border-min)")
    g.add_argument("--bar-min", type=int, help="smallest bar centre column (with --bar-max); 63 for the published SimB-Split")
    g.add_argument("--bar-max", type=int, help="largest bar centre column (with --bar-min)")


def scene_config_from_args(a: argparse.Namespace):
    over = dict(height=a.height, width=a.width, num_balls=a.balls, radius=a.radius)
    if a.preset not in PRESETS:
        raise ConfigError(f"--preset {a.preset!r}: unknown; choose one of {', '.join(PRESETS)}")
    base = PRESETS[a.preset]
    if a.border_min is not None or a.border_max is not None:
        lo = a.border_min if a.border_min is not None else base.border_range[0]
        hi = a.border_max if a.border_max is not None else base.border_range[1]
        over["border_range"] = (lo, hi)
    if a.bar_min is not None or a.bar_max is not None:
        if base.bar_center_range is None and (a.bar_min is None or a.bar_max is None):
            raise ConfigError("--bar-min/--bar-max: a preset without a bar needs both")
        lo = a.bar_min if a.bar_min is not None else base.bar_center_range[0]
        hi = a.bar_max if a.bar_max is not None else base.bar_center_range[1]
        over["bar_center_range"] = (lo, hi)
    return preset(a.preset, **over)


# --------------------------------------------------------------------------------------------------
def cmd_generate(a: argparse.Namespace) -> int:
    from kernels.generate import generate_dataset

    cfg = scene_config_from_args(a)
    root = generate_dataset(
        a.out, cfg, a.preset, a.split, a.videos, a.frames, a.seed, workers=a.workers, force=a.force,
        chunk_size=a.chunk_size, progress=not a.quiet,
    )
    if not a.quiet:
        print(f"wrote {root}")
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    from kernels.generate import verify_dataset

    rep = verify_dataset(a.dir)
    print(rep.message)
    return 0 if rep.ok else 1


def cmd_show(a: argparse.Namespace) -> int:
    from kernels.show import show_video

    out = show_video(a.dir, a.video, a.out, frames=a.frames)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="simb", description="Billiard scenes, TorchRL envs and the RPCIN position study")
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="generate a dataset (tensordict memmap directory)")
    add_scene_arguments(g)
    g.add_argument("--split", default="train", help=f"{', '.join(SPLIT_STREAMS)}: each split has its own seed stream")
    g.add_argument("--videos", type=int, default=1000)
    g.add_argument("--frames", type=int, default=100)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="output directory")
    g.add_argument("--workers", type=int, default=1, help="worker processes (Warp CPU kernels are single-threaded)")
    g.add_argument("--chunk-size", type=int, default=None, help="videos per chunk (default: about 128 MB a chunk)")
    g.add_argument("--force", action="store_true", help="overwrite an existing dataset")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    v = sub.add_parser("verify", help="recompute a dataset's checksums")
    v.add_argument("dir")
    v.set_defaults(func=cmd_verify)

    s = sub.add_parser("show", help="picture of one video: contact sheet (.png) or animation (.gif)")
    s.add_argument("dir")
    s.add_argument("--video", type=int, default=0)
    s.add_argument("--out", required=True)
    s.add_argument("--frames", type=int, default=16, help="frames on the contact sheet")
    s.set_defaults(func=cmd_show)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return p


_EXTRA_COMMANDS: list[Callable] = []


def _register_training_commands() -> None:
    """Training-side subcommands live beside their code; a missing module only hides its commands."""
    try:
        from . import commands  # noqa: F401  (registers into _EXTRA_COMMANDS)
    except ImportError as e:  # pragma: no cover - only while a module is missing
        if "commands" not in str(e):
            raise


def main(argv: list[str] | None = None) -> int:
    _register_training_commands()
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        return int(a.func(a) or 0)
    except (ConfigError, CliError) as e:
        print(f"simb {a.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"simb {a.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
