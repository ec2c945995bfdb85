"""The `simb` command line: one entry point, one subcommand per job; it parses and hands over to the library."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from kernels.choices import GENERATE_EXECUTORS
from kernels.scene_config import PRESETS, SPLIT_STREAMS, preset
from kernels.simb_errors import SimbError

# Only import-light modules here (no torch, warp, torchrl, matplotlib): `simb --help` and a mistyped flag answer
# at once. Each command imports the library it hands over to.
from .choices import EXPERIMENTS, LOGGERS, NORM_STATISTICS, PROBE_SOURCES, STUDY_EXECUTORS
from .cli_args import add_config_arguments, add_model_arguments, flag_for_fields, message_for_cli, overrides_from_args
from .errors import StudyError
from .model_config import HOURGLASS_INPUTS, PADDING_MODES

LIBRARY_FIELD_FLAGS = {
    "generate": {"out_dir": "--out", "num_balls": "--balls", "chunk_size": "--chunk-size",
                 "border_range": "--border-min/--border-max", "bar_center_range": "--bar-min/--bar-max"},
    "show": {"root": "", "frames": "--sheet-frames", "video": "--video", "out": "--out"},
    "verify": {"root": ""},
    "train": {"run_dir": "--run-dir"},
    "eval": {"run_dir": ""},
}
"""Library field names that are not a flag's dest, by command ("" for a positional argument: the name is dropped)."""

BENCHMARKS = ("generate", "env", "train", "norm", "cell", "compile")


# --------------------------------------------------------------------------------------------------
# Commands: each turns parsed flags into one library call and prints what it did.
def cmd_generate(a: argparse.Namespace) -> int:
    from kernels.generate import chunk_status, generate_dataset, parse_shard

    shard = parse_shard(a.shard) if a.shard is not None else None
    cfg = scene_config_from_args(a)
    root = generate_dataset(a.out, cfg, a.preset, a.split, a.videos, a.frames, a.seed, workers=a.workers,
                            force=a.force, chunk_size=a.chunk_size, progress=not a.quiet, shard=shard,
                            executor=a.executor)
    if a.quiet:
        return 0
    if shard is None:
        print(f"wrote {root}")
        return 0
    done, total, complete = chunk_status(root)
    if complete:
        print(f"wrote shard {a.shard} of {root}; the dataset is complete ({total} chunk(s))")
    else:
        print(f"wrote shard {a.shard} of {root}; {done} of {total} chunk(s) finished: the dataset is complete once "
              f"every shard has run")
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    from kernels.generate import verify_dataset

    report = verify_dataset(a.dir)
    print(report.message)
    return 0 if report.ok else 1


def cmd_show(a: argparse.Namespace) -> int:
    from kernels.show import show_video

    print(f"wrote {show_video(a.dir, a.video, a.out, frames=a.sheet_frames)}")
    return 0


def train_overrides(a: argparse.Namespace) -> dict:
    """The flags given, on top of the config file given with --config (a run's config.json, or a bare config)."""
    from .run_dir import read_json

    given = overrides_from_args(a)
    if not a.config:
        return given
    saved = read_json(Path(a.config), "config file")
    saved = saved.get("config", saved)
    if not isinstance(saved.get("model"), dict):
        raise StudyError(f"config={a.config!r}: needs a dict of TrainConfig fields with a 'model' dict")
    return {**saved, **given, "model": {**saved["model"], **given.get("model", {})}}


