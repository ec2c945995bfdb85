"""The position-encoding study (E1-E5 of study-protocol.md): cells of runs, trained resumably, and their report."""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from envs.atomic_files import atomic_write_text
from envs.dir_lock import LOCK_FILE, DirLock
from kernels.simb_errors import SimbError

from .cli_choices import EXPERIMENTS
from .contacts import BALL_CLASSES
from .errors import StudyError
from .evaluate import VERDICTS, nonfinite_grad_steps
from .model_config import HOURGLASS_INPUTS, PADDING_MODES
from .plots import by_ball_plot, study_plot
from .run_config import LOCATION_FIELDS, TrainConfig, resolve_config, to_dict
from .run_dir import CONFIG, RESULTS, config_of, read_json, read_run_config, run_folder
from .study_executors import (JOBS_DIR, STATUSES, TASK_LOG, Job, LocalExecutor, Outcome, ensure_datasets, evaluated,
                              has_results)
from .study_tables import constant_by_dataset, table_markdown

CONTEXT_PRESETS = ("simb-border", "simb-split")


@dataclass(frozen=True)
class Cell:
    """One configuration of the study, trained once per seed."""

    name: str
    """Short label used by --cells and the report (preset and knobs; run directories add norm, protocol, seed)."""
    overrides: dict = field(hash=False)
    """resolve_config overrides (model knobs under "model")."""
    row: str = ""
    """Table row label."""
    col: str = ""
    """Table column label."""

    def config(self, base_overrides: dict, seed: int) -> TrainConfig:
        """The cell's run config for one seed: base overrides (protocol, ...) beside the cell's own knobs.

        A base override of a field the cell sets (its knobs, its preset, the seed) would be silently replaced, so it
        is refused instead."""
        own = {k for k in self.overrides if k != "model"} | {"seed"}
        clash = sorted(own & set(base_overrides)) + sorted(set(self.overrides.get("model", {})) & set(base_overrides.get("model", {})))
        if clash:
            raise StudyError(f"{clash[0]}={(base_overrides.get(clash[0], base_overrides.get('model', {}).get(clash[0])))!r}: "
                             f"set by the study's cells (and seeds), so it cannot be given for the whole study")
        model = {**base_overrides.get("model", {}), **self.overrides.get("model", {})}
        return resolve_config({**base_overrides, **self.overrides, "seed": seed, "model": model})

    def matches(self, cfg: TrainConfig) -> bool:
        """Whether a run's config is this cell (whatever its seed and protocol)."""
        if any(getattr(cfg, k) != v for k, v in self.overrides.items() if k != "model"):
            return False
        return all(getattr(cfg.model, k) == v for k, v in self.overrides.get("model", {}).items())


def make_cell(preset: str, hourglass_input: str, padding_mode: str, bias: bool = True, padding_size: int = 1,
          row: str | None = None, col: str | None = None) -> Cell:
    name = f"{preset}-{hourglass_input}-{padding_mode}-p{padding_size}-{'bias' if bias else 'nobias'}"
    model = dict(hourglass_input=hourglass_input, padding_mode=padding_mode, hourglass_bias=bias,
                 padding_size=padding_size)
    return Cell(name, {"preset": preset, "model": model}, row or hourglass_input, col or padding_mode)


def experiment_cells(experiment: str) -> list[Cell]:
    """The cells of one experiment."""
    if experiment == "E1":
        return [make_cell("simb", i, m, True) for i in HOURGLASS_INPUTS for m in PADDING_MODES]
    if experiment == "E2":
        return [make_cell("simb", i, m, False) for i in HOURGLASS_INPUTS for m in PADDING_MODES]
    if experiment == "E3":
        return [make_cell("simb", "fixed_random", m, True, p, row=m, col=f"p={p}") for m in PADDING_MODES for p in (1, 2, 3, 4)]
    if experiment == "E4":
        return [make_cell(s, i, "zeros", True, row=s, col=i) for s in CONTEXT_PRESETS for i in ("visual", "zeros", "fixed_random")]
    if experiment == "E5":
        return [make_cell(s, "fixed_random", m, True, row=s, col=m) for s in CONTEXT_PRESETS for m in PADDING_MODES]
    raise StudyError(f"experiment={experiment!r}: not one of {', '.join(EXPERIMENTS)}")


