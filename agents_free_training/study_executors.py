"""How a study's runs are carried out: one job per (cell, seed), each under its own lock, in this process (local)
or as Ray tasks on a local or existing Ray cluster (ray, the optional `cluster` extra).

A job trains and evaluates one run directory. It first takes a lock on the study's jobs/<run>/ folder (kept there
with the job's task.log), so two study processes, or two Ray tasks, never work on the same run: a job whose lock
another process holds is skipped and reported as running elsewhere. A job that fails is reported (the others go
on); a Ray task whose worker dies is retried and resumes from the run's last checkpoint.
"""

from __future__ import annotations

import logging
import math
import os
import re
import socket
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from envs.dir_lock import DirLock, is_locked
from envs.progress import progress_bar
from kernels.simb_errors import SimbError

from .batches import dataset_dir, ensure_dataset
from .cli_choices import STUDY_EXECUTORS
from .errors import StudyError
from .evaluate import evaluate_run, one_line
from .run_config import TrainConfig
from .run_dir import RESULTS, read_json
from .trainer import Trainer

EXECUTORS = STUDY_EXECUTORS
JOBS_DIR = "jobs"
"""out/jobs/<run name>/ holds a job's lock (.simb.lock) and its output (task.log)."""
TASK_LOG = "task.log"
STATUSES = ("trained", "done before", "running elsewhere", "failed")
RAY_MISSING = "the ray package is not installed here: pip install -e .[cluster]"
EMBEDDED_OBJECT_STORE_BYTES = 128 * 2**20
"""A job returns a few numbers: the embedded Ray instance needs only a small object store."""


@dataclass(frozen=True)
class Job:
    """One run of a study: train and evaluate cfg in run_dir."""

    cfg: TrainConfig
    run_dir: Path
    job_dir: Path

    @property
    def name(self) -> str:
        return self.run_dir.name

    @property
    def log(self) -> Path:
        return self.job_dir / TASK_LOG


@dataclass
class Outcome:
    """What one job did: status is one of STATUSES; message says why (or the run's P1/P2 line)."""

    run: str
    status: str
    message: str = ""
    wall_s: float = 0.0
    exit_status: int = 0
    """For a failed job: the exit status its error asks for (2 bad input, 3 non-finite stop, 1 anything else)."""


def evaluated(results: dict) -> bool:
    """Whether a run's results.json contents hold its evaluation (training writes the file first, without one)."""
    return "eval" in results


def has_results(run_dir: Path) -> bool:
    return (run_dir / RESULTS).exists() and evaluated(read_json(run_dir / RESULTS, "results file"))


def _holder(message: str) -> str:
    m = re.search(r"in use by another simb process \((.*)\); wait", message)
    return m.group(1) if m else message


def _note(job: Job, text: str) -> None:
    with open(job.log, "a") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")


def run_job(job: Job) -> Outcome:
    """Train and evaluate one run under its job lock; never raises for the run's own failures (they are its outcome),
    only for KeyboardInterrupt and the like."""
    t0 = time.perf_counter()
    job.job_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock = DirLock(job.job_dir, "study job").acquire()
    except SimbError as e:
        return Outcome(job.name, "running elsewhere", _holder(str(e)))
    try:
        _note(job, f"{job.name}: job on {socket.gethostname()} pid {os.getpid()}, {job.cfg.threads} torch threads, "
                   f"device {job.cfg.device}")
        try:
            if has_results(job.run_dir):
                return Outcome(job.name, "done before", "", time.perf_counter() - t0)
            if is_locked(job.run_dir):  # a `simb train` outside any study
                return Outcome(job.name, "running elsewhere", "its run directory is locked by another simb process")
            Trainer(job.cfg, job.run_dir, progress=False).run()
            results = evaluate_run(job.run_dir, progress=False)
        except SimbError as e:
            if "in use by another simb process" in str(e) and is_locked(job.run_dir):
                return Outcome(job.name, "running elsewhere", _holder(str(e)))
            outcome = Outcome(job.name, "failed", str(e), time.perf_counter() - t0, getattr(e, "exit_status", 2))
        except Exception as e:  # a bug or a system error: its traceback goes to the job's log, the study goes on
            with open(job.log, "a") as f:
                traceback.print_exc(file=f)
            first = (str(e).splitlines() or [""])[0]
            outcome = Outcome(job.name, "failed", f"{type(e).__name__}: {first}", time.perf_counter() - t0, 1)
        else:
            outcome = Outcome(job.name, "trained", one_line(results), time.perf_counter() - t0)
        _note(job, f"{job.name}: {outcome.status} in {outcome.wall_s:.1f} s: {outcome.message}")
        return outcome
    finally:
        lock.release()


