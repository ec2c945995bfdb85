"""Scaling studies (scaling-protocol.md): how a study cell's P1 moves with samples seen, distinct training scenes or
the backbone's width, everything else at the protocol's values; each point a study job, fitted and reported.

A point is one run per (cell, seed) whose config is the protocol's with the axis's fields changed: on the samples
axis `steps` (a separate run of that length with the protocol's own warm-up, cosine decay and tau ramp, so each
point is by construction a run trained for exactly that budget), on the scenes axis `train_videos` or
`source="env"` (live scenes, every window from a new scene) at one budget, on the width axis the backbone's
`stem_channels` and `hourglass_planes` times a factor at one budget. Points run in ascending cost, through the
study's executors (locks, resume from a killed run's checkpoint, "running elsewhere"), and the report is rebuilt
after each.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

from envs.atomic_files import atomic_write_text
from envs.dir_lock import DirLock, is_locked
from kernels.scene_config import PRESETS
from kernels.simb_errors import SimbError

from .cli_choices import SCALING_AXES
from .contacts import BALL_CLASSES
from .errors import StudyError
from .evaluate import VERDICTS
from .flops import eval_window_flops, eval_windows, parameter_count, train_sample_flops
from .model_config import HOURGLASS_INPUTS, PADDING_MODES, ModelConfig
from .plots import by_ball_curve, by_ball_plot, scaling_plot
from .run_config import PROTOCOLS, TrainConfig, to_dict
from .run_dir import CONFIG, RESULTS, load_checkpoint, read_json, read_run_config, run_folder
from .scaling_fit import fit_points
from .study import (ADOPTED, Cell, FinishedRun, StudySummary, check_eval, copy_run, finished_runs, flat_fields, make_cell,
                    same_paths, summarise_seeds, verdict_of)
from .study_executors import JOBS_DIR, Job, LocalExecutor, Outcome, ensure_datasets, evaluated, has_results
from .study_tables import cell_words

AXES = SCALING_AXES
DEFAULT_BUDGETS = {"paper": (6250, 12500, 25000, 50000, 100000)}
"""Samples-axis budgets (steps of the protocol's batch) by protocol: the paper's end at its own 100,000 steps."""
OTHER_BUDGETS = (1000, 2000, 4000, 8000, 16000)
"""Samples-axis budgets of every other protocol (cpu-sweep: 32k to 512k samples)."""
DEFAULT_BUDGET = {"paper": 25000}
"""The one budget of the scenes and width axes by protocol."""
OTHER_BUDGET = 4000
"""The scenes and width axes' budget of every other protocol."""
DEFAULT_SCENES = ("100", "1000", "10000", "env")
"""Scenes-axis points: training videos, and env (live scenes)."""
DEFAULT_WIDTHS = (0.5, 1.0, 2.0)
"""Width-axis factors of the backbone's planes (1 = published)."""
WIDTH_FIELDS = ("stem_channels", "hourglass_planes")
"""The backbone's width: the stem's channels (its blocks' planes follow them) and the hourglass module's and head
block's planes (their maps have twice as many channels). feature_channels stays: it is the interaction network's
input, and the interaction network stays as published."""
TARGET_SAMPLES = 20_000_000
"""The published schedule's samples (100,000 steps of batch 200): the samples axis's extrapolation target."""
EXECUTION_FIELDS = ("threads", "data_workers", "data_root", "train_data", "test_data", "log_every",
                    "checkpoint_every", "eval_batch_size", "device")
"""Config fields that say how and where a run ran, not what it trained: a run given with --runs that differs from a
point only in these is that point (the report names the differences)."""
ASSUMED_GPU_TFLOPS = 20.0
"""An ASSUMPTION, not a measurement: the counted (convolution and matrix-product) FLOP/s one GPU sustains on this
model in float32, about 30 % of an H100's 67 TFLOP/s dense float32 peak (small convolutions, batch 200, 64 x 64
frames). The paper-scale estimate scales with it."""


@dataclass(frozen=True)
class Point:
    """One point of an axis: the overrides that make a run of it, on top of the protocol and the cell."""

    axis: str
    label: str
    """How the report names the point: steps, videos (or env), width factor."""
    overrides: dict = field(hash=False)
    """resolve_config overrides (model sizes under "model")."""


# --------------------------------------------------------------------------------------------------
# Cells, points and jobs
def scaling_cells(preset: str) -> list[Cell]:
    """Every (hourglass input, padding mode) cell of a preset, with bias and p = 1 as in E1 (names as study.py's)."""
    if preset not in PRESETS:
        raise StudyError(f"preset={preset!r}: not one of {', '.join(PRESETS)}")
    return [make_cell(preset, i, m) for i in HOURGLASS_INPUTS for m in PADDING_MODES]


def select_scaling_cells(preset: str, names: list[str] | None) -> list[Cell]:
    """The cells named (a study's name, `simb-visual-circular-p1-bias`, or its input and mode, `visual-circular`), in
    the order given; None or empty: every cell."""
    cells = scaling_cells(preset)
    if not names:
        return cells
    by_name = {c.name: c for c in cells} | {f"{c.overrides['model']['hourglass_input']}-"
                                            f"{c.overrides['model']['padding_mode']}": c for c in cells}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise StudyError(f"cells={unknown}: not a cell of preset {preset} (give <input>-<mode>, e.g. visual-circular, "
                         f"or a full name, e.g. {cells[0].name}; inputs {', '.join(HOURGLASS_INPUTS)}, modes "
                         f"{', '.join(PADDING_MODES)})")
    chosen = list(dict.fromkeys(by_name[n] for n in names))
    return chosen


def _whole(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise StudyError(f"{name}={value!r}: must be a whole number >= 1")
    return value


def default_budgets(protocol: str) -> tuple[int, ...]:
    return DEFAULT_BUDGETS.get(protocol, OTHER_BUDGETS)


def default_budget(protocol: str) -> int:
    return DEFAULT_BUDGET.get(protocol, OTHER_BUDGET)


def axis_points(axis: str, protocol: str, budgets: list[int] | None = None, budget: int | None = None,
                scenes: list[str] | None = None, widths: list[float] | None = None,
                model_base: dict | None = None) -> list[Point]:
    """The points of an axis in ascending cost (samples and width: smallest first; scenes: as given), every value
    checked. model_base: the study's model overrides (the widths the factors multiply)."""
    if axis not in AXES:
        raise StudyError(f"axis={axis!r}: not one of {', '.join(AXES)}")
    # another axis's values would otherwise be dropped without a word, and the default points trained instead
    if scenes and axis != "scenes":
        raise StudyError(f"scenes={scenes!r}: only for the scenes axis; the {axis} axis takes "
                         f"{'--budgets' if axis == 'samples' else '--widths'}")
    if widths and axis != "width":
        raise StudyError(f"widths={widths!r}: only for the width axis; the {axis} axis takes "
                         f"{'--budgets' if axis == 'samples' else '--scenes'}")
    if axis == "samples":
        if budget is not None:
            raise StudyError(f"budget={budget!r}: the samples axis takes --budgets (a list), not --budget")
        steps = sorted({_whole("budgets", b) for b in (budgets or default_budgets(protocol))})
        return [Point(axis, str(s), {"steps": s}) for s in steps]
    if budgets:
        raise StudyError(f"budgets={budgets!r}: only for the samples axis; the {axis} axis takes one --budget")
    steps = _whole("budget", default_budget(protocol) if budget is None else budget)
    if axis == "scenes":
        points = []
        for s in scenes or DEFAULT_SCENES:
            if s == "env":
                points.append(Point(axis, "env", {"steps": steps, "source": "env"}))
                continue
            try:
                videos = int(s)
            except (TypeError, ValueError):
                raise StudyError(f"scenes={s!r}: must be a whole number of training videos >= 1, or env") from None
            points.append(Point(axis, str(_whole("scenes", videos)), {"steps": steps, "train_videos": videos}))
        return list(dict.fromkeys(points))
    base = {f.name: f.default for f in dataclasses.fields(ModelConfig)} | (model_base or {})
    points = []
    for w in sorted(set(widths or DEFAULT_WIDTHS)):
        if not isinstance(w, (int, float)) or isinstance(w, bool) or not (math.isfinite(w) and w > 0):
            raise StudyError(f"widths={w!r}: a width factor must be a number > 0")
        model = {}
        for name in WIDTH_FIELDS:
            scaled = base[name] * w
            if abs(scaled - round(scaled)) > 1e-9 or round(scaled) < 1:
                raise StudyError(f"widths={w:g}: {name} {base[name]} x {w:g} = {scaled:g} is not a whole number >= 1")
            model[name] = int(round(scaled))
        points.append(Point(axis, f"{w:g}", {"steps": steps, "model": model}))
    return points


SET_BY_AXIS = {"samples": ("steps",), "scenes": ("steps", "train_videos", "source"), "width": ("steps",)}
"""Run fields each axis sets (a point's overrides), which the study's other flags may not also set."""


def point_config(cell: Cell, point: Point, base: dict, seed: int) -> TrainConfig:
    """The run config of one (cell, point, seed)."""
    given = sorted(k for k in SET_BY_AXIS[point.axis] if k in base)
    given += sorted(k for k in WIDTH_FIELDS if point.axis == "width" and k in base.get("model", {}))
    if given:
        how = {"samples": "--budgets", "scenes": "--budget and --scenes", "width": "--budget and --widths"}[point.axis]
        value = base.get(given[0], base.get("model", {}).get(given[0]))
        raise StudyError(f"{given[0]}={value!r}: set by the scaling study's {point.axis} axis; give {how} instead")
    over = {**base, **{k: v for k, v in point.overrides.items() if k != "model"},
            "model": {**base.get("model", {}), **point.overrides.get("model", {})}}
    return cell.config(over, seed)


@dataclass
class ScalingPlan:
    """Everything one scaling study call trains: its cells, points (ascending cost) and a job per (point, cell,
    seed), every config made and checked before any run starts."""

    axis: str
    preset: str
    protocol: str
    cells: list[Cell]
    points: list[Point]
    jobs: list[tuple[Point, Cell, Job]]


def scaling_plan(axis: str, out: str | Path, seeds: list[int], base: dict, cells: list[str] | None = None,
                 budgets: list[int] | None = None, budget: int | None = None, scenes: list[str] | None = None,
                 widths: list[float] | None = None) -> ScalingPlan:
    """The study's jobs; base: the run overrides of every job (protocol, preset, threads, data root, ...)."""
    out = Path(out)
    if not seeds:
        raise StudyError("seeds=[]: give one run seed or more, e.g. --seeds 0,1")
    for s in seeds:
        if not isinstance(s, int) or isinstance(s, bool) or s < 0:
            raise StudyError(f"seeds={s!r}: a seed must be a whole number >= 0")
    if len(set(seeds)) != len(seeds):
        raise StudyError(f"seeds={seeds}: give each seed once")
    base = dict(base)
    preset = base.pop("preset", TrainConfig.preset)
    protocol = base.get("protocol", TrainConfig.protocol)
    if protocol not in PROTOCOLS:
        raise StudyError(f"protocol={protocol!r}: not one of {', '.join(PROTOCOLS)}")
    chosen = select_scaling_cells(preset, cells)
    points = axis_points(axis, protocol, budgets, budget, scenes, widths, base.get("model"))
    jobs = []
    for point in points:
        for cell in chosen:
            for seed in seeds:
                cfg = point_config(cell, point, base, seed)
                run_dir = run_folder(out / "runs", cfg)
                jobs.append((point, cell, Job(cfg, run_dir, out / JOBS_DIR / run_dir.name)))
    names = [j.name for _, _, j in jobs]
    if len(set(names)) != len(names):  # run names label every field a point sets; this guards that promise
        dup = next(n for n in names if names.count(n) > 1)
        raise StudyError(f"axis={axis!r}: two points share the run {dup}")
    return ScalingPlan(axis, preset, protocol, chosen, points, jobs)


# --------------------------------------------------------------------------------------------------
# Runs given with --runs
@dataclass(frozen=True)
class GivenRun:
    """A finished run of another directory (--runs), to count as a point or to check a point against."""

    folder: Path
    config: TrainConfig
    results: dict


def given_runs(run_dirs: list[str | Path]) -> list[GivenRun]:
    """The evaluated runs directly under each runs/ folder given (or under DIR/runs for a study directory)."""
    found = []
    for d in map(Path, run_dirs):
        parent = d / "runs" if (d / "runs").is_dir() else d
        if not parent.is_dir():
            raise StudyError(f"runs={str(d)!r}: not a directory; give a runs/ folder, e.g. results/curve/default/runs")
        for run in sorted(parent.iterdir()):
            if run.name.startswith(".") or not ((run / CONFIG).exists() and (run / RESULTS).exists()):
                continue
            contents = read_json(run / RESULTS, "results file")
            if evaluated(contents):
                found.append(GivenRun(run, read_run_config(run), check_eval(contents["eval"], run / RESULTS)))
    return found


def config_differences(mine: TrainConfig, theirs: TrainConfig) -> tuple[list[str], list[str]]:
    """(fields that make two configs different runs, execution fields that differ): each "field theirs -> mine"."""
    raw = [flat_fields(to_dict(c)) for c in (mine, theirs)]
    a, b = (same_paths(flat) for flat in raw)  # compared resolved, so 'data' and './data' are one folder
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    # written as each config spells it: resolved paths would put this machine's folders into committed reports
    lines = [f"{k} {raw[1].get(k)!r} there, {raw[0].get(k)!r} here" for k in keys]
    run = [line for k, line in zip(keys, lines) if k not in EXECUTION_FIELDS]
    return run, [line for k, line in zip(keys, lines) if k in EXECUTION_FIELDS]


def matching_given(cfg: TrainConfig, given: list[GivenRun]) -> tuple[GivenRun, list[str]] | None:
    """The given run that is cfg's run (equal but for execution fields), with those differences: the first one
    evaluated with P1 split by ball class if any is, else the first."""
    matches = []
    for g in given:
        run, execution = config_differences(cfg, g.config)
        if not run:
            matches.append((g, execution))
    return next((m for m in matches if m[0].results.get("P1_by_ball")), matches[0] if matches else None)


SAME_EVAL_EXCEPT = frozenset({"P1_by_ball", "eval_time_s", "test_dataset"})
"""Eval fields two evaluations of one checkpoint may differ in: the split (one may lack it), the time taken, and the
test set's generator fingerprint, which changes with any edit to the generator's code (the set's name, which holds
its sizes and seed, is part of the run's config)."""


def richer_evaluation(run_dir: Path, given: list[GivenRun], cfg: TrainConfig) -> GivenRun | None:
    """A given run to adopt again in place of run_dir's: when run_dir is an adopted copy evaluated without P1 split by
    ball class, and a given run of the same config has the split with every other eval number equal to the bit (one
    checkpoint, evaluated again), that run; else None. A run the study trained itself is never replaced."""
    if not (run_dir / ADOPTED).exists():
        return None
    mine = read_json(run_dir / RESULTS, "results file").get("eval", {})
    if mine.get("P1_by_ball"):
        return None
    match = matching_given(cfg, given)
    if match is None or not match[0].results.get("P1_by_ball"):
        return None
    theirs = match[0].results
    same = all(k in theirs and theirs[k] == v for k, v in mine.items() if k not in SAME_EVAL_EXCEPT)
    return match[0] if same else None


def adopt_given(job: Job, given: GivenRun, out: Path, replace: bool = False) -> bool:
    """Copy a given run into the study as job's run (under the job's lock, as adopt_runs does); False when another
    process holds the lock or made the run meanwhile. replace: job's run is an adopted copy to swap for this one."""
    job.job_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock = DirLock(job.job_dir, "adopting a run").acquire()
    except SimbError:
        return False
    try:
        if job.run_dir.exists() != replace:
            return False
        copy_run(given.folder, given.folder.parent.parent / JOBS_DIR / given.folder.name, job, out, replace)
        return True
    finally:
        lock.release()


# --------------------------------------------------------------------------------------------------
# Planning: what is left, and what it costs, without training or writing anything
def _checkpoint_step(run_dir: Path) -> int:
    """The step a killed or stopped run would resume from (0: no checkpoint)."""
    path = run_dir / "checkpoint.pt"
    if not path.exists():
        return 0
    try:
        return int(load_checkpoint(path)["step"])
    except StudyError:  # a damaged checkpoint: training says so in one line; the plan counts it from the start
        return 0


def _read_flop_cache(out: Path) -> None:
    """Load the study's FLOP cache, if it has one, into the counts _train_flops reads (read, never written: the plan
    leaves the study directory as it found it)."""
    if (out / FLOP_COUNTS).exists():
        _model_counts.update(read_json(out / FLOP_COUNTS, "FLOP counts"))


def _train_flops(cfg: TrainConfig) -> float:
    """Counted training FLOPs per sample of cfg's model (from the cache _read_flop_cache loaded, else counted)."""
    return model_counts(cfg, None)[1]


def plan_status(plan: ScalingPlan, out: str | Path, runs: list[str | Path] = (), reuse: bool = True) -> list[dict]:
    """Where each job of the plan stands (kind): finished; given (a --runs run that would be copied in); running
    elsewhere (another process holds its lock); resumable (a checkpoint, no results); to train. With the steps and
    counted FLOPs each has left."""
    out = Path(out)
    given = given_runs(runs) if reuse else []
    _read_flop_cache(out)
    rows = []
    for point, cell, job in plan.jobs:
        steps, kind, status, done = job.cfg.steps, "to train", "to train", 0
        if has_results(job.run_dir):
            kind, status, done = "finished", "finished", steps
        elif match := matching_given(job.cfg, given):
            kind, status, done = "given", f"given: {os.path.relpath(match[0].folder, out)}", steps
        else:
            done = min(_checkpoint_step(job.run_dir), steps)
            if is_locked(job.job_dir) or is_locked(job.run_dir):
                kind = status = "running elsewhere"
                status += f" (checkpoint at step {done})" if done else ""
            elif done:
                kind, status = "resumable", f"resumes from its step-{done} checkpoint"
        left = (steps - done) * job.cfg.batch_size
        rows.append({"point": point.label, "cell": cell.name, "seed": job.cfg.seed, "run": job.name, "kind": kind,
                     "status": status, "steps_left": steps - done,
                     "flops_left": left * _train_flops(job.cfg) if left else 0.0})
    return rows


def own_training_rate(out: Path) -> tuple[float | None, int]:
    """(counted training FLOP/s, runs) over the runs this study trained itself (copied-in runs ran elsewhere)."""
    work, wall, n = 0.0, 0.0, 0
    _read_flop_cache(out)
    for run in finished_runs(out) if (out / "runs").is_dir() else []:
        t = run.results.get("train_wall_time_s")
        if run.adopted_from or not t:
            continue
        work += run.config.steps * run.config.batch_size * _train_flops(run.config)
        wall, n = wall + t, n + 1
    return (work / wall if wall else None), n


RATE_MODELS = 3
"""How many models given_training_rate counts FLOPs of when none of the given runs' models is counted yet."""


def given_training_rate(runs: list[str | Path]) -> tuple[float | None, int]:
    """(counted training FLOP/s, runs) over the given runs that record their training time: those whose model a
    FLOP cache already counts (their scaling study's, or this process's), else those of the first RATE_MODELS
    models. Counting a model takes seconds, and the rate is the machine's: the 93 given runs of 22 models behind
    the width study's plan took minutes to count."""
    timed = [g for g in given_runs(runs) if g.results.get("train_wall_time_s")]
    for study in dict.fromkeys(g.folder.parent.parent for g in timed):
        _read_flop_cache(study)
    use = [g for g in timed if _counts_key(g.config) in _model_counts]
    if not use:
        first = list(dict.fromkeys(_counts_key(g.config) for g in timed))[:RATE_MODELS]
        use = [g for g in timed if _counts_key(g.config) in first]
    work = sum(g.config.steps * g.config.batch_size * _train_flops(g.config) for g in use)
    wall = sum(g.results["train_wall_time_s"] for g in use)
    return (work / wall if wall else None), len(use)


def plan_lines(plan: ScalingPlan, out: str | Path, rows: list[dict], runs: list[str | Path] = ()) -> list[str]:
    """The plan as printed by `simb scaling --plan`: one line a run in the order they would run, then the totals
    and, from the rate this study's own runs sustained (else the given runs'), the hours left (an estimate)."""
    out = Path(out)
    width = max(len(r["run"]) for r in rows)
    lines = [f"scaling {plan.axis} plan for {out} (protocol {plan.protocol}; runs in this order, one at a time):"]
    lines += [f"  {r['run']:<{width}}  {r['status']}" + (f", {r['steps_left']:,} steps left" if r["steps_left"] else "")
              for r in rows]
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["kind"]] = counts.get(r["kind"], 0) + 1
    left = [r for r in rows if r["steps_left"]]
    lines.append(f"{len(rows)} runs: " + ", ".join(f"{n} {k}" for k, n in counts.items())
                 + (f"; {sum(r['steps_left'] for r in left):,} steps left in {len(left)}" if left else "; nothing left"))
    rate, n = own_training_rate(out)
    whose = f"this study's {n} own run{'s' if n != 1 else ''}"
    if left and not rate:  # a study that has trained nothing yet: the runs it was given ran the same model
        rate, n = given_training_rate(runs)
        whose = f"the {n} given run{'s' if n != 1 else ''} with a training time"
    if left and rate:
        hours = sum(r["flops_left"] for r in left) / rate / 3600
        lines.append(f"about {hours:.1f} hours of training left, one run at a time, at the {rate / 1e9:.1f} GFLOP/s "
                     f"of counted work {whose} sustained (an estimate: evaluation, data and another machine's speed "
                     "not counted)")
    elif left:
        lines.append("no run trained here yet, and no given run with a training time: no measured rate to estimate "
                     "the time left from")
    return lines


# --------------------------------------------------------------------------------------------------
# Running
def run_scaling(plan: ScalingPlan, out: str | Path, runs: list[str | Path] = (), reuse: bool = True,
                executor=None, progress: bool = True, train: bool = True) -> StudySummary:
    """Train and evaluate every job of the plan that has no results yet, point by point (ascending cost), rebuilding
    the report after each point. A job whose run is given under `runs` (same config but for execution fields) is
    copied in instead of trained when reuse is set; without reuse it is trained and the report compares the two.
    train False: only copy the given runs in, and report (the jobs left are not run)."""
    t0 = time.perf_counter()
    executor = executor or LocalExecutor()
    out = Path(out)
    executor.check([j.cfg for _, _, j in plan.jobs])
    given = given_runs(runs)
    out.mkdir(parents=True, exist_ok=True)
    outcomes = []
    report = None
    session, started = ExitStack(), []

    def start() -> None:  # the executor's session (a Ray instance) starts with the first job to run, once
        if not started:
            session.enter_context(executor.session(progress))
            started.append(True)

    with session:
        for point in plan.points:
            outcomes += _run_point(plan, point, out, given, reuse, executor if train else None, progress, start)
            report = write_scaling_report(plan.axis, out, plan.cells, runs)
    return StudySummary(plan.axis, report or write_scaling_report(plan.axis, out, plan.cells, runs), executor.name,
                        outcomes, time.perf_counter() - t0, kind="scaling")


def _run_point(plan: ScalingPlan, point: Point, out: Path, given: list[GivenRun], reuse: bool, executor,
               progress: bool, start) -> list[Outcome]:
    """One point's jobs: those finished are skipped, those given (with reuse) copied in, the rest run (start():
    the executor's session, before the first; executor None: not run)."""
    outcomes, left = [], []
    for _, _, job in (t for t in plan.jobs if t[0] == point):
        if has_results(job.run_dir):
            richer = richer_evaluation(job.run_dir, given, job.cfg) if reuse else None
            if richer and adopt_given(job, richer, out, replace=True):  # the same numbers, plus the split by ball
                outcomes.append(Outcome(job.name, "adopted", os.path.relpath(richer.folder, out)))
            else:
                outcomes.append(Outcome(job.name, "done before"))
            continue
        match = matching_given(job.cfg, given) if reuse else None
        if match and adopt_given(job, match[0], out):
            outcomes.append(Outcome(job.name, "adopted", os.path.relpath(match[0].folder, out)))
            continue
        left.append(job)
    if left and executor is not None:
        ensure_datasets([j.cfg for j in left], progress)
        start()
        outcomes += executor.run(left, progress, f"scaling {plan.axis} {point.label}")
    return outcomes


# --------------------------------------------------------------------------------------------------
# Collecting
def point_key(axis: str, cfg: TrainConfig) -> tuple:
    """What tells a run's point apart on any axis: steps, scenes, widths (and batch, for the samples seen)."""
    m = cfg.model
    return (cfg.steps, cfg.batch_size, "env" if cfg.source == "env" else cfg.train_videos,
            *(getattr(m, k) for k in WIDTH_FIELDS), m.feature_channels, m.state_channels, m.hourglass_depth)


def point_label(axis: str, cfg: TrainConfig) -> str:
    if axis == "samples":
        return str(cfg.steps)
    if axis == "scenes":
        return "env" if cfg.source == "env" else str(cfg.train_videos)
    return f"{cfg.model.stem_channels / ModelConfig.stem_channels:g}"


_model_counts: dict[str, list] = {}
"""This process's counts by model (model_counts)."""
FLOP_COUNTS = "flop_counts.json"
"""In a scaling study's directory: the counts its reports measured, by model (counting one takes seconds)."""


def _counts_key(cfg: TrainConfig) -> str:
    """model_counts' key of a run: its model and window lengths."""
    model = {k: v for k, v in to_dict(cfg.model).items() if k != "seed"}  # the seed changes weights, not sizes
    return json.dumps([model, cfg.t_pred, cfg.eval_t_pred], sort_keys=True)


def model_counts(cfg: TrainConfig, cache: Path | None = None) -> tuple[int, float, float]:
    """(parameters, counted training FLOPs per sample, counted FLOPs per evaluation window) of a run's model,
    measured once per model and window lengths, in this process and, with cache (a JSON file), across processes."""
    key = _counts_key(cfg)
    if key not in _model_counts and cache is not None and cache.exists():
        _model_counts.update(read_json(cache, "FLOP counts"))
    if key not in _model_counts:
        _model_counts[key] = [parameter_count(cfg), train_sample_flops(cfg), float(eval_window_flops(cfg))]
    if cache is not None and (not cache.exists() or key not in read_json(cache, "FLOP counts")):
        known = read_json(cache, "FLOP counts") if cache.exists() else {}
        atomic_write_text(cache, json.dumps({**known, key: _model_counts[key]}, indent=0))
    params, train_flops, window_flops = _model_counts[key]
    return int(params), float(train_flops), float(window_flops)


def resource(axis: str, cfg: TrainConfig, cache: Path | None = None) -> float:
    """A point's N on its axis: samples seen (steps x batch); distinct training scenes (videos, or for live scenes
    one per window: steps x batch); parameters."""
    if axis == "samples":
        return float(cfg.steps * cfg.batch_size)
    if axis == "scenes":
        return float(cfg.steps * cfg.batch_size if cfg.source == "env" else cfg.train_videos)
    return float(model_counts(cfg, cache)[0])


def by_ball_means(evals: list[dict]) -> dict | None:
    """Mean over the seeds of each ball class's P1, its constant's and their ratio (None: no split evaluated)."""
    split = [r["P1_by_ball"] for r in evals if r.get("P1_by_ball") and verdict_of(r) != "eval overflow"]
    if not split:
        return None
    out = {}
    for name in BALL_CLASSES:
        have = [s[name] for s in split if s[name]["P1"] is not None]
        out[name] = {"share": statistics.fmean(s[name]["share"] for s in split),
                     "P1": statistics.fmean(c["P1"] for c in have) if have else None,
                     "P1_constant": statistics.fmean(c["P1_constant"] for c in have) if have else None,
                     "ratio_by_seed": [c["P1"] / c["P1_constant"] for c in have]}
    return out


def scaling_rows(axis: str, cells: list[Cell], runs: list[FinishedRun], out: Path) -> list[dict]:
    """One row per (cell, point) with finished runs, cells in order and points by N: seeds, P1 and P2 (mean, std,
    each seed), verdicts, the constant predictor, and per axis its N (plus parameters and FLOPs per sample)."""
    rows = []
    for cell in cells:
        groups: dict[tuple, list[FinishedRun]] = {}
        for run in runs:
            if cell.matches(run.config):
                groups.setdefault(point_key(axis, run.config), []).append(run)
        cell_rows = []
        for mine in groups.values():
            mine.sort(key=lambda r: r.config.seed)
            seeds = [r.config.seed for r in mine]
            if len(set(seeds)) != len(seeds):
                twice = next(s for s in seeds if seeds.count(s) > 1)
                raise StudyError(f"out={str(out)!r}: cell {cell.name} has several runs of seed {twice} at one point "
                                 f"({', '.join(r.folder for r in mine if r.config.seed == twice)})")
            cfg = mine[0].config
            params, train_flops, _ = model_counts(cfg, out / FLOP_COUNTS)
            row = {"cell": cell.name, "point": point_label(axis, cfg), "N": resource(axis, cfg, out / FLOP_COUNTS),
                   "steps": cfg.steps, "batch_size": cfg.batch_size, "samples": cfg.steps * cfg.batch_size, "source": cfg.source,
                   "train_videos": cfg.train_videos, "stem_channels": cfg.model.stem_channels,
                   "hourglass_planes": cfg.model.hourglass_planes, "parameters": params,
                   "train_flops_per_sample": train_flops, "protocol": cfg.protocol, "preset": cfg.preset,
                   "runs": [r.folder for r in mine], "adopted_from": [r.adopted_from for r in mine],
                   "train_wall_time_s": [r.results.get("train_wall_time_s") for r in mine],
                   **summarise_seeds(seeds, [r.results for r in mine])}
            split = by_ball_means([r.results for r in mine])
            if split:
                row["P1_by_ball"] = split
            cell_rows.append(row)
        cell_rows.sort(key=lambda r: r["N"])
        ns = [r["N"] for r in cell_rows]
        if len(set(ns)) != len(ns):
            n = next(v for v in ns if ns.count(v) > 1)
            clash = [r["runs"][0] for r in cell_rows if r["N"] == n]
            raise StudyError(f"out={str(out)!r}: cell {cell.name} has runs that differ beyond the {axis} axis at one "
                             f"N ({', '.join(clash)}); keep one scaling axis per study directory")
        rows += cell_rows
    protocols = sorted({r["protocol"] for r in rows})
    if len(protocols) > 1:
        raise StudyError(f"out={str(out)!r}: runs of several protocols ({', '.join(protocols)}); keep one protocol "
                         f"per scaling study directory")
    return rows


def readings(row: dict) -> list[float]:
    """The row's P1 over the seeds whose evaluation did not overflow."""
    return [p for s, p in zip(row["seeds"], row["P1_by_seed"]) if s in row["read_seeds"] and p is not None]


def scaling_fits(axis: str, rows: list[dict], cells: list[Cell]) -> dict[str, dict]:
    """Per cell: its fit over its points (None below three points), against its own verdict line."""
    fits = {}
    for cell in cells:
        mine = [r for r in rows if r["cell"] == cell.name]
        if not mine:
            continue
        line = 0.9 * statistics.fmean(r["P1_constant"] for r in mine)
        target = TARGET_SAMPLES if axis == "samples" else None
        report = fit_points([(r["N"], readings(r)) for r in mine], verdict_line=line, target=target)
        fits[cell.name] = {"verdict_line": line, **(report.as_dict() if report else {"fit": None})}
    return fits


def provenance_differences(mine: Path, theirs: Path) -> list[str]:
    """The code commit and CPU each run's config.json records, where they differ ("code 7a612f6 there, 7223b54 here"):
    what float rounding, and so a native-numerics P1, can depend on beside the config."""
    a, b = (read_json(run / CONFIG, "run config") for run in (mine, theirs))
    lines = []
    if a.get("git_commit") != b.get("git_commit"):
        lines.append(f"code {str(b.get('git_commit'))[:7]} there, {str(a.get('git_commit'))[:7]} here")
    cpu_a, cpu_b = ((c.get("machine") or {}).get("cpu") for c in (a, b))
    if cpu_a != cpu_b:
        lines.append(f"CPU {cpu_b!r} there, {cpu_a!r} here")
    return lines


def reproducibility(rows: list[dict], out: Path, runs: list[str | Path]) -> list[dict]:
    """Each run this study trained itself that a run given with --runs repeats (same config but execution fields):
    its P1, the given run's P1 and the difference."""
    given = given_runs(runs) if runs else []
    checks = []
    for run in finished_runs(out) if given else []:
        if run.adopted_from:
            continue
        match = matching_given(run.config, given)
        if match:
            g, execution = match
            checks.append({"run": run.folder, "seed": run.config.seed, "steps": run.config.steps,
                           "P1": run.results["P1"], "given": os.path.relpath(g.folder, out),
                           "given_P1": g.results["P1"], "difference": run.results["P1"] - g.results["P1"],
                           "execution_differences": execution + provenance_differences(out / "runs" / run.folder,
                                                                                       g.folder)})
    return checks


# --------------------------------------------------------------------------------------------------
# Cost at paper scale
def paper_scale_cost(axis: str, cells: list[Cell], seeds: list[int], base: dict | None = None,
                     tflops: float = ASSUMED_GPU_TFLOPS, cache: Path | None = None) -> dict:
    """An ESTIMATE of the same study at the paper protocol (its default points, these cells and seeds): counted FLOPs
    of training (steps x batch x FLOPs per sample) and evaluation (test windows x FLOPs per window), over an assumed
    GPU rate. Counted FLOPs leave out norms, RoIAlign and Adam, and data generation is not included: a lower bound."""
    base = {k: v for k, v in (base or {}).items() if k not in ("protocol", "steps", "device")} | {"protocol": "paper"}
    plan = scaling_plan(axis, Path("unused"), seeds, base, [c.name for c in cells])
    total, per_point = 0.0, {}
    for point, _, job in plan.jobs:
        cfg = job.cfg
        _, train_flops, window_flops = model_counts(cfg, cache)
        flops = cfg.steps * cfg.batch_size * train_flops + eval_windows(cfg) * window_flops
        per_point[point.label] = per_point.get(point.label, 0.0) + flops
        total += flops
    return {"protocol": "paper", "points": [p.label for p in plan.points], "runs": len(plan.jobs),
            "counted_flops": total, "flops_by_point": per_point, "assumed_gpu_tflops": tflops,
            "gpu_hours": total / (tflops * 1e12) / 3600, "estimate": True}


def measured_cpu_rate(rows: list[dict]) -> float | None:
    """Counted training FLOP/s the finished runs sustained (their samples x FLOPs per sample over their training
    wall time), or None without timed runs."""
    work, wall = 0.0, 0.0
    for r in rows:
        for t in r["train_wall_time_s"]:
            if t:
                work += r["samples"] * r["train_flops_per_sample"]
                wall += t
    return work / wall if wall else None


def cost_lines(cost: dict, cpu_rate: float | None) -> list[str]:
    """The report's paper-scale estimate, labelled as one."""
    lines = ["## Paper-scale cost (an estimate, not a measurement)", "",
             f"The same study at `--protocol paper --device cuda` (points {', '.join(cost['points'])}; batch 200, "
             f"1,000 test videos at window stride 1; {cost['runs']} runs) does {cost['counted_flops'] / 1e15:.1f} "
             f"PFLOP of counted work (convolutions and matrix products of training and evaluation, from the measured "
             f"FLOPs per sample; norms, RoIAlign, Adam and data generation not counted). At an assumed "
             f"{cost['assumed_gpu_tflops']:g} TFLOP/s sustained on one GPU (an assumption, ~30 % of an H100's dense "
             f"float32 peak) that is about {cost['gpu_hours']:.1f} GPU-hours."]
    if cpu_rate:
        lines.append(f"This study's own runs sustained {cpu_rate / 1e9:.1f} GFLOP/s of counted training work on their "
                     f"CPU: the paper-scale work would take {cost['counted_flops'] / cpu_rate / 86400:.0f} days there.")
    return lines + [""]


# --------------------------------------------------------------------------------------------------
# Report
def _interval(d: dict | None, digits: int = 1) -> str:
    if not d:
        return "–"
    return f"{d['median']:.{digits}f} [{d['lo']:.{digits}f}, {d['hi']:.{digits}f}]"


def _n_text(axis: str, n: float) -> str:
    return f"{n / 1e6:.2f} M" if n >= 1e6 else f"{n:,.0f}"


N_WORDS = {"samples": "samples seen (steps x batch)",
           "scenes": "distinct training scenes (videos; live scenes: one per window, steps x batch)",
           "width": "parameters"}


def fit_lines(axis: str, cell: str, fit: dict) -> list[str]:
    """The report's lines on one cell's fit: what it says, and what it cannot."""
    if fit.get("fit", True) is None:
        return [f"- **{cell}**: fewer than three points with readings: no fit yet."]
    # a fit that cannot carry its floor does not quote it: the flags below say why instead
    floor = (f"floor c {_interval(fit['c_interval'])} (fit {fit['c']:.1f})" if fit["quotable"] else
             "floor c not quoted (see below)")
    text = (f"- **{cell}**: {floor}, exponent b "
            f"{_interval(fit['b_interval'], 2)} (fit {fit['b']:.2f}); {fit['n_points']} points, "
            f"{fit['n_readings']} readings over {fit['fitted_decades']:.2f} decades of N; point means "
            f"{100 * fit['relative_rms']:.1f} % (rms) from the fit; {fit['resamples']} resamples "
            f"({fit['skipped_resamples']} with fewer than three distinct points left out).")
    if fit["target"] is not None:
        p = fit["P1_target"]
        where = (f"P1 at {fit['target'] / 1e6:g} M samples ({fit['extrapolated_decades']:.2f} decades past the last "
                 f"point)")
        if fit["quotable"]:
            side = "learns" if p["hi"] < fit["verdict_line"] else "fails"
            text += f" {where}: {_interval(p)} (fit {p['fit']:.1f}); verdict line {fit['verdict_line']:.1f}: {side}."
        else:
            text += f" {where}: not quoted (see below)."
    if fit["flags"]:
        text += " **Cannot carry:** " + "; ".join(fit["flags"]) + "."
    return [text]


def table_lines(axis: str, rows: list[dict]) -> list[str]:
    head = ["cell", "point", "N", "seeds", "P1 mean ± std", "P1 by seed", "verdicts", "P1 / constant", "P2"]
    if axis == "width":
        head += ["parameters", "GFLOP / sample"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in rows:
        by_seed = ", ".join(f"s{s} {p:.1f}" if p is not None else f"s{s} –" for s, p in zip(r["seeds"], r["P1_by_seed"]))
        cells = [r["cell"], r["point"], _n_text(axis, r["N"]), str(len(r["seeds"])),
                 f"{r['P1']:.1f} ± {r['P1_std']:.1f}" if r["P1"] is not None else "–", by_seed,
                 ", ".join(r["verdicts"]), f"{r['P1'] / r['P1_constant']:.2f}" if r["P1"] is not None else "–",
                 f"{r['P2']:.1f}" if r["P2"] is not None else "–"]
        if axis == "width":
            cells += [f"{r['parameters']:,}", f"{r['train_flops_per_sample'] / 1e9:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def by_ball_table(rows: list[dict]) -> list[str]:
    """Per (cell, point) of a split evaluation: each ball class's P1 over its constant's (mean over seeds)."""
    split = [r for r in rows if r.get("P1_by_ball")]
    if not split:
        return []
    lines = ["## P1 by ball class (steps 1-20), mean over seeds", "",
             "Each class's P1 as a fraction of the constant predictor's on the same balls (E4's split: *contact* "
             "balls touch a wall or the bar in steps 1-20), each seed's ratio in brackets, and the class's share of "
             "(window, ball) pairs. Where the model uses the context shows in *contact*.", "",
             "| cell | point | " + " | ".join(BALL_CLASSES) + " |", "|---" * (len(BALL_CLASSES) + 2) + "|"]
    for r in split:
        parts = []
        for name in BALL_CLASSES:
            c = r["P1_by_ball"][name]
            if c["P1"] is None:
                parts.append("– (0 %)")
                continue
            seeds = ", ".join(f"{x:.2f}" for x in c["ratio_by_seed"])
            parts.append(f"{c['P1'] / c['P1_constant']:.2f} ({seeds}; {100 * c['share']:.0f} %)")
        lines.append(f"| {r['cell']} | {r['point']} | " + " | ".join(parts) + " |")
    return lines + [""]


def write_scaling_report(axis: str, out: str | Path, cells: list[Cell] | None = None,
                         runs: list[str | Path] = (), seeds_for_cost: list[int] | None = None) -> Path:
    """report.md, summary.json (every point, fit, check and the paper-scale estimate) and the axis's PNG, from the
    finished runs under out/runs: the cells given and every other cell of the preset that has runs there (a call
    that trains or adopts one cell rewrites the whole study's report, not that cell's alone)."""
    out = Path(out)
    if axis not in AXES:
        raise StudyError(f"axis={axis!r}: not one of {', '.join(AXES)}")
    if not out.is_dir():
        raise StudyError(f"out={str(out)!r}: {'is not a directory' if out.exists() else 'no such directory'}: no "
                         f"scaling study there to report on (run it first, or give the --out it wrote)")
    runs_found = finished_runs(out)
    named = {c.name: c for c in cells or []}
    presets = sorted({r.config.preset for r in runs_found} | {c.overrides["preset"] for c in named.values()}) or ["simb"]
    known = [c for p in presets for c in scaling_cells(p)]
    cells = [c for c in known if c.name in named or any(c.matches(r.config) for r in runs_found)] + \
        [c for name, c in named.items() if name not in {k.name for k in known}]  # in the preset's order
    rows = scaling_rows(axis, cells, runs_found, out)
    fits = scaling_fits(axis, rows, cells)
    checks = reproducibility(rows, out, runs)
    seeds = sorted({s for r in rows for s in r["seeds"]})
    with_rows = [c for c in cells if any(r["cell"] == c.name for r in rows)]
    cost = paper_scale_cost(axis, with_rows, seeds_for_cost or seeds or [0],
                            {"preset": with_rows[0].overrides["preset"]}, cache=out / FLOP_COUNTS) if with_rows else None
    cpu_rate = measured_cpu_rate(rows)
    summary = {"axis": axis, "N": N_WORDS[axis], "target": TARGET_SAMPLES if axis == "samples" else None,
               "protocol": rows[0]["protocol"] if rows else None, "cells": [c.name for c in cells],
               "points": rows, "fits": fits, "reproducibility": checks,
               # relative to out, so the report can be rebuilt from a clone (tests/test_results_tree.py does)
               "given_runs": [os.path.relpath(Path(r).resolve(), out.resolve()) for r in runs],
               "paper_scale_cost": cost,
               "measured_cpu_flops_per_s": cpu_rate, "written": time.strftime("%Y-%m-%d %H:%M")}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    plot = scaling_plot(axis, rows, fits, out / f"scaling_{axis}_P1.png", N_WORDS[axis],
                        TARGET_SAMPLES if axis == "samples" else None)
    protocol = summary["protocol"] or "none yet"
    lines = [f"# Scaling study: P1 against {N_WORDS[axis]}", "",
             f"Written {summary['written']}; protocol {protocol}, seeds {seeds or 'none yet'}. Each point is a run "
             f"of its own whose config is the protocol's with only the axis changed"
             + {"samples": " (`steps`: warm-up, cosine decay and tau ramp follow each run's own length, so each point "
                           "is a run trained for exactly that budget).",
                "scenes": " (`train_videos`, or `source=env`: live scenes, every window from a new scene); the test "
                          "windows are the same for every point.",
                "width": " (the backbone's `stem_channels` and `hourglass_planes` times the factor; the interaction "
                         "network as published)."}[axis],
             "P1 and P2: 1000 x squared centre error over predicted steps 1-20 and 21-40. A run *fails* when its P1 "
             "stays above 90 % of the constant (mean-centre) predictor's (the verdict line). Verdicts: "
             + "; ".join(f"*{k}*: {v}" for k, v in VERDICTS.items()) + ".", ""]
    if rows:
        constants = sorted({round(r["P1_constant"], 1) for r in rows})
        lines += [f"Constant predictor P1: {', '.join(f'{c:.1f}' for c in constants)}; verdict line "
                  f"{', '.join(f'{0.9 * c:.1f}' for c in constants)}.", ""]
    adopted = sorted({a for r in rows for a in r["adopted_from"] if a})
    if adopted:
        lines += [f"Points copied in from runs given with --runs (same config but where they ran; not retrained, so "
                  f"they check nothing: `--no-reuse-runs` trains such a point here and compares the two): "
                  f"{', '.join(adopted)}.", ""]
    lines += ["## Points", "", *(table_lines(axis, rows) if rows else ["No finished runs yet."]), ""]
    lines += by_ball_table(rows)
    lines += ["## Fits: P1(N) = c + a N^(-b), c >= 0, b > 0", "",
              f"Least squares on P1 over every (seed, point) reading, N = {N_WORDS[axis]}. Intervals: median "
              f"[5th, 95th percentile] of a bootstrap over the points and, within each, its seeds (seeded). The "
              f"extrapolated P1 is not quoted where the fit is poor, has too few points, or its interval spans the "
              f"verdict line.", ""]
    lines += [line for name, fit in fits.items() for line in fit_lines(axis, name, fit)] or ["No cell has points yet."]
    lines += [""]
    if checks:
        lines += ["## Reproducibility: points against the same runs given with --runs", "",
                  "| run | P1 here | given run | its P1 | difference | where they ran differently |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {c['run']} | {c['P1']:.3f} | {c['given']} | {c['given_P1']:.3f} | {c['difference']:+.3f} | "
                  f"{'; '.join(c['execution_differences']) or 'nowhere'} |" for c in checks]
        lines += [""]
    if cost:
        lines += cost_lines(cost, cpu_rate)
    if plot:
        lines += [f"![scaling {axis}]({plot.name})", ""]
    split = [(cell_words(r["cell"], "\n") + f"\n{r['point']}", r["P1_by_ball"]) for r in rows if r.get("P1_by_ball")]
    ball_png = by_ball_plot([(label, {k: {key: v[key] for key in ("share", "P1", "P1_constant")}
                                      for k, v in by.items()}) for label, by in split],
                            out / f"scaling_{axis}_P1_by_ball.png", f"scaling {axis}")
    if ball_png:
        lines += [f"![P1 by ball class]({ball_png.name})", ""]
    if axis == "samples":  # the other axes' N (videos, parameters) has live scenes or widths a line would mislead on
        curve_png = by_ball_curve(rows, out / f"scaling_{axis}_P1_by_ball_curve.png", N_WORDS[axis],
                                  f"{out.parent.name}/{out.name}")
        if curve_png:
            lines += [f"![P1 by ball class against {N_WORDS[axis]}]({curve_png.name})", ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))
    return report