def select_cells(experiment: str, names: list[str] | None) -> list[Cell]:
    cells = experiment_cells(experiment)
    if names:
        unknown = sorted(set(names) - {c.name for c in cells})
        if unknown:
            raise StudyError(f"cells={unknown}: not in {experiment} (its cells: {', '.join(c.name for c in cells)})")
        cells = [c for c in cells if c.name in names]
    return cells


@dataclass
class StudySummary:
    """What one `run_study` call did: the report it wrote and each run's outcome."""

    experiment: str
    report: Path
    executor: str
    outcomes: list[Outcome]
    wall_s: float
    kind: str = "study"
    """What ran: "study" (experiment: E1-E5) or "scaling" (experiment: the axis)."""

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def exit_status(self) -> int:
        """0 when no run failed, else the first failure's (2 bad input, 3 a non-finite stop, 1 anything else)."""
        return (self.failed[0].exit_status or 1) if self.failed else 0

    def line(self) -> str:
        """One line: how many runs were trained, found done, left to another process, failed (and any other outcome,
        e.g. a scaling study's runs adopted from --runs)."""
        others = dict.fromkeys(o.status for o in self.outcomes if o.status not in STATUSES)
        counts = ", ".join(f"{self.count(s)} {s}" for s in (*STATUSES, *others))
        text = f"{self.kind} {self.experiment} ({self.executor}): {len(self.outcomes)} runs in {self.wall_s:.0f} s: {counts}"
        if self.count("running elsewhere"):
            text += " (those join the report once they finish: rerun, or --report-only)"
        return text

    def details(self) -> list[str]:
        """One line per run that is running elsewhere or failed, with what its job said."""
        jobs = self.report.parent / JOBS_DIR
        return [f"{o.status}: {o.run}: {o.message} (log: {jobs / o.run / TASK_LOG})" for o in self.outcomes
                if o.status in ("running elsewhere", "failed")]


def study_jobs(experiment: str, out: str | Path, seeds: list[int], base_overrides: dict,
               cells: list[str] | None = None) -> tuple[list[Cell], list[Job]]:
    """The study's cells and one job per (cell, seed), every config checked before any run."""
    out = Path(out)
    todo = select_cells(experiment, cells)
    jobs = []
    for c in todo:
        for s in seeds:
            cfg = c.config(base_overrides, s)
            run_dir = run_folder(out / "runs", cfg)  # a run named the legacy way is resumed there, not trained again
            jobs.append(Job(cfg, run_dir, out / JOBS_DIR / run_dir.name))
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise StudyError(f"seeds={seeds}: run {dup} comes twice (give each seed once)")
    return todo, jobs


def run_study_jobs(experiment: str, out: str | Path, seeds: list[int], base_overrides: dict, progress: bool = True,
                   cells: list[str] | None = None, executor=None) -> StudySummary:
    """Train and evaluate every (cell, seed) that has no results yet with the executor (default: one after another
    in this process), then write the report. A run another process is working on is skipped, a failed run reported;
    neither stops the others."""
    t0 = time.perf_counter()
    executor = executor or LocalExecutor()
    out = Path(out)
    todo, jobs = study_jobs(experiment, out, seeds, executor.config_overrides(base_overrides), cells)
    executor.check([j.cfg for j in jobs])
    out.mkdir(parents=True, exist_ok=True)
    done = [Outcome(j.name, "done before") for j in jobs if has_results(j.run_dir)]
    left = [j for j in jobs if j.name not in {o.run for o in done}]
    if left:  # nothing to run starts nothing (no Ray instance, no dataset check)
        ensure_datasets([j.cfg for j in left], progress)
        done += executor.run(left, progress, f"study {experiment}")
    ran = {o.run: o for o in done}
    report = write_report(experiment, out, cells=todo)
    return StudySummary(experiment, report, executor.name, [ran[j.name] for j in jobs], time.perf_counter() - t0)


