"""`simb study --executor ray` on a local 2-CPU Ray instance: the same results as the sequential runner, a killed
worker retried (and resumed from its checkpoint) or reported, --address, Ctrl-C, and a clean shutdown."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from agents_free_training.study import run_study_jobs, study_jobs
from agents_free_training.study_executors import make_executor
from envs.dir_lock import is_locked

if importlib.util.find_spec("ray") is None:
    if os.environ.get("CI"):  # CI installs the cluster extra (scripts/test.sh): a missing ray there is a broken setup
        raise ImportError("ray is not installed in CI: scripts/setup.sh --cluster installs requirements-cluster.lock")
    pytest.skip("ray is not installed (pip install -e .[cluster]; scripts/test.sh installs it)", allow_module_level=True)
import ray  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CELLS = ["simb-fixed_random-zeros-p1-bias", "simb-fixed_random-zeros-p2-bias"]
TIMING_KEYS = {"eval_time_s", "train_wall_time_s"}
pytestmark = pytest.mark.xdist_group("ray")  # one Ray instance for the module: its tests on one xdist worker


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, log_to_driver=False,
             logging_level="WARNING")
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ray-data")


def base(data_root: Path, **kw) -> dict:
    return {"protocol": "tiny", "data_root": str(data_root), "steps": 2, **kw}


def lock_holder_pid(directory: Path) -> int | None:
    """The pid holding a job's lock, while it is held."""
    lock = directory / ".simb.lock"
    if not lock.exists() or not is_locked(directory):
        return None
    try:
        return json.loads(lock.read_text())["pid"]
    except (ValueError, KeyError):
        return None  # being written


def kill_when(condition, job_dir: Path, sig=signal.SIGKILL, timeout=300) -> threading.Thread:
    """In the background: once condition() holds and a process holds the job's lock, send it sig (once)."""
    def watch():
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            pid = lock_holder_pid(job_dir)
            if pid and condition():
                os.kill(pid, sig)
                return
            time.sleep(0.05)
    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"


# --------------------------------------------------------------------------------------------------
def test_ray_runs_match_the_sequential_runner_exactly(tmp_path, data_root, ray_cluster):
    seq = run_study_jobs("E3", tmp_path / "seq", [0], base(data_root, threads=1), progress=False, cells=CELLS)
    par = run_study_jobs("E3", tmp_path / "ray", [0], base(data_root), progress=False, cells=CELLS,
                         executor=make_executor("ray", cpus_per_task=1))
    assert [o.status for o in seq.outcomes] == [o.status for o in par.outcomes] == ["trained", "trained"]
    assert "(ray): 2 runs in " in par.line()
    for run in (tmp_path / "seq" / "runs").iterdir():
        other = tmp_path / "ray" / "runs" / run.name
        a, b = (json.loads((d / "results.json").read_text())["eval"] for d in (run, other))
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {k: v for k, v in b.items() if k not in TIMING_KEYS}
        pa, pb = (torch.load(d / "checkpoint.pt", weights_only=False)["model"] for d in (run, other))
        assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa), run.name
        log = (tmp_path / "ray" / "jobs" / run.name / "task.log").read_text()
        assert "1 torch threads" in log and ": trained in " in log
    assert (tmp_path / "ray" / "report.md").read_text().split("\n")[3:] == \
        (tmp_path / "seq" / "report.md").read_text().split("\n")[3:]  # the same tables (line 3 dates the report)


def test_a_scaling_study_on_ray_matches_the_local_one_exactly(tmp_path, data_root, ray_cluster):
    """`simb scaling --executor ray`: each point a Ray task, the same runs, fit and tables as the local executor."""
    from agents_free_training.scaling import run_scaling, scaling_plan
    cfg = base(data_root, threads=1)
    cfg.pop("steps")  # the samples axis sets each run's steps

    def study(name: str, executor=None):
        plan = scaling_plan("samples", tmp_path / name, [0], cfg, ["fixed_random-zeros"], budgets=[2, 3, 4])
        return run_scaling(plan, tmp_path / name, executor=executor, progress=False)

    local, par = study("local"), study("ray", make_executor("ray", cpus_per_task=1))
    assert [o.status for o in local.outcomes] == [o.status for o in par.outcomes] == ["trained"] * 3
    assert "(ray): 3 runs in " in par.line()
    for run in (tmp_path / "local" / "runs").iterdir():
        a, b = (json.loads((d / "results.json").read_text())["eval"] for d in (run, tmp_path / "ray" / "runs" / run.name))
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {k: v for k, v in b.items() if k not in TIMING_KEYS}
        assert ": trained in " in (tmp_path / "ray" / "jobs" / run.name / "task.log").read_text()
    fits = [json.loads((tmp_path / d / "summary.json").read_text())["fits"] for d in ("local", "ray")]
    assert fits[0] == fits[1] and fits[0]["simb-fixed_random-zeros-p1-bias"]["n_points"] == 3
    points = [(tmp_path / d / "report.md").read_text().split("## Points")[1].split("## Paper")[0] for d in ("local", "ray")]
    assert points[0] == points[1]


