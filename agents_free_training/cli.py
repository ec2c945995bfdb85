"""The `simb` command line: one entry point, one subcommand per job (generate, verify, show, train, eval, probe, study, ...)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from kernels.scene_config import PRESETS, SimbError, SPLIT_STREAMS, preset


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
        raise SimbError(f"--preset {a.preset!r}: unknown; choose one of {', '.join(PRESETS)}")
    base = PRESETS[a.preset]
    if a.border_min is not None or a.border_max is not None:
        lo = a.border_min if a.border_min is not None else base.border_range[0]
        hi = a.border_max if a.border_max is not None else base.border_range[1]
        over["border_range"] = (lo, hi)
    if a.bar_min is not None or a.bar_max is not None:
        if base.bar_center_range is None and (a.bar_min is None or a.bar_max is None):
            raise SimbError("--bar-min/--bar-max: a preset without a bar needs both")
        lo = a.bar_min if a.bar_min is not None else base.bar_center_range[0]
        hi = a.bar_max if a.bar_max is not None else base.bar_center_range[1]
        over["bar_center_range"] = (lo, hi)
    return preset(a.preset, **over)


# --------------------------------------------------------------------------------------------------
def cmd_train(a: argparse.Namespace) -> int:
    from .run_config import overrides_from_args, resolve_config
    from .evaluate import evaluate_run, one_line
    from .trainer import Trainer, TrainingError

    cfg = resolve_config(overrides_from_args(a))
    run_dir = Path(a.run_dir) if a.run_dir else Path("runs") / default_run_name(cfg)
    try:
        result = Trainer(cfg, run_dir, progress=not a.quiet, force=a.force).run()
    except TrainingError as e:
        print(f"simb train: error: {e}", file=sys.stderr)
        return 3
    print(f"{run_dir}: {result.steps} steps, final loss {result.final_loss:.5g}, "
          f"{result.samples_per_s:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f}% of step time")
    if not a.no_eval:
        print(f"{run_dir}: " + one_line(evaluate_run(run_dir, progress=not a.quiet)))
    return 0


def default_run_name(cfg) -> str:
    m = cfg.model
    bias = "bias" if m.hourglass_bias else "nobias"
    return f"{cfg.preset}-{m.hourglass_input}-{m.padding_mode}-p{m.padding_size}-{bias}-{m.norm}-{cfg.protocol}-s{cfg.seed}"


def cmd_eval(a: argparse.Namespace) -> int:
    from .evaluate import evaluate_run, one_line

    if not (Path(a.run_dir) / "checkpoint.pt").exists():
        raise CliError(f"{a.run_dir!r}: no checkpoint.pt there (not a training run directory)")
    overrides = {k: v for k, v in dict(test_data=a.test_data, eval_window_stride=a.eval_window_stride).items()
                 if v is not None}
    results = evaluate_run(a.run_dir, progress=not a.quiet, overrides=overrides)
    print(f"{a.run_dir}: " + one_line(results))
    return 0


def cmd_study(a: argparse.Namespace) -> int:
    from .run_config import overrides_from_args
    from .study import EXPERIMENTS, feature_map_picture, run_study, write_report

    out = Path(a.out) if a.out else Path("studies") / a.experiment
    if a.experiment == "maps":
        pic = feature_map_picture(out / "feature_maps.png", preset=a.preset or "simb", runs_dir=a.runs)
        print(f"wrote {pic}")
        return 0
    if a.experiment not in EXPERIMENTS:
        raise CliError(f"--experiment {a.experiment!r}: choose one of {', '.join(EXPERIMENTS)}, maps")
    if a.report_only:
        report = write_report(a.experiment, out)
    else:
        base = overrides_from_args(a)
        report = run_study(a.experiment, out, a.seeds, base, progress=not a.quiet, cells=a.cells)
    print(report.read_text())
    print(f"wrote {report}")
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from .demo import format_side_by_side, run_demo

    extra = {k: v for k, v in dict(train_videos=a.train_videos, test_videos=a.test_videos).items() if v is not None}
    summary = run_demo(a.out, steps=a.steps, progress=not a.quiet, extra=extra)
    print(format_side_by_side(summary))
    print(f"picture of predicted against true trajectories: {summary['picture']}  "
          f"(whole demo {summary['wall_time_s']:.0f} s)")
    return 0


def cmd_probe(a: argparse.Namespace) -> int:
    import json as _json
    import time

    from .run_config import resolve_config
    from .model_config import HOURGLASS_INPUTS, PADDING_MODES
    from .probe import format_probe_table, probe_grid, probe_position

    t0 = time.perf_counter()
    kw = dict(num_boxes=a.num_boxes, seed=a.seed, source=a.source)
    if a.run:
        from .trainer import load_trained_model

        model, cfg, step = load_trained_model(a.run)
        rows = [probe_position(cfg.model, model=model, frames_fn=_scene_frames(cfg.preset, a.frames), **kw)]
    else:
        cfg = resolve_config({"preset": a.preset, "seed": a.seed, "model": {"padding_size": a.padding_size,
                                                                             "norm": a.norm}})
        inputs = a.inputs or list(HOURGLASS_INPUTS)
        modes = a.padding_modes or list(PADDING_MODES)
        biases = [True, False] if a.bias == "both" else [a.bias == "on"]
        rows = probe_grid(cfg.model, inputs, modes, biases, frames_fn=_scene_frames(a.preset, a.frames), **kw)
    print(format_probe_table(rows))
    print(f"({len(rows)} configuration(s), {a.num_boxes} boxes each, held-out R2 of a ridge fit box features -> "
          f"centres; {time.perf_counter() - t0:.1f} s)")
    if a.out:
        Path(a.out).write_text(_json.dumps(rows, indent=1))
        print(f"wrote {a.out}")
    return 0


def _scene_frames(preset_name: str, kind: str):
    """Frames for `visual` input: rendered scenes of the preset (test split), or uniform noise."""
    if kind == "noise":
        return None
    import torch

    from kernels.scene_config import PRESETS
    from kernels.generate import render_videos

    cfg = PRESETS[preset_name]
    counter = {"next": 0}

    def frames(count: int, generator: torch.Generator) -> torch.Tensor:
        k = counter["next"]
        counter["next"] += count
        pixels = render_videos(cfg, 9_999, "test", k, k + count, 1)["pixels"][:, 0]  # [count, H, W, 3]
        return pixels.permute(0, 3, 1, 2).float().div_(255.0)

    return frames


BENCHMARKS = ("generate", "env", "train")


def cmd_bench(a: argparse.Namespace) -> int:
    import subprocess

    script = Path(__file__).resolve().parents[1] / "benchmarks" / f"bench_{a.which}.py"
    if not script.exists():
        raise CliError(f"{script}: not found (benchmarks run from a source checkout)")
    return subprocess.call([sys.executable, str(script), *(["--quick"] if a.quick else [])])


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


def register_training_commands(sub) -> None:
    from .run_config import add_config_arguments

    t = sub.add_parser("train", help="train RPCIN on passive rollouts (resumes a killed run with the same command)")
    t.add_argument("--run-dir", help="run directory (default runs/<preset>-<knobs>-<protocol>-s<seed>)")
    t.add_argument("--force", action="store_true", help="start over in a run directory that holds another config")
    t.add_argument("--no-eval", action="store_true", help="skip the evaluation at the end")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_arguments(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="P1, P2, S1, S2 of a run's last checkpoint on every test window")
    e.add_argument("run_dir")
    e.add_argument("--test-data", help="test dataset directory (default: the run's)")
    e.add_argument("--eval-window-stride", type=int, help="every k-th window start (default: the run's)")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=cmd_eval)

    st = sub.add_parser("study", help="run an experiment of the study (E1..E5) or draw feature maps (maps)")
    st.add_argument("--experiment", required=True, help="E1, E2, E3, E4, E5, or maps")
    st.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds per cell (default 0 1 2)")
    st.add_argument("--cells", nargs="+", help="only these cells (names as in the report)")
    st.add_argument("--out", help="study directory (default studies/<experiment>)")
    st.add_argument("--runs", help="maps: a study's runs/ directory to take trained models from")
    st.add_argument("--report-only", action="store_true", help="rebuild the report from finished runs")
    st.add_argument("--quiet", action="store_true")
    add_config_arguments(st)
    st.set_defaults(func=cmd_study)

    pr = sub.add_parser("probe", help="can position be read from a backbone's pooled features? (ridge R2, seconds)")
    pr.add_argument("--run", help="probe this training run's model (default: fresh models over a grid of knobs)")
    pr.add_argument("--preset", default="simb", help="scene family: image size and the frames for visual input")
    pr.add_argument("--inputs", nargs="+", help="hourglass inputs of the grid (default all)")
    pr.add_argument("--padding-modes", nargs="+", help="padding modes of the grid (default all)")
    pr.add_argument("--bias", choices=["on", "off", "both"], default="both")
    pr.add_argument("--padding-size", type=int, default=1)
    pr.add_argument("--norm", default="batch", choices=["batch", "group"])
    pr.add_argument("--source", default="features", choices=["features", "hourglass_output", "hourglass_input"])
    pr.add_argument("--frames", default="scenes", choices=["scenes", "noise"], help="images for visual input")
    pr.add_argument("--num-boxes", type=int, default=2048)
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument("--out", help="also write the rows as JSON")
    pr.set_defaults(func=cmd_probe)

    b = sub.add_parser("bench", help="run a benchmark script (prints its figures and, last, its ratio)")
    b.add_argument("which", choices=BENCHMARKS)
    b.add_argument("--quick", action="store_true", help="a small, fast size (smoke test, not a measurement)")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("demo", help="the quick demo: generate, train two contrasting cells, evaluate, draw")
    d.add_argument("--out", default="demo")
    d.add_argument("--steps", type=int, help="training steps per cell (default 300)")
    d.add_argument("--train-videos", type=int, help="training videos (default 200)")
    d.add_argument("--test-videos", type=int, help="test videos (default 20)")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)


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

    register_training_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        return int(a.func(a) or 0)
    except (SimbError, CliError, ValueError, FileNotFoundError) as e:
        print(f"simb {a.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"simb {a.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