def run_study(experiment: str, out: str | Path, seeds: list[int], base_overrides: dict, progress: bool = True,
              cells: list[str] | None = None, executor=None) -> Path:
    """run_study_jobs, returning the report; raises StudyError (after writing the report) when a run failed."""
    summary = run_study_jobs(experiment, out, seeds, base_overrides, progress, cells, executor)
    if summary.failed:
        raise StudyError(f"{summary.line()}; {'; '.join(summary.details())}", exit_status=summary.exit_status)
    return summary.report


ADOPTED = "adopted.json"
"""In a run copied from another study: where it was trained (a path relative to the study directory)."""


def flat_fields(d: dict, prefix: str = "") -> dict:
    """{'model': {'padding_mode': 'zeros'}} -> {'model.padding_mode': 'zeros'}: names a differing field in full."""
    flat = {}
    for key, value in d.items():
        flat.update(flat_fields(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key: value})
    return flat


def same_paths(flat: dict) -> dict:
    """flat with each data location as the folder it names, from the current directory: two spellings of one folder
    (relative and absolute, or through a link) are one run."""
    return {k: os.path.realpath(v) if k in LOCATION_FIELDS and isinstance(v, str) else v for k, v in flat.items()}


def adopt_runs(experiment: str, out: str | Path, seeds: list[int], base_overrides: dict, source: str | Path,
               cells: list[str] | None = None) -> tuple[list[str], list[str]]:
    """Copy into out/runs each finished run of another study directory that is exactly a run this study would train
    (its config equal field for field: cell, seed, protocol, every setting), so a cell two experiments share trains
    once (E3's p = 1 row is E1's fixed_random row). A copy is whole (config, metrics, results, checkpoint, job log)
    with adopted.json saying where it came from; a run this study has, finished or not, is left alone. Each copy is
    made under the run's job lock, the one a study process holds while it trains the run, so two adopters, or an
    adopter and a study training that run, never write one run folder at once.

    Returns (adopted run names, one line per same-named source run not adopted: "<run>: <why>")."""
    out, source = Path(out), Path(source)
    if not (source / "runs").is_dir():
        raise StudyError(f"adopt_from={str(source)!r}: has no runs/ folder; give another study's directory, e.g. "
                         f"results/E1/default")
    if out.exists() and source.resolve() == out.resolve():
        raise StudyError(f"adopt_from={str(source)!r}: is the study's own directory (out)")
    _, jobs = study_jobs(experiment, out, seeds, base_overrides, cells)
    adopted, skipped = [], []
    for job in jobs:
        theirs = run_folder(source / "runs", job.cfg)
        if job.run_dir.exists() or not has_results(theirs):
            continue
        mine_fields, their_fields = (same_paths(flat_fields(to_dict(c))) for c in (job.cfg, read_run_config(theirs)))
        fields = sorted(k for k in mine_fields.keys() | their_fields.keys() if mine_fields.get(k) != their_fields.get(k))
        if fields:  # e.g. another --data-root or --threads: not the run this study would train
            skipped.append(f"{job.name}: its config differs: " + ", ".join(
                f"{k} {their_fields.get(k)!r} there, {mine_fields.get(k)!r} here" for k in fields))
            continue
        job.job_dir.mkdir(parents=True, exist_ok=True)
        try:
            lock = DirLock(job.job_dir, "adopting a run").acquire()
        except SimbError as e:
            skipped.append(f"{job.name}: {e}")
            continue
        try:
            if job.run_dir.exists():  # trained or adopted by another process since the check above
                continue
            copy_run(theirs, source / JOBS_DIR / theirs.name, job, out)
        finally:
            lock.release()
        adopted.append(job.name)
    return adopted, skipped


NOT_COPIED = shutil.ignore_patterns(LOCK_FILE, "*.tmp")
"""What an adopted run's copy leaves out: the source's lock file (the copy has its own) and half-written temporaries."""