def ensure_datasets(cfgs: list[TrainConfig], progress: bool) -> None:
    """Make (or check) every dataset the runs read, once, before any job starts: parallel jobs would otherwise race
    to generate the same one. A dataset another simb process is generating is waited for."""
    seen = set()
    for cfg in cfgs:
        for split in ("train", "test") if cfg.source == "dataset" else ("test",):
            key = (split, cfg.preset, cfg.frames, cfg.data_seed, cfg.data_root, cfg.train_data, cfg.test_data,
                   cfg.train_videos if split == "train" else cfg.test_videos)
            if key in seen:
                continue
            seen.add(key)
            unlocked_refusals = 0
            while True:
                try:
                    ensure_dataset(cfg, split, progress=progress)
                    break
                except SimbError as e:
                    root = dataset_dir(cfg, split)
                    if "in use by another simb process" not in str(e):
                        raise
                    if not is_locked(root):
                        # the holder finished between the refusal and the look: try again, but not forever (a lock
                        # this very process holds is invisible to is_locked and refuses every time)
                        unlocked_refusals += 1
                        if unlocked_refusals > 3:
                            raise
                        continue
                    if progress:
                        print(f"waiting for {root}: {_holder(str(e))}", file=sys.stderr)
                    time.sleep(2)


# --------------------------------------------------------------------------------------------------
class LocalExecutor:
    """One job after another in this process."""

    name = "local"

    def config_overrides(self, base: dict) -> dict:
        return base

    def check(self, cfgs: list[TrainConfig]) -> None:
        pass

    @contextmanager
    def session(self, progress: bool):
        """Nothing to start: jobs run in this process."""
        yield

    def run(self, jobs: list[Job], progress: bool, desc: str) -> list[Outcome]:
        outcomes = []
        bar = progress_bar(jobs, desc=desc, unit="run", disable=not progress)
        for job in bar:
            bar.set_postfix_str(job.name)
            outcomes.append(run_job(job))
        return outcomes