def cmd_train(a: argparse.Namespace) -> int:
    from .distributed import World, check_processes, launch, torchrun_world_size, worker_argv
    from .evaluate import evaluate_run, one_line
    from .run_config import config_json, resolve_config
    from .run_dir import run_name
    from .trainer import Trainer

    cfg = resolve_config(train_overrides(a))
    processes = check_processes(cfg, a.nproc)  # 1, --nproc K, or torchrun's WORLD_SIZE (checked against the config)
    if a.print_config:
        print(config_json(cfg))
        return 0
    run_dir = Path(a.run_dir) if a.run_dir else Path("runs") / run_name(cfg)
    if processes > 1 and torchrun_world_size() is None:  # --nproc K: launch K copies of this command
        return launch(processes, ["train", *worker_argv(build_parser()[1]["train"], a, drop=("nproc",))], cfg.threads)
    if processes > 1:  # one of K processes started by torchrun
        with World(cfg) as world:
            try:
                result = Trainer(cfg, run_dir, progress=world.is_main and not a.quiet, force=a.force,
                                 logger=a.logger, world=world).run()
            except SimbError as e:
                if world.is_main:
                    raise
                return getattr(e, "exit_status", 2)  # rank 0 prints the one line
        if not world.is_main:
            return 0
    else:
        result = Trainer(cfg, run_dir, progress=not a.quiet, force=a.force, logger=a.logger).run()
    print(f"{run_dir}: {result.steps} steps, final loss {result.final_loss:.5g}, "
          f"{result.samples_per_s:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f}% of step time")
    if a.eval:
        print(f"{run_dir}: " + one_line(evaluate_run(run_dir, progress=not a.quiet)))
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    from .evaluate import evaluate_run, one_line
    from .run_dir import CHECKPOINT

    if not (Path(a.run_dir) / CHECKPOINT).exists():
        raise StudyError(f"run_dir={a.run_dir!r}: no {CHECKPOINT} there (not a training run directory)")
    given = dict(test_data=a.test_data, eval_window_stride=a.eval_window_stride, precise_bn_batches=a.precise_bn_batches)
    overrides = {k: v for k, v in given.items() if v is not None}
    print(f"{a.run_dir}: " + one_line(evaluate_run(a.run_dir, progress=not a.quiet, overrides=overrides)))
    return 0


def cmd_study(a: argparse.Namespace) -> int:
    from .learning_curve import CURVE_CELLS, learning_curve_report
    from .plots import feature_map_picture
    from .study import run_study_jobs, select_cells, write_report
    from .study_executors import make_executor

    out = Path(a.out) if a.out else Path("studies") / a.experiment
    base = overrides_from_args(a)
    if a.experiment == "maps":
        pic = feature_map_picture(out / "feature_maps.png", preset=base.get("preset", "simb"), runs_dir=a.runs,
                                  protocol=base.get("protocol", "cpu-sweep"), model_overrides=base.get("model"))
        print(f"wrote {pic}")
        return 0
    if a.experiment == "curve":
        if len(a.seeds) != 1:
            raise StudyError(f"seeds={a.seeds}: the curve is drawn for one seed; give one, e.g. --seeds 0")
        runs = [out / "runs"] + ([Path(a.runs)] if a.runs else [])
        report = learning_curve_report(out, runs, CURVE_CELLS, seed=a.seeds[0], protocol=base.get("protocol", "cpu-sweep"))
        print(report.read_text())
        print(f"wrote {report}")
        return 0
    executor = make_executor(a.executor, a.address, a.cpus_per_task, a.gpus_per_task, a.max_retries)
    if a.report_only:
        only = select_cells(a.experiment, a.cells) if a.cells else None  # --cells limits the report too
        report, summary = write_report(a.experiment, out, only), None
    else:
        summary = run_study_jobs(a.experiment, out, a.seeds, base, progress=not a.quiet, cells=a.cells,
                                 executor=executor)
        report = summary.report
    print(report.read_text())
    print(f"wrote {report}")
    if summary is None:
        return 0
    print(summary.line())
    for line in summary.details():
        print(f"simb study: {line}", file=sys.stderr if line.startswith("failed") else sys.stdout)
    return summary.exit_status


def cmd_probe(a: argparse.Namespace) -> int:
    from .probe import format_probe_table, probe_grid, probe_position, scene_frames
    from .run_config import resolve_config
    from .run_dir import load_trained_model

    t0 = time.perf_counter()
    kw = dict(num_boxes=a.num_boxes, seed=a.seed, source=a.source, norm_statistics=a.norm_statistics)
    if a.run:
        model, cfg, _ = load_trained_model(a.run)
        frames = scene_frames(cfg.preset) if a.visual_frames == "scenes" else None
        rows = [probe_position(cfg.model, model=model, frames_fn=frames, **kw)]
    else:
        overrides = overrides_from_args(a)
        cfg = resolve_config({"preset": a.preset, "seed": a.seed, "model": overrides.get("model", {})})
        biases = {"both": [True, False], "with": [True], "without": [False]}[a.biases]
        frames = scene_frames(a.preset) if a.visual_frames == "scenes" else None
        rows = probe_grid(cfg.model, a.inputs, a.padding_modes, biases, frames_fn=frames, **kw)
    print(format_probe_table(rows))
    print(f"({len(rows)} configuration(s), {a.num_boxes} boxes each, held-out R2 of a ridge fit box features -> "
          f"centres; {time.perf_counter() - t0:.1f} s)")
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))
        print(f"wrote {a.out}")
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from .demo import format_side_by_side, run_demo

    extra = {k: v for k, v in dict(train_videos=a.train_videos, test_videos=a.test_videos).items() if v is not None}
    summary = run_demo(a.out, steps=a.steps, progress=not a.quiet, extra=extra)
    print(format_side_by_side(summary))
    print(f"picture of predicted against true trajectories: {summary['picture']}  "
          f"(whole demo {summary['wall_time_s']:.0f} s)")
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    script = Path(__file__).resolve().parents[1] / "benchmarks" / f"bench_{a.which}.py"
    if not script.exists():
        raise StudyError(f"which={a.which!r}: {script} not found (benchmarks run from a source checkout)")
    return subprocess.call([sys.executable, str(script), *(["--quick"] if a.quick else [])])