def copy_run(theirs: Path, their_job: Path, job: Job, out: Path, replace: bool = False) -> None:
    """Copy one finished run (and its job log) into job.run_dir; called holding the run's job lock. replace: job.run_dir
    is an adopted copy (simb's own), swapped for the new one."""
    # Copied under a hidden name, then renamed: a kill mid-copy leaves no half run that would read as finished. The
    # job lock makes the names this process's alone, so staging folders found here are a killed adopter's: removed.
    staging = job.run_dir.parent / f".adopting-{job.name}"  # finished_runs skips hidden folders
    replaced = job.run_dir.parent / f".replaced-{job.name}"
    for leftover in (staging, replaced):
        shutil.rmtree(leftover, ignore_errors=True)
    try:
        shutil.copytree(theirs, staging, ignore=NOT_COPIED)
        atomic_write_text(staging / ADOPTED, json.dumps({"from": os.path.relpath(theirs, out)}, indent=1))
        if their_job.is_dir() and (replace or not (job.job_dir / TASK_LOG).exists()):
            shutil.copytree(their_job, job.job_dir, ignore=NOT_COPIED, dirs_exist_ok=True)
        if replace:  # a kill between the renames leaves no run: the next call adopts it again
            os.rename(job.run_dir, replaced)
        os.rename(staging, job.run_dir)
    except BaseException:  # a full disk mid-copy: nothing half-copied stays behind
        shutil.rmtree(staging, ignore_errors=True)
        raise
    shutil.rmtree(replaced, ignore_errors=True)