def test_a_killed_worker_is_retried_and_the_run_resumes_from_its_checkpoint(tmp_path, data_root, ray_cluster):
    out = tmp_path / "E3"
    cfg = base(data_root, steps=8, checkpoint_every=2, log_every=1)
    _, (job,) = study_jobs("E3", out, [0], {**cfg, "threads": 1}, CELLS[:1])
    killer = kill_when(lambda: (job.run_dir / "checkpoint.pt").exists(), job.job_dir)
    summary = run_study_jobs("E3", out, [0], cfg, progress=False, cells=CELLS[:1], executor=make_executor("ray"))
    killer.join(timeout=1)
    assert [o.status for o in summary.outcomes] == ["trained"], summary.details()
    resumes = json.loads((job.run_dir / "config.json").read_text())["resumes"]
    assert len(resumes) == 1 and 2 <= resumes[0]["step"] < 8  # the retry went on from the killed task's checkpoint
    steps = [json.loads(line)["step"] for line in (job.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))
    assert job.log.read_text().count(": job on ") == 2  # the killed attempt and its retry, one log


def test_a_worker_killed_more_often_than_retried_is_reported_with_a_nonzero_exit(tmp_path, data_root, ray_cluster):
    out = tmp_path / "E3"
    _, (job,) = study_jobs("E3", out, [0], base(data_root, threads=1), CELLS[:1])
    killer = kill_when(lambda: True, job.job_dir)
    summary = run_study_jobs("E3", out, [0], base(data_root), progress=False, cells=CELLS[:1],
                             executor=make_executor("ray", max_retries=0))
    killer.join(timeout=1)
    (outcome,) = summary.outcomes
    assert outcome.status == "failed" and outcome.message.startswith("WorkerCrashedError after 0 retries: ")
    assert summary.exit_status == 1 and "0 trained, 0 done before, 0 running elsewhere, 1 failed" in summary.line()
    assert len(summary.details()) == 1 and not is_locked(job.job_dir)


def test_the_command_joins_a_cluster_given_by_address(tmp_path, data_root, ray_cluster):
    out = tmp_path / "E3"
    _, jobs = study_jobs("E3", out, [0], base(data_root, threads=1), CELLS)
    jobs[0].run_dir.parent.mkdir(parents=True)
    jobs[0].run_dir.write_text("not a run")  # fails at once; the other run trains
    r = subprocess.run([sys.executable, "-m", "agents_free_training.cli", "study", "--experiment", "E3", "--protocol",
                        "tiny", "--steps", "2", "--seeds", "0", "--cells", *CELLS, "--data-root", data_root, "--out",
                        out, "--executor", "ray", "--address", ray_cluster], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 2, r.stderr
    assert "Connecting to existing Ray cluster at address" in r.stderr  # Ray's own line: not a new instance
    failed = [line for line in r.stderr.splitlines() if line.startswith("simb study: failed: ")]
    assert failed == [f"simb study: failed: {jobs[0].name}: run_dir={str(jobs[0].run_dir)!r}: exists and is not a "
                      f"directory (log: {jobs[0].log})"]
    assert "2 runs in " in r.stdout and "1 trained, 0 done before, 0 running elsewhere, 1 failed" in r.stdout
    assert (jobs[1].run_dir / "results.json").exists()
    assert "study E3: 100%" in r.stderr  # the progress bar over finished tasks


def test_ctrl_c_cancels_the_tasks_and_stops_the_local_ray_instance(tmp_path, data_root, ray_cluster):
    out = tmp_path / "E3"
    # A run far longer than the test, so only the Ctrl-C can end it.
    steps = 100_000
    _, (job,) = study_jobs("E3", out, [0], base(data_root, steps=steps, threads=1), CELLS[:1])
    p = subprocess.Popen([sys.executable, "-m", "agents_free_training.cli", "study", "--experiment", "E3", "--protocol",
                          "tiny", "--steps", str(steps), "--seeds", "0", "--cells", CELLS[0], "--data-root", data_root,
                          "--out", out, "--executor", "ray", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},  # the fixture's, else joined
                         # Ctrl-C as a terminal delivers it: a suite started in the background of a non-interactive
                         # shell inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler, so
                         # the study ran on (to exit 0 with 200 steps, or past the wait below).
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        end = time.monotonic() + 300
        while (worker := lock_holder_pid(job.job_dir)) is None and time.monotonic() < end and p.poll() is None:
            time.sleep(0.1)
        assert worker, p.communicate()
        raylet = int(Path(f"/proc/{worker}/stat").read_text().split(")")[-1].split()[1])  # the worker's parent
        assert "raylet" in Path(f"/proc/{raylet}/cmdline").read_text()
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=300)  # a bound, not a timing: at machine load 6-7 this wait once ran past 120 s
    finally:
        p.kill()
    _, err = p.communicate()
    assert code == 130 and err.rstrip().endswith("simb study: interrupted; rerun the same command to resume"), err
    # The task cancelled, the instance this command started stopped. Their exits lag the driver's: a bound, not a
    # timing (a fixed 1 s wait here is a suspect for one unexplained failure under load 4-5).
    end = time.monotonic() + 120
    while (alive(worker) or alive(raylet)) and time.monotonic() < end:
        time.sleep(0.2)
    assert not alive(worker) and not alive(raylet), (alive(worker), alive(raylet))
    assert not is_locked(job.job_dir) and not is_locked(job.run_dir)
    assert ray.is_initialized() and ray.cluster_resources()["CPU"] == 2  # another driver's cluster is untouched
