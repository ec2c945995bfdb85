"""What each `simb` subcommand does: turns its parsed flags into one library call and prints what it did.

Apart from parsers.py (the parser) so that `simb --help` and a mistyped flag never import this module's library
(torch, warp, torchrl, matplotlib); entry.main imports it once a command runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from envs.atomic_files import atomic_write_text
from envs.datasets.read import check_dataset_files
from envs.datasets.show import show_video
from envs.datasets.verify import verify_dataset
from envs.datasets.write import generate_dataset, parse_shard
from kernels.scene_config import PRESETS, preset
from kernels.simb_errors import SimbError

from ..cli_choices import EXPERIMENTS
from ..contacts import by_ball_line
from ..demo import format_side_by_side, run_demo
from ..batches import DATA_WORKER_LOST_STATUS
from ..distributed import (LAUNCHER_PID_ENV, PEER_LOST_STATUS, World, check_processes, launch, lost_peer,
                           torchrun_world_size, worker_argv)
from ..errors import StudyError
from ..evaluate import evaluate_run, one_line
from ..figure_data import feature_map_grid
from ..learning_curve import CURVE_CELLS, learning_curve_report
from ..plots import feature_map_picture
from ..probe import format_probe_table, probe_grid, probe_position, scene_frames
from ..run_config import config_json, resolve_config
from ..run_dir import load_trained_model, read_json, require_checkpoint, run_name
from ..scaling import plan_lines, plan_status, run_scaling, scaling_plan, write_scaling_report
from ..study import adopt_runs, run_study_jobs, select_cells, write_report
from ..study_executors import make_executor
from ..trainer import Trainer

from .config_flags import overrides_from_args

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



def cmd_generate(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    shard = parse_shard(a.shard) if a.shard is not None else None
    cfg = scene_config_from_args(a)
    seen = []  # (finished chunks, chunks, completed by this shard), recorded under the lock: asking again after it
    #            is released could find the dataset completed by another shard a moment later, and claim it here
    root = generate_dataset(a.out, cfg, a.preset, a.split, a.videos, a.frames, a.seed, workers=a.workers,
                            force=a.force, chunk_size=a.chunk_size, progress=not a.quiet, shard=shard,
                            executor=a.executor, on_shard_end=lambda *outcome: seen.append(outcome))
    if a.quiet:
        return 0
    if shard is None:
        print(f"wrote {root}")
        return 0
    done, total, completed_here = seen[0]
    if completed_here:
        print(f"wrote shard {a.shard} of {root}; the dataset is complete ({total} chunk(s))")
    elif done >= total:
        print(f"wrote shard {a.shard} of {root}; another shard had already completed the dataset ({total} chunk(s))")
    else:
        print(f"wrote shard {a.shard} of {root}; {done} of {total} chunk(s) finished: the dataset is complete once "
              f"every shard has run")
    return 0


def cmd_verify(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    check_dataset_files(a.dir, "dir")  # files of other sizes than recorded: refused (exit 2), as by every reader
    report = verify_dataset(a.dir)
    print(report.message)
    return 0 if report.ok else 1


def cmd_show(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    print(f"wrote {show_video(a.dir, a.video, a.out, frames=a.sheet_frames)}")
    return 0


def train_overrides(a: argparse.Namespace) -> dict:
    """The flags given, on top of the config file given with --config (a run's config.json, or a bare config)."""
    given = overrides_from_args(a)
    if not a.config:
        return given
    saved = read_json(Path(a.config), "config file")
    saved = saved.get("config", saved)
    if not isinstance(saved, dict) or not isinstance(saved.get("model"), dict):
        raise StudyError(f"config={a.config!r}: needs a dict of TrainConfig fields with a 'model' dict")
    return {**saved, **given, "model": {**saved["model"], **given.get("model", {})}}


def cmd_train(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    cfg = resolve_config(train_overrides(a))
    processes = check_processes(cfg, a.nproc)  # 1, --nproc K, or torchrun's WORLD_SIZE (checked against the config)
    if a.print_config:
        print(config_json(cfg))
        return 0
    run_dir = Path(a.run_dir) if a.run_dir else Path("runs") / run_name(cfg)
    if processes > 1 and torchrun_world_size() is None:  # --nproc K: launch K copies of this command
        return launch(processes, ["train", *worker_argv(parser, a, drop=("nproc",))], cfg.threads)
    if processes > 1:  # one of K processes started by torchrun
        with World(cfg) as world:
            try:
                result = Trainer(cfg, run_dir, progress=world.is_main and not a.quiet, force=a.force,
                                 logger=a.logger, world=world).run()
            except SimbError as e:
                status = getattr(e, "exit_status", 2)
                if world.is_main or status == DATA_WORKER_LOST_STATUS:  # this rank's own worker: only it knows
                    raise
                return status  # rank 0 prints the one line
            except RuntimeError as e:
                if not lost_peer(e):
                    raise
                if os.environ.get(LAUNCHER_PID_ENV) is None:  # under --nproc the launcher names the rank that died
                    print(f"simb train: error: rank {world.rank} of {world.size}: another rank went away mid-run "
                          f"({' '.join(str(e).split())[:200]}); the run stopped", file=sys.stderr)
                return PEER_LOST_STATUS
        if not world.is_main:
            return 0
    else:
        result = Trainer(cfg, run_dir, progress=not a.quiet, force=a.force, logger=a.logger).run()
    print(f"{run_dir}: {result.steps} steps, final loss {result.final_loss:.5g}, "
          f"{result.samples_per_s:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f}% of step time")
    if a.eval:
        print(f"{run_dir}: " + one_line(evaluate_run(run_dir, progress=not a.quiet, logger=a.logger)))
    return 0


def cmd_eval(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    require_checkpoint(Path(a.run_dir))
    given = dict(test_data=a.test_data, eval_window_stride=a.eval_window_stride, precise_bn_batches=a.precise_bn_batches)
    overrides = {k: v for k, v in given.items() if v is not None}
    results = evaluate_run(a.run_dir, progress=not a.quiet, overrides=overrides, logger=a.logger)
    print(f"{a.run_dir}: " + one_line(results))
    if "P1_by_ball" in results:
        print("  " + by_ball_line(results["P1_by_ball"]))
    return 0


def study_dirs(a: argparse.Namespace, kind: str) -> tuple[Path, dict]:
    """The output directory (default studies/<kind>) and the config overrides of `simb study`, `maps` or `curve`."""
    out = Path(a.out) if a.out else Path("studies") / kind
    if out.exists() and not out.is_dir():
        raise StudyError(f"out={str(out)!r}: exists and is not a directory; give a study directory")
    if a.runs and not Path(a.runs).is_dir():  # a mistyped folder would quietly draw untrained models
        raise StudyError(f"runs={a.runs!r}: no such directory; give a study's runs/ folder, e.g. "
                         f"results/E1/default/runs")
    return out, overrides_from_args(a)


def draw_maps(out: Path, base: dict, runs: str | None, seed: int) -> int:
    grid = feature_map_grid(preset=base.get("preset", "simb"), runs_dir=runs, seed=seed,
                            protocol=base.get("protocol", "cpu-sweep"), model_overrides=base.get("model"))
    picture = feature_map_picture(grid, out / "feature_maps.png")
    trained = sum(src.startswith("trained") for src in picture.sources.values())
    print(f"wrote {picture.path}: {trained} of {len(picture.sources)} cells from seed {seed}'s trained runs"
          f"{' in ' + str(runs) if runs else ''}, the rest at initialisation")
    return 0


def curve_report(out: Path, base: dict, runs: str | None, seed: int) -> int:
    every_runs = [p for p in [out / "runs"] if p.is_dir()] + ([Path(runs)] if runs else [])
    if not every_runs:
        raise StudyError(f"out={str(out)!r}: has no runs/ folder, and no --runs was given: nothing to draw the "
                         f"curve from; give a study's runs/ folder with --runs, e.g. results/E1/default/runs")
    report = learning_curve_report(out, every_runs, CURVE_CELLS, seed=seed, protocol=base.get("protocol", "cpu-sweep"))
    print(report.read_text())
    print(f"wrote {report}")
    return 0


def cmd_maps(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out, base = study_dirs(a, "maps")
    return draw_maps(out, base, a.runs, base.pop("seed", 0))


def cmd_curve(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out, base = study_dirs(a, "curve")
    return curve_report(out, base, a.runs, base.pop("seed", 0))


def cmd_study(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out, base = study_dirs(a, a.experiment)
    if a.adopt_from and a.experiment in ("maps", "curve"):
        raise StudyError(f"adopt_from={a.adopt_from!r}: only for the experiments {', '.join(EXPERIMENTS)} "
                         f"(experiment={a.experiment!r} trains nothing)")
    if a.experiment == "maps":
        # One picture is one seed's models: --seeds 1 draws seed 1's runs; the default (0 1 2) means seed 0.
        if len(a.seeds) != 1 and a.seeds != [0, 1, 2]:
            raise StudyError(f"seeds={a.seeds}: the feature-map picture shows one seed's models; give one, e.g. --seeds 1")
        return draw_maps(out, base, a.runs, a.seeds[0])
    if a.experiment == "curve":
        if len(a.seeds) != 1:
            raise StudyError(f"seeds={a.seeds}: the curve is drawn for one seed; give one, e.g. --seeds 0")
        return curve_report(out, base, a.runs, a.seeds[0])
    executor = make_executor(a.executor, a.address, a.cpus_per_task, a.gpus_per_task, a.max_retries)
    if a.adopt_from:
        adopted, skipped = adopt_runs(a.experiment, out, a.seeds, base, a.adopt_from, a.cells)
        print(f"adopted {len(adopted)} finished run(s) from {a.adopt_from}" + "".join(f"\n  {n}" for n in adopted))
        for line in skipped:
            print(f"simb study: not adopted: {line}", file=sys.stderr)
    if a.report_only:
        only = select_cells(a.experiment, a.cells) if a.cells else None  # --cells limits the report too
        report, summary = write_report(a.experiment, out, only), None
    else:
        summary = run_study_jobs(a.experiment, out, a.seeds, base, progress=not a.quiet, cells=a.cells,
                                 executor=executor)
        report = summary.report
    return print_outcome("study", report, summary)


def print_outcome(command: str, report: Path, summary) -> int:
    """Print a study's report, where it was written and, after runs, what each did; the exit status."""
    print(report.read_text())
    print(f"wrote {report}")
    if summary is None:
        return 0
    print(summary.line())
    for line in summary.details():
        print(f"simb {command}: {line}", file=sys.stderr if line.startswith("failed") else sys.stdout)
    return summary.exit_status


def listed(name: str, words: list[str] | None, kind=str, what: str = "") -> list | None:
    """A flag's comma- or space-separated values (`--seeds 0,1`, `--seeds 0 1`) as kind, or a one-line StudyError
    naming the value that is not one."""
    if words is None:
        return None
    values = []
    for word in (w for text in words for w in text.split(",") if w.strip()):
        try:
            values.append(kind(word.strip()))
        except ValueError:
            raise StudyError(f"{name}={word.strip()!r}: must be {what}") from None
    return values


def cmd_scaling(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out = Path(a.out) if a.out else Path("studies") / f"scaling-{a.axis}"
    if out.exists() and not out.is_dir():
        raise StudyError(f"out={str(out)!r}: exists and is not a directory; give a study directory")
    seeds = listed("seeds", a.seeds, int, "a whole number >= 0")
    cells = listed("cells", a.cells)
    budgets = listed("budgets", a.budgets, int, "a whole number of steps >= 1")
    budget = listed("budget", [a.budget] if a.budget is not None else None, int, "a whole number of steps >= 1")
    widths = listed("widths", a.widths, float, "a number > 0")
    executor = make_executor(a.executor, a.address, a.cpus_per_task, a.gpus_per_task, a.max_retries)
    base = executor.config_overrides(overrides_from_args(a))
    plan = scaling_plan(a.axis, out, seeds, base, cells, budgets, budget[0] if budget else None,
                        listed("scenes", a.scenes), widths)
    if a.plan:
        if a.report_only:
            raise StudyError("--plan with --report-only: give one (--plan prints what is left; --report-only "
                             "rebuilds the report)")
        if not cells:
            raise StudyError("--plan without --cells: give the cells to plan, e.g. --cells visual-circular,random-circular")
        print("\n".join(plan_lines(plan, out, plan_status(plan, out, a.runs or [], a.reuse_runs), a.runs or [])))
        return 0
    if a.report_only:
        if cells and a.runs and a.reuse_runs:  # the given runs that are points of the cells named count as them
            run_scaling(plan, out, a.runs, executor=executor, progress=not a.quiet, train=False)
        report = write_scaling_report(a.axis, out, plan.cells if cells else None, a.runs or [])
        summary = None
    else:
        if not cells:
            raise StudyError("cells=None: give the cells to scale, e.g. --cells visual-circular,random-circular")
        summary = run_scaling(plan, out, a.runs or [], a.reuse_runs, executor, progress=not a.quiet)
        report = summary.report
    return print_outcome("scaling", report, summary)


def check_out_file(out: str | None) -> None:
    """StudyError unless `out` (an --out FILE) can be written: checked before the work whose result it keeps."""
    if out is None:
        return
    path = Path(out)
    if path.is_dir():
        raise StudyError(f"out={out!r}: is a directory; give a file name, e.g. {str(path / 'probe.json')!r}")
    if not path.parent.is_dir():
        raise StudyError(f"out={out!r}: its folder {str(path.parent)!r} does not exist; create it first")


def cmd_probe(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    check_out_file(a.out)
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
        atomic_write_text(a.out, json.dumps(rows, indent=1))
        print(f"wrote {a.out}")
    return 0


def cmd_demo(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    extra = {k: v for k, v in dict(train_videos=a.train_videos, test_videos=a.test_videos).items() if v is not None}
    summary = run_demo(a.out, steps=a.steps, progress=not a.quiet, extra=extra)
    print(format_side_by_side(summary))
    print(f"picture of predicted against true trajectories: {summary['picture']}  "
          f"(whole demo {summary['wall_time_s']:.0f} s)")
    return 0


def cmd_bench(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    script = Path(__file__).resolve().parents[2] / "benchmarks" / f"bench_{a.which}.py"
    if not script.exists():
        raise StudyError(f"which={a.which!r}: {script} not found (benchmarks run from a source checkout)")
    return subprocess.call([sys.executable, str(script), *(["--quick"] if a.quick else [])])


def cmd_export(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from envs.datasets.export_rpin import export_rpin  # hickle and h5py: an optional extra, imported when exporting

    hkl = export_rpin(a.dataset, a.out, split=a.split, chunk_videos=a.chunk_videos, force=a.force)
    print(f"wrote {hkl} and {hkl.with_suffix('')}/ (RPIN SimB layout)")
    return 0


def cmd_predict(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from ..predict import load_run, predict_dataset  # loaded by this command only: the others never need it

    result = predict_dataset(load_run(a.run), a.data, a.out, num_steps=a.steps, window_stride=a.window_stride)
    print(f"{a.out}: {result['boxes'].shape[0]} windows x {result['boxes'].shape[1]} steps of pixel boxes and centres")
    return 0


COMMANDS = {"generate": cmd_generate, "verify": cmd_verify, "show": cmd_show, "train": cmd_train, "eval": cmd_eval,
            "export": cmd_export, "predict": cmd_predict,
            "study": cmd_study, "scaling": cmd_scaling, "maps": cmd_maps, "curve": cmd_curve, "probe": cmd_probe, "demo": cmd_demo, "bench": cmd_bench}
"""Subcommand name -> its function, called with the parsed flags and the subcommand's own parser (train re-emits
its flags from it for the processes of --nproc)."""