class FinishedRun(NamedTuple):
    config: TrainConfig
    results: dict
    """The run's eval results."""
    folder: str
    """The run's folder name under out/runs."""
    cpu: str
    """The CPU model it trained on (its config.json's machine)."""
    adopted_from: str | None = None
    """For a run copied from another study (adopt_runs): that study's directory, relative to this one."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_eval(results: dict, path: Path) -> dict:
    """A run's eval results as the report reads them, or a StudyError naming the file and what in it is damaged (a
    hand-edited or half-restored results.json would otherwise end a report in a KeyError or TypeError)."""
    def damaged(what: str) -> StudyError:
        return StudyError(f"{str(path)!r}: damaged results file: eval{what}; rerun the evaluation "
                          f"(`simb eval`) or remove the run's folder to leave it out of the report")
    if not isinstance(results, dict):
        raise damaged(f" is a {type(results).__name__}, not an object")
    for key in ("P1", "P2", "P1_constant", "P2_constant"):
        if key not in results:
            raise damaged(f" has no {key!r}")
        if not _is_number(results[key]):
            raise damaged(f"[{key!r}] is {results[key]!r}, not a number")
    if "verdict" in results:
        if results["verdict"] not in VERDICTS:
            raise damaged(f"['verdict'] is {results['verdict']!r}; allowed: {', '.join(map(repr, VERDICTS))}")
    elif not isinstance(results.get("fails_to_encode_position"), bool):
        raise damaged(" has neither a 'verdict' nor a true/false 'fails_to_encode_position'")
    by_ball = results.get("P1_by_ball")
    if by_ball is not None:
        if not isinstance(by_ball, dict):
            raise damaged(f"['P1_by_ball'] is a {type(by_ball).__name__}, not an object")
        for name in BALL_CLASSES:
            entry = by_ball.get(name)
            if not isinstance(entry, dict):
                raise damaged(f"['P1_by_ball'] has no class {name!r} (classes: {', '.join(BALL_CLASSES)})")
            for key in ("share", "P1", "P1_constant"):
                value = entry.get(key, "missing")
                if not (_is_number(value) or (value is None and key != "share")):
                    raise damaged(f"['P1_by_ball'][{name!r}][{key!r}] is {value!r}, not a number")
            if (entry["P1"] is None) != (entry["P1_constant"] is None):
                raise damaged(f"['P1_by_ball'][{name!r}] has one of P1 and P1_constant and not the other")
    return results


def finished_runs(out: Path) -> list[FinishedRun]:
    """Every evaluated run under out/runs."""
    runs = []
    for run_dir in sorted((out / "runs").glob("*")):
        if run_dir.name.startswith(".") or not ((run_dir / CONFIG).exists() and (run_dir / RESULTS).exists()):
            continue
        contents = read_json(run_dir / RESULTS, "results file")  # read once (has_results would read it again)
        if evaluated(contents):
            results = check_eval(contents["eval"], run_dir / RESULTS)
            # Results evaluated before they carried the count: the run's metrics log has it.
            results.setdefault("nonfinite_grad_steps", nonfinite_grad_steps(run_dir))
            meta = read_json(run_dir / CONFIG, "run config")  # read once: the config and the machine it trained on
            cpu = (meta.get("machine") or {}).get("cpu") or "not recorded"
            adopted = (run_dir / ADOPTED).exists() and read_json(run_dir / ADOPTED, "adoption record").get("from")
            study = str(Path(adopted).parent.parent) if adopted else None  # ../E1-cpu-sweep/runs/<run> -> ../E1-cpu-sweep
            runs.append(FinishedRun(config_of(meta, run_dir / CONFIG), results, run_dir.name, cpu, study))
    return runs


def collect(experiment: str, out: Path, cells: list[Cell] | None = None,
            runs: list[FinishedRun] | None = None) -> list[dict]:
    """Per cell: results of every finished seed, and their mean and std (runs: finished_runs(out), if read already)."""
    runs = finished_runs(out) if runs is None else runs
    rows = []
    for cell in cells or experiment_cells(experiment):
        mine = sorted((run for run in runs if cell.matches(run.config)), key=lambda run: run.config.seed)
        seeds = [run.config.seed for run in mine]
        twice = sorted({seed for seed in seeds if seeds.count(seed) > 1})
        if twice:  # e.g. a run copied in from another study under a new folder name: not a second seed
            folders = [run.folder for run in mine if run.config.seed in twice]
            raise StudyError(f"out={str(out)!r}: cell {cell.name} has several runs of seed {twice[0]} "
                             f"({', '.join(folders)}); one run per cell and seed, or its spread would not be a "
                             f"spread over seeds")
        protocols = sorted({run.config.protocol for run in mine})
        if len(protocols) > 1:
            raise StudyError(f"out={str(out)!r}: cell {cell.name} has runs of several protocols ({', '.join(protocols)}); "
                             f"keep one protocol per study directory")
        row = {"cell": cell.name, "row": cell.row, "col": cell.col, "dataset": cell.overrides.get("preset", "simb"),
               "protocol": protocols[0] if protocols else None,
               **summarise_seeds(seeds, [run.results for run in mine])}
        rows.append(row)
    return rows


def _tally(values) -> dict[str, int]:
    """value -> how many times it comes, most first (ties in first-seen order)."""
    return dict(Counter(values).most_common())


def run_machines(runs: list[FinishedRun]) -> dict[str, int]:
    """CPU model -> number of the runs that trained on it, most first."""
    return _tally(run.cpu for run in runs)


def _counted(counts: dict[str, int], sep: str) -> str:
    """'a (2 runs)<sep>b (1 run)'."""
    return sep.join(f"{value} ({n} run{'s' if n > 1 else ''})" for value, n in counts.items())


# The settings a study may vary outside its grid, as the report names them: (label, value of one run, the value at
# which the label is left out when every run has it, or None to always show it). Settings added after the study's
# first reports are left out at their default, so those reports read as before.
RUN_SETTINGS = (
    ("precision", lambda run: run.config.precision, None),
    ("numerics", lambda run: run.config.model.norm_numerics, None),
    ("random_share", lambda run: run.config.model.random_share, None),
    ("random_dist", lambda run: run.config.model.random_dist, None),
    ("padding scope", lambda run: run.config.model.padding_scope, None),
    ("norm shift init", lambda run: f"{run.config.model.norm_shift_init:g}", "0"),
    ("eval BatchNorm statistics", lambda run: f"precise over {run.results['precise_bn_batches']} batches"
     if run.results.get("precise_bn_batches") else "running", None),
)


def run_settings(runs: list[FinishedRun]) -> str:
    """The settings outside the grid, with how many runs have each value where the runs differ: a follow-up study's
    report (exact numerics, another random reading) must say what it ran, not leave it to its folder's name."""
    parts = []
    for label, value_of, omitted in RUN_SETTINGS:
        counts = _tally(str(value_of(run)) for run in runs)
        if omitted is not None and list(counts) == [omitted]:
            continue
        parts.append(f"{label} " + (next(iter(counts)) if len(counts) == 1 else _counted(counts, ", ")))
    return "; ".join(parts)