# --------------------------------------------------------------------------------------------------
# Parsers
class OneLineParser(argparse.ArgumentParser):
    """Bad flags get one line on stderr and exit status 2, like every other bad input (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_scene_arguments(p: argparse.ArgumentParser, default_preset: str = "simb") -> None:
    g = p.add_argument_group("scene")
    g.add_argument("--preset", default=default_preset, choices=tuple(PRESETS), metavar="{" + ",".join(PRESETS) + "}",
                   help=f"scene family (default {default_preset})")
    g.add_argument("--height", type=int, metavar="PX", help="canvas height (overrides the preset)")
    g.add_argument("--width", type=int, metavar="PX", help="canvas width (overrides the preset)")
    g.add_argument("--balls", type=int, metavar="N", help="balls per scene (overrides the preset)")
    g.add_argument("--radius", type=float, metavar="PX", help="ball radius in px (overrides the preset)")
    g.add_argument("--border-min", type=int, metavar="PX", help="smallest border width (with --border-max)")
    g.add_argument("--border-max", type=int, metavar="PX", help="largest border width (with --border-min)")
    g.add_argument("--bar-min", type=int, metavar="COL",
                   help="smallest bar centre column (with --bar-max); 63 for the published SimB-Split")
    g.add_argument("--bar-max", type=int, metavar="COL", help="largest bar centre column (with --bar-min)")


def scene_config_from_args(a: argparse.Namespace):
    over = dict(height=a.height, width=a.width, num_balls=a.balls, radius=a.radius)
    base = PRESETS[a.preset]
    if a.border_min is not None or a.border_max is not None:
        lo = a.border_min if a.border_min is not None else base.border_range[0]
        hi = a.border_max if a.border_max is not None else base.border_range[1]
        over["border_range"] = (lo, hi)
    if a.bar_min is not None or a.bar_max is not None:
        if base.bar_center_range is None and (a.bar_min is None or a.bar_max is None):
            raise SimbError("bar_center_range: a preset without a bar needs both --bar-min and --bar-max")
        lo = a.bar_min if a.bar_min is not None else base.bar_center_range[0]
        hi = a.bar_max if a.bar_max is not None else base.bar_center_range[1]
        over["bar_center_range"] = (lo, hi)
    return preset(a.preset, **over)


def _add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The `simb` parser and its subcommands' parsers by name (for naming flags in error messages)."""
    p = OneLineParser(prog="simb", description="Billiard scenes, TorchRL envs and the RPCIN position study")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    g = sub.add_parser("generate", help="generate a dataset (tensordict memmap directory)")
    add_scene_arguments(g)
    g.add_argument("--split", default="train", choices=tuple(SPLIT_STREAMS),
                   help="each split has its own seed stream (default train)")
    g.add_argument("--videos", type=int, default=1000, metavar="N", help="videos (default 1000)")
    g.add_argument("--frames", type=int, default=100, metavar="N", help="frames per video (default 100)")
    g.add_argument("--seed", type=int, default=0, metavar="INT",
                   help="scene seed, in [0, 2**32): what `simb train --data-seed` calls it (default 0)")
    g.add_argument("--out", required=True, metavar="DIR", help="output directory")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (Warp CPU kernels are single-threaded; default 1); with --executor ray, "
                        "chunk tasks in flight (default: as many as Ray schedules)")
    g.add_argument("--chunk-size", type=int, default=None, metavar="N", help="videos per chunk (default: ~128 MB a chunk)")
    g.add_argument("--force", action="store_true", help="replace an existing simb dataset made with other parameters")
    g.add_argument("--shard", metavar="I/N",
                   help="write only shard I of N of the chunks (run all N, at once or not, on machines sharing the "
                        "directory, with the same other flags; the last to finish marks the dataset complete)")
    g.add_argument("--executor", default="local", choices=GENERATE_EXECUTORS,
                   help="run chunks in local worker processes or as Ray tasks (ray: pip install -e .[cluster]; "
                        "connects to RAY_ADDRESS if set, else starts a local Ray) (default local)")
    _add_quiet(g)
    # `--shard -1/2` is a (bad) value, not an unknown flag: let argparse take -N/M as a value, so it is named.
    g._negative_number_matcher = re.compile(r"^-\d+(/\d*)?$|^-\d*\.\d+$")
    g.set_defaults(func=cmd_generate)

    v = sub.add_parser("verify", help="recompute a dataset's checksums (read-only)")
    v.add_argument("dir", help="dataset directory")
    v.set_defaults(func=cmd_verify)

    s = sub.add_parser("show", help="picture of one video: contact sheet (.png) or animation (.gif)")
    s.add_argument("dir", help="dataset directory")
    s.add_argument("--video", type=int, default=0, metavar="INDEX", help="video index (default 0)")
    s.add_argument("--out", required=True, metavar="FILE", help="a .png contact sheet or a .gif animation")
    s.add_argument("--sheet-frames", type=int, default=16, metavar="N", help="frames on the contact sheet (default 16)")
    s.set_defaults(func=cmd_show)

    t = sub.add_parser("train", help="train RPCIN on passive rollouts (resumes a killed run with the same command)")
    t.add_argument("--run-dir", metavar="DIR", help="run directory (default runs/<preset>-<knobs>-<protocol>-s<seed>)")
    t.add_argument("--force", action="store_true", help="start over in a run directory that holds another config")
    t.add_argument("--config", metavar="FILE",
                   help="start from this config (a run's config.json re-runs that run); flags given still override")
    t.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and run nothing")
    t.add_argument("--logger", default="none", choices=LOGGERS,
                   help="also mirror metrics.jsonl and the config into a TorchRL logger under RUN/logs (csv needs no "
                        "extra; tensorboard, wandb, mlflow: pip install -e .[NAME]) (default none)")
    t.add_argument("--eval", action=argparse.BooleanOptionalAction, default=True,
                   help="evaluate the last checkpoint at the end (default: yes)")
    t.add_argument("--nproc", type=int, metavar="K",
                   help="train on K processes (DDP, BatchNorm statistics of the whole batch; K must divide the batch "
                        "size): K CPU processes with --device cpu, one per GPU with --device cuda; the same as "
                        "`torchrun --nproc-per-node K -m agents_free_training.cli train ...` (default 1)")
    _add_quiet(t)
    add_config_arguments(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="P1, P2, S1, S2 of a run's last checkpoint on every test window")
    e.add_argument("run_dir", help="a training run directory")
    e.add_argument("--test-data", metavar="DIR", help="test dataset directory (default: the run's)")
    e.add_argument("--eval-window-stride", type=int, metavar="K", help="every k-th window start (default: the run's)")
    e.add_argument("--precise-bn-batches", type=int, metavar="N",
                   help="recompute BatchNorm statistics from N training batches first (default: the run's, usually 0)")
    _add_quiet(e)
    e.set_defaults(func=cmd_eval)

    st = sub.add_parser("study", help="run an experiment of the study (E1..E5) or draw feature maps (maps)")
    st.add_argument("--experiment", required=True, choices=(*EXPERIMENTS, "maps", "curve"),
                    help="the experiment; maps (feature-map pictures); curve (the learning-curve report of the runs "
                         "in OUT/runs and --runs, trained by scripts/learning_curve.sh)")
    st.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED", help="run seeds (default 0 1 2)")
    st.add_argument("--cells", nargs="+", metavar="CELL", help="only these cells (names as in the report)")
    st.add_argument("--out", metavar="DIR", help="study directory (default studies/<experiment>)")
    st.add_argument("--runs", metavar="DIR", help="maps: a study's runs/ directory to take trained models from; curve: another runs/ "
                    "directory with shorter runs of the curve's cells (e.g. E1's)")
    st.add_argument("--report-only", action="store_true", help="rebuild the report from finished runs")
    st.add_argument("--executor", default="local", choices=STUDY_EXECUTORS,
                    help="local: one run after another here (default); ray: one Ray task per run (pip install -e "
                         ".[cluster]); runs another study process is on are skipped, failed runs reported")
    st.add_argument("--address", metavar="ADDR",
                    help="ray: join this Ray cluster (host:port, or auto); default: start a local Ray instance")
    st.add_argument("--cpus-per-task", type=float, metavar="N",
                    help="ray: CPUs each run asks for; its torch threads follow (default: --threads if given, else 1)")
    st.add_argument("--gpus-per-task", type=float, metavar="N",
                    help="ray: GPUs each run asks for, a fraction shares one (default 0; >0 needs --device cuda)")
    st.add_argument("--max-retries", type=int, metavar="N",
                    help="ray: reruns of a run whose worker died; it resumes from its checkpoint (default 3)")
    _add_quiet(st)
    add_config_arguments(st)
    st.set_defaults(func=cmd_study)

    pr = sub.add_parser("probe", help="can position be read from a backbone's pooled features? (ridge R2, seconds)")
    pr.add_argument("--run", metavar="DIR", help="probe this training run's model (default: fresh models over a grid)")
    pr.add_argument("--preset", default="simb", choices=tuple(PRESETS), metavar="{" + ",".join(PRESETS) + "}",
                    help="scene family: image size and the frames for visual input (default simb)")
    pr.add_argument("--inputs", nargs="+", default=list(HOURGLASS_INPUTS), choices=HOURGLASS_INPUTS, metavar="INPUT",
                    help=f"hourglass inputs of the grid: {', '.join(HOURGLASS_INPUTS)} (default all)")
    pr.add_argument("--padding-modes", nargs="+", default=list(PADDING_MODES), choices=PADDING_MODES, metavar="MODE",
                    help=f"padding modes of the grid: {', '.join(PADDING_MODES)} (default all)")
    pr.add_argument("--biases", default="both", choices=("both", "with", "without"),
                    help="hourglass convs with bias, without, or both (default both)")
    pr.add_argument("--source", default="features", choices=PROBE_SOURCES, help="which map is pooled (default features)")
    pr.add_argument("--norm-statistics", choices=NORM_STATISTICS, default="running",
                    help="BatchNorm statistics in the probe's eval-mode passes: the model's own (running, default; "
                         "0 and 1 in a fresh model) or recomputed from a few probe batches first (calibrated: "
                         "precise BatchNorm on the probe's frames)")
    pr.add_argument("--visual-frames", default="scenes", choices=("scenes", "noise"),
                    help="images for visual input: rendered test scenes or uniform noise (default scenes)")
    pr.add_argument("--num-boxes", type=int, default=2048, metavar="N", help="boxes pooled per configuration")
    pr.add_argument("--seed", type=int, default=0, metavar="INT",
                    help="probe seed: model initialisation, boxes, noise frames and random inputs (default 0)")
    pr.add_argument("--out", metavar="FILE", help="also write the rows as JSON")
    add_model_arguments(pr, skip=("hourglass_input", "padding_mode", "hourglass_bias"))
    pr.set_defaults(func=cmd_probe)

    b = sub.add_parser("bench", help="run a benchmark script (prints its figures and, last, its ratio)")
    b.add_argument("which", choices=BENCHMARKS)
    b.add_argument("--quick", action="store_true", help="a small, fast size (smoke test, not a measurement)")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("demo", help="the quick demo: generate, train two contrasting cells, evaluate, draw")
    d.add_argument("--out", default="demo", metavar="DIR", help="demo directory (default demo)")
    d.add_argument("--steps", type=int, metavar="N", help="training steps per cell (default 300)")
    d.add_argument("--train-videos", type=int, metavar="N", help="training videos (default 200)")
    d.add_argument("--test-videos", type=int, metavar="N", help="test videos (default 20)")
    _add_quiet(d)
    d.set_defaults(func=cmd_demo)
    return p, dict(sub.choices)


def main(argv: list[str] | None = None) -> int:
    parser, commands = build_parser()
    try:
        a = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a flag argparse refused (one line already printed)
        return int(e.code or 0)
    try:
        return int(a.func(a) or 0)
    except SimbError as e:
        flags = {**flag_for_fields(commands[a.command]), **LIBRARY_FIELD_FLAGS.get(a.command, {})}
        message = message_for_cli(str(e), flags)
        print(f"simb {a.command}: error: {message}", file=sys.stderr)
        return getattr(e, "exit_status", 2)
    except KeyboardInterrupt:
        print(f"simb {a.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: nothing left to say
        return 141


if __name__ == "__main__":
    sys.exit(main())