def _positive_number(name: str, value, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and \
        (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise StudyError(f"{name}={value!r}: must be a number {'>= 0' if allow_zero else '> 0'}")
    return float(value)


@contextmanager
def redirected_output(path: Path):
    """This process's stdout and stderr (file descriptors 1 and 2, so C libraries' output too) go to path (appended)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)


def ray_task(job: Job, cwd: str) -> Outcome:
    """The body of one Ray task: in the driver's working directory (config paths are relative to it), with its output
    in the job's task.log."""
    try:
        os.chdir(cwd)
        job.job_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return Outcome(job.name, "failed", f"{e.filename!r} on node {socket.gethostname()}: {e.strerror}; a Ray "
                                           f"cluster needs the study and data directories at the same path on every "
                                           f"node (a shared filesystem)", exit_status=1)
    with redirected_output(job.log):
        return run_job(job)


class RayExecutor:
    """Each job is one Ray task asking for cpus_per_task CPUs and gpus_per_task GPUs; its torch threads follow its
    CPUs. With an address the study joins that Ray cluster; without one it starts a local Ray instance (all this
    machine's cores) and shuts it down at the end. A task whose worker dies is retried up to max_retries times."""

    name = "ray"

    def __init__(self, address: str | None = None, cpus_per_task: float | None = None,
                 gpus_per_task: float | None = None, max_retries: int | None = None) -> None:
        if address is not None:
            check_ray_address(address)
        self.address = address
        self.cpus_per_task = None if cpus_per_task is None else _positive_number("cpus_per_task", cpus_per_task)
        self.gpus_per_task = 0.0 if gpus_per_task is None else _positive_number("gpus_per_task", gpus_per_task, True)
        if max_retries is None:
            max_retries = 3
        if not isinstance(max_retries, int) or isinstance(max_retries, bool) or max_retries < 0:
            raise StudyError(f"max_retries={max_retries!r}: must be a whole number >= 0")
        self.max_retries = max_retries
        try:
            import ray  # noqa: F401  (the optional cluster extra: only this executor needs it)
        except ImportError:
            raise StudyError(f"executor='ray': {RAY_MISSING}") from None

    def config_overrides(self, base: dict) -> dict:
        """The runs' torch threads follow the task's CPU request (the whole number of CPUs, at least 1)."""
        threads = base.get("threads")
        if self.cpus_per_task is None:
            self.cpus_per_task = float(threads) if isinstance(threads, int) and threads > 0 else 1.0
        want = max(1, int(self.cpus_per_task))
        if threads is not None and threads != want:
            raise StudyError(f"threads={threads!r}: a Ray task's torch threads follow --cpus-per-task "
                             f"({self.cpus_per_task:g}, so {want}); give one of the two")
        return {**base, "threads": want}

    def check(self, cfgs: list[TrainConfig]) -> None:
        for cfg in cfgs:
            if self.gpus_per_task > 0 and not cfg.device.startswith("cuda"):
                raise StudyError(f"gpus_per_task={self.gpus_per_task:g}: the runs train on device {cfg.device!r}; "
                                 f"give --device cuda too")
            if self.gpus_per_task == 0 and cfg.device.startswith("cuda"):
                raise StudyError(f"device={cfg.device!r}: a Ray task sees a GPU only when it asks for one; give "
                                 f"--gpus-per-task 1 (or a fraction, to share a GPU)")

    def _connect(self, progress: bool) -> bool:
        """Connect to (or start) Ray; True when this call did, so the study disconnects (and stops it) at the end."""
        import ray  # noqa: F811  (the optional extra, checked in __init__)
        if ray.is_initialized():
            return False
        quiet = {} if progress else {"logging_level": logging.WARNING}
        if self.address is None:
            ray.init(include_dashboard=False, object_store_memory=EMBEDDED_OBJECT_STORE_BYTES, log_to_driver=False,
                     **quiet)
            nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
            most_cpus = max((n.get("CPU", 0) for n in nodes), default=0)
            most_gpus = max((n.get("GPU", 0) for n in nodes), default=0)
            if self.cpus_per_task > most_cpus or self.gpus_per_task > most_gpus:
                ray.shutdown()
                what, have = (("cpus_per_task", self.cpus_per_task), most_cpus) if self.cpus_per_task > most_cpus \
                    else (("gpus_per_task", self.gpus_per_task), most_gpus)
                raise StudyError(f"{what[0]}={what[1]:g}: this machine's Ray instance has {have:g}; ask for at most "
                                 f"that (or join a bigger cluster with --address)")
        else:
            try:
                ray.init(address=self.address, log_to_driver=False, **quiet)
            except (ConnectionError, ValueError, RuntimeError) as e:
                first = (str(e).splitlines() or [""])[0]
                raise StudyError(f"address={self.address!r}: cannot join that Ray cluster ({first})") from None
        return True

    @contextmanager
    def session(self, progress: bool):
        """Ray connected (or started) once for several run() calls, e.g. a scaling study's points, and stopped at
        the end: each run() would otherwise start and stop its own instance."""
        import ray  # noqa: F811  (the optional extra, checked in __init__)
        started = self._connect(progress)
        try:
            yield
        finally:
            if started:
                ray.shutdown()

    def run(self, jobs: list[Job], progress: bool, desc: str) -> list[Outcome]:
        import ray  # noqa: F811  (the optional extra, checked in __init__)
        started = self._connect(progress)
        remote = ray.remote(ray_task).options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task,
                                              max_retries=self.max_retries, retry_exceptions=False)
        cwd = os.getcwd()
        outcomes: dict[str, Outcome] = {}
        pending: dict = {}
        bar = progress_bar(total=len(jobs), desc=desc, unit="run", disable=not progress)
        try:
            pending = {remote.remote(job, cwd): job for job in jobs}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as e:  # the worker died more often than it was retried, ...
                        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                        outcome = Outcome(job.name, "failed", f"{type(e).__name__} after {self.max_retries} "
                                                              f"retries: {first}", exit_status=1)
                    outcomes[job.name] = outcome
                    bar.set_postfix_str(f"{job.name}: {outcome.status}")
                    bar.update(1)
        except BaseException:  # Ctrl-C (or a bug here): stop every task still queued or running
            for ref in pending:
                ray.cancel(ref, force=True, recursive=True)
            raise
        finally:
            bar.close()
            if started:
                ray.shutdown()
        return [outcomes[job.name] for job in jobs]


def check_ray_address(address: object, timeout_s: float = 5.0) -> None:
    """Refuse, in one line, a Ray address that is malformed or where nothing listens, before Ray is asked to join
    it: ray.init would keep retrying an unreachable head for minutes. "auto" (RAY_ADDRESS, or this machine's
    running cluster) is left to Ray, which answers at once."""
    if not isinstance(address, str) or not address.strip():
        raise StudyError(f"address={address!r}: must be a Ray cluster address (host:port, ray://host:port, or auto)")
    if address == "auto":
        return
    hostport = address[len("ray://"):] if address.startswith("ray://") else address
    host, _, port = hostport.rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        raise StudyError(f"address={address!r}: not host:port (e.g. 10.0.0.5:6379, the head node's `ray start "
                         f"--head` address), ray://host:port, or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise StudyError(f"address={address!r}: nothing answers there ({reason}); start the cluster's head with "
                         f"`ray start --head` and give the address it prints") from None


def make_executor(name: str = "local", address: str | None = None, cpus_per_task: float | None = None,
                  gpus_per_task: float | None = None, max_retries: int | None = None):
    """The executor called name; the Ray options are refused with the local one (they would be ignored)."""
    if name not in EXECUTORS:
        raise StudyError(f"executor={name!r}: not one of {', '.join(EXECUTORS)}")
    if name == "local":
        given = dict(address=address, cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task,
                     max_retries=max_retries)
        for k, v in given.items():
            if v is not None:
                raise StudyError(f"{k}={v!r}: only for executor 'ray' (give --executor ray too)")
        return LocalExecutor()
    return RayExecutor(address, cpus_per_task, gpus_per_task, max_retries)