def summarise_seeds(seeds: list[int], evals: list[dict]) -> dict:
    """One cell's seeds: mean and std of P1 and P2 over the seeds that have a reading, the constant predictor's over
    all. A seed whose evaluation overflowed has none (its P1 can be ~1e20 and finite, which would swamp the mean):
    it is left out and named in overflowed_seeds. Only when every seed overflowed are P1 and P2 over all of them;
    the table and plot then print 'eval overflow' (study_tables.every_seed_overflowed), not the number."""
    verdicts = [verdict_of(r) for r in evals]
    read = [k for k, v in enumerate(verdicts) if v != "eval overflow"]
    row = {"seeds": list(seeds), "read_seeds": [seeds[k] for k in read],
           "overflowed_seeds": [seeds[k] for k, v in enumerate(verdicts) if v == "eval overflow"]}
    for key in ("P1", "P2", "P1_constant", "P2_constant"):
        vals = [r[key] for k, r in enumerate(evals) if k in read or key.endswith("_constant") or not read]
        row[key] = statistics.fmean(vals) if vals else None
        # statistics.stdev raises on a NaN (an overflowed seed's P1 can be one); its spread is then NaN too.
        finite = all(math.isfinite(v) for v in vals)
        row[key + "_std"] = (None if not vals else 0.0 if len(vals) == 1 else
                             statistics.stdev(vals) if finite else math.nan)
    row["fails"] = [r["fails_to_encode_position"] for r in evals]
    row["verdicts"] = verdicts
    # Each seed's own P1 (seed order), so a reader sees which seed sits where in the spread; JSON has no inf or NaN.
    row["P1_by_seed"] = [r["P1"] if math.isfinite(r["P1"]) else None for r in evals]
    row["nonfinite_grad_steps"] = [r.get("nonfinite_grad_steps", 0) for r in evals]
    return row


def verdict_of(results: dict) -> str:
    """A run's verdict; results written before verdicts existed are read by the same rule."""
    if "verdict" in results:
        return results["verdict"]
    if results.get("diverged") or results.get("eval_overflow"):
        return "eval overflow"
    return "fails" if results["fails_to_encode_position"] else "learns"


def by_ball_runs(runs: list[FinishedRun], cells: list[Cell]) -> list[tuple[Cell, FinishedRun]]:
    """The runs evaluated with P1 by ball class (contacts.py; none before it existed) whose evaluation did not
    overflow, in cell then seed order."""
    return [(cell, run) for cell in cells
            for run in sorted((r for r in runs if cell.matches(r.config)), key=lambda r: r.config.seed)
            if run.results.get("P1_by_ball") and verdict_of(run.results) != "eval overflow"]


def by_ball_label(cell: Cell, run: FinishedRun) -> str:
    """A plot's short name for a run: the grid's row and column (E4/E5's rows are the presets), and the seed."""
    return f"{cell.row}\n{cell.col}\ns{run.config.seed}"


def by_ball_section(split: list[tuple[Cell, FinishedRun]], plot: Path | None = None) -> list[str]:
    """Report lines: each run's P1 by ball class (contacts.py) for the runs by_ball_runs picked (none: no lines),
    and its picture when plot (a path) is given."""
    table = []
    for cell, run in split:
        by_ball = run.results["P1_by_ball"]
        parts = [f"{c['P1']:.1f} ({c['P1'] / c['P1_constant']:.2f}; {100 * c['share']:.0f} %)"
                 if c["P1"] is not None else "– (0 %)" for c in (by_ball[k] for k in BALL_CLASSES)]
        table.append(f"| {cell.name} | {run.config.seed} | " + " | ".join(parts) + " |")
    if not table:
        return []
    return ["## P1 by ball class (steps 1-20)", "",
            "Each run's P1 over the balls that touch a wall or the bar in steps 1-20 (*contact*), move without "
            "touching one (*free*) or rest (*rest*); in brackets its ratio to the constant predictor's P1 on the same "
            "balls, and the share of (window, ball) pairs. Where the model uses the context shows in *contact*. "
            "Runs whose evaluation overflowed are left out.", "",
            "| cell | seed | " + " | ".join(BALL_CLASSES) + " |", "|---" * (len(BALL_CLASSES) + 2) + "|", *table, "",
            *([f"![P1 by ball class]({plot.name})", ""] if plot else [])]


def write_report(experiment: str, out: Path, cells: list[Cell] | None = None) -> Path:
    """report.md (P1 and P2 tables, mean ± std over seeds, ✗ = fails to encode position), summary.json, a plot."""
    out = Path(out)
    if not out.is_dir():
        raise StudyError(f"out={str(out)!r}: {'is not a directory' if out.exists() else 'no such directory'}: no "
                         f"study there to report on (run the study first, or give the --out it wrote)")
    runs = finished_runs(out)
    rows = collect(experiment, out, cells, runs)
    atomic_write_text(out / "summary.json", json.dumps(rows, indent=1))
    seeds = sorted({s for r in rows for s in r["seeds"]})
    # Cells that each ran once (a follow-up folder, at a different seed each) have no spread: say so, not "mean ± std".
    spread = "mean ± std over seeds" if any(len(r["seeds"]) > 1 for r in rows) else "one run per cell"
    lines = [f"# {experiment}: P1 and P2 (1000 x squared centre error), {spread}", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M')}; seeds {seeds or 'none yet'}. ✗ marks a cell whose P1 stays "
             f"above 90 % of the constant (mean-centre) predictor's in every seed: it fails to encode position. "
             f"A seed whose evaluation overflowed has no reading: a cell's mean is over its other seeds, and the cell "
             f"says how many overflowed and, where seeds disagree, how many fail."]
    constants = constant_by_dataset(rows)
    if len(constants) == 1:
        lines.append(f"Constant predictor on this test set: P1 {next(iter(constants.values())):.1f}.")
    elif constants:  # E4/E5: each preset has its own test set, so its own constant and its own fails line
        lines.append("Constant predictor on each test set (a cell's verdict is against its own): "
                     + "; ".join(f"{name} P1 {c:.1f}" for name, c in constants.items()) + ".")
    machines = run_machines(runs)
    if machines:  # training on two CPU models is not bit-identical: a reader must see when a table mixes them
        lines.append("Trained on: " + _counted(machines, "; ")
                     + (" (different rounding: comparable as runs, not bit for bit)" if len(machines) > 1 else "")
                     + ".")
    if runs:
        lines.append(f"Settings: {run_settings(runs)}.")
    adopted = _tally(run.adopted_from for run in runs if run.adopted_from)
    if adopted:  # a reader must know which cells this study did not train itself
        lines.append(f"Adopted: {sum(adopted.values())} of the {len(runs)} runs were trained by another study with "
                     f"exactly this study's config, and copied here ({_counted(adopted, '; ')}).")
    lines += ["", "Verdicts: " + "; ".join(f"*{k}*: {v}" for k, v in VERDICTS.items()) + "."]
    lines += ["", "## P1 (steps 1-20)", "", table_markdown(rows, "P1"), "", "## P2 (steps 21-40)", "",
              table_markdown(rows, "P2"), ""]
    if len(seeds) > 1:  # where in the spread each seed sits, and which seeds a cell has so far
        lines += ["## P1 at each seed", "", "sN: seed N's P1; ✗ that seed fails, *overflow*: its evaluation "
                  "overflowed.", "", table_markdown(rows, "P1_by_seed"), ""]
    # The grids label rows and columns by knob; --cells takes the cell's name, which the reader needs to rerun one.
    lines += ["## Cell names", "", "The name `simb study --cells` takes for each cell of the grids above.", "",
              table_markdown(rows, "cell"), ""]
    split = by_ball_runs(runs, cells or experiment_cells(experiment))
    by_ball_png = by_ball_plot([(by_ball_label(c, r), r.results["P1_by_ball"]) for c, r in split],
                               out / f"{experiment}_P1_by_ball.png", experiment)
    lines += by_ball_section(split, by_ball_png)
    grads = [r for r in rows if any(r["nonfinite_grad_steps"])]
    lines += ["## Training steps with non-finite gradients (zeroed), per seed", ""]
    if grads:
        lines += ["| cell | steps per seed |", "|---|---|"]
        lines += [f"| {r['cell']} | {', '.join(map(str, r['nonfinite_grad_steps']))} |" for r in grads]
    else:
        lines += ["None: every training step of every run had finite gradients."]
    lines += [""]
    plot = study_plot(experiment, rows, out / f"{experiment}_P1.png")
    if plot:
        lines += [f"![{experiment}]({plot.name})", ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))  # a killed rebuild keeps the old report whole
    return report
