"""The study's jobs without Ray: a run another process is on is skipped and reported, two study processes on one
directory train each run once, a failed run is reported while the others finish, and Ray is never needed here."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from agents_free_training.cli import main
from agents_free_training.errors import StudyError
from agents_free_training.study import run_study, run_study_jobs, study_jobs
from agents_free_training.study_executors import check_ray_address, make_executor

ROOT = Path(__file__).resolve().parents[1]
CELLS = ["simb-fixed_random-zeros-p1-bias", "simb-fixed_random-zeros-p2-bias"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("study-data")


def base(data_root: Path, **kw) -> dict:
    return {"protocol": "tiny", "data_root": str(data_root), "steps": 2, "threads": 1, **kw}


def hold_lock(directory: Path) -> subprocess.Popen:
    """Another process holding a simb lock on directory (as a study job there would), until it is killed."""
    directory.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom envs.dir_lock import DirLock\n"
                          f"DirLock({str(directory)!r}, 'study job').acquire()\nprint('held', flush=True)\ntime.sleep(600)"],
                         cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def simb(*args, cwd=ROOT) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agents_free_training.cli", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


# --------------------------------------------------------------------------------------------------
def test_a_run_another_process_is_on_is_skipped_reported_and_not_counted_done(tmp_path, data_root):
    out = tmp_path / "E3"
    _, jobs = study_jobs("E3", out, [0], base(data_root), CELLS)
    holder = hold_lock(jobs[0].job_dir)
    try:
        summary = run_study_jobs("E3", out, [0], base(data_root), progress=False, cells=CELLS)
    finally:
        holder.kill()
        holder.wait()
    first, second = summary.outcomes
    assert (first.run, first.status) == (jobs[0].name, "running elsewhere")
    assert re.match(rf"pid {holder.pid} on .*, study job since ", first.message), first.message
    assert second.status == "trained" and "P1 " in second.message
    assert not jobs[0].run_dir.exists()  # nothing of it was touched here
    assert summary.exit_status == 0 and "1 trained, 0 done before, 1 running elsewhere, 0 failed" in summary.line()
    assert summary.details() == [f"running elsewhere: {jobs[0].name}: {first.message} (log: {jobs[0].log})"]
    rows = json.loads((out / "summary.json").read_text())
    assert [r["seeds"] for r in rows] == [[], [0]]  # the report shows only what is finished
    # Once the other process is gone, the next call trains that run, and only that one.
    again = run_study_jobs("E3", out, [0], base(data_root), progress=False, cells=CELLS)
    assert [o.status for o in again.outcomes] == ["trained", "done before"]
    assert [r["seeds"] for r in json.loads((out / "summary.json").read_text())] == [[0], [0]]


def test_a_job_takes_its_run_directorys_lock_only_to_train(tmp_path, data_root, monkeypatch):
    """A job probed its run directory for another holder by taking that lock and dropping it: a `simb train` starting
    on the folder in that moment was refused as "in use". The probe now asks without taking it (is_locked), so the
    run directory's lock is taken only by the job's own work: training, then evaluating."""
    from envs.dir_lock import DirLock
    taken, real = [], DirLock.acquire

    def record(lock):
        taken.append((lock.path.parent.name, lock.path.parent.parent.name, lock.purpose))
        return real(lock)
    monkeypatch.setattr(DirLock, "acquire", record)
    out = tmp_path / "E3"
    (job,) = study_jobs("E3", out, [0], base(data_root), CELLS[:1])[1]
    job.run_dir.mkdir(parents=True)  # the probe ran where the folder exists: a run resumed, or one begun by hand
    summary = run_study_jobs("E3", out, [0], base(data_root), progress=False, cells=CELLS[:1])
    assert [o.status for o in summary.outcomes] == ["trained"]
    on_run = [purpose for name, parent, purpose in taken if name == job.run_dir.name and parent == "runs"]
    assert on_run == ["training", "evaluating the run"], taken


def test_two_study_processes_on_one_directory_train_each_run_once(tmp_path, data_root):
    out = tmp_path / "E3"
    args = ["study", "--experiment", "E3", "--protocol", "tiny", "--steps", "2", "--threads", "1",
            "--seeds", "0", "1", "--cells", *CELLS, "--data-root", data_root, "--out", out, "--quiet"]
    procs = [simb(*args), simb(*args)]
    results = [(p.wait(timeout=600), *p.communicate()) for p in procs]
    trained = []
    for code, stdout, stderr in results:
        assert code == 0, stderr
        counts = re.search(r"4 runs in \d+ s: (\d) trained, (\d) done before, (\d) running elsewhere, 0 failed", stdout)
        assert counts, stdout
        assert sum(map(int, counts.groups())) == 4
        trained.append(int(counts.group(1)))
    assert sum(trained) == 4, trained  # no run trained by both
    for run in (out / "runs").iterdir():
        assert not json.loads((run / "config.json").read_text()).get("resumes"), run.name
        assert (run / "results.json").exists()
        log = (out / "jobs" / run.name / "task.log").read_text()
        assert log.count(": trained in ") == 1, log
    r = simb("study", "--experiment", "E3", "--report-only", "--cells", *CELLS, "--out", out)
    assert r.wait(timeout=300) == 0
    assert [row["seeds"] for row in json.loads((out / "summary.json").read_text())] == [[0, 1], [0, 1]]


def test_a_failed_run_is_reported_in_one_line_and_the_others_finish(tmp_path, data_root, capsys):
    out = tmp_path / "E3"
    _, jobs = study_jobs("E3", out, [0], base(data_root), CELLS)
    jobs[0].run_dir.parent.mkdir(parents=True)
    jobs[0].run_dir.write_text("not a run")  # the run cannot be made: its directory is a file
    code = main(["study", "--experiment", "E3", "--protocol", "tiny", "--steps", "2", "--threads", "1", "--seeds", "0", "--cells", *CELLS, "--data-root", str(data_root), "--out",
                 str(out), "--quiet"])
    err = capsys.readouterr()
    assert code == 2
    assert err.err == (f"simb study: failed: {jobs[0].name}: run_dir={str(jobs[0].run_dir)!r}: exists and is not a "
                       f"directory (log: {jobs[0].log})\n")
    assert "2 runs in " in err.out and "1 trained, 0 done before, 0 running elsewhere, 1 failed" in err.out
    assert (jobs[1].run_dir / "results.json").exists() and jobs[0].run_dir.read_text() == "not a run"
    # The library call says the same, after writing the report.
    with pytest.raises(StudyError, match=r"1 failed; failed: simb-fixed_random-zeros-p1-bias-.*exists and is not a dir"):
        run_study("E3", out, [0], base(data_root), progress=False, cells=CELLS)
    assert (out / "report.md").exists()


@pytest.mark.parametrize("flags,message", [
    (["--address", "127.0.0.1:6379"], "--address '127.0.0.1:6379': only for executor 'ray' (give --executor ray too)"),
    (["--cpus-per-task", "2"], "--cpus-per-task 2.0: only for executor 'ray' (give --executor ray too)"),
    (["--max-retries", "1"], "--max-retries 1: only for executor 'ray' (give --executor ray too)"),
])
def test_ray_options_without_the_ray_executor_are_refused(flags, message, capsys):
    code = main(["study", "--experiment", "E3", "--protocol", "tiny", *flags])
    assert (code, capsys.readouterr().err) == (2, f"simb study: error: {message}\n")


def test_the_core_install_needs_no_ray(tmp_path):
    """The study, its command and the local executor work without Ray; --executor ray without it says what to install.
    (TorchRL imports ray where it is installed, so absence is simulated: `import ray` raises ImportError.)"""
    code = ("import sys\nsys.modules['ray'] = None\n"
            "import agents_free_training.study, agents_free_training.study_executors\n"
            "from agents_free_training.cli import main\n"
            "agents_free_training.study_executors.make_executor('local')\n"
            "sys.exit(main(['study', '--experiment', 'E3', '--protocol', 'tiny', '--executor', 'ray']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert (r.returncode, r.stderr) == (2, "simb study: error: --executor 'ray': the ray package is not installed "
                                           "here: pip install -e .[cluster]\n")


def test_ray_option_values_are_checked_before_anything_runs():
    pytest.importorskip("ray", reason="ray not installed (pip install -e .[cluster]); scripts/test.sh installs it")
    for kw, message in [({"cpus_per_task": 0}, "cpus_per_task=0: must be a number > 0"),
                        ({"gpus_per_task": -1.0}, "gpus_per_task=-1.0: must be a number >= 0"),
                        ({"max_retries": -1}, "max_retries=-1: must be a whole number >= 0"),
                        ({"address": " "}, "address=' ': must be a Ray cluster address")]:
        with pytest.raises(StudyError, match=re.escape(message)):
            make_executor("ray", **kw)
    ray_exec = make_executor("ray", cpus_per_task=2)
    assert ray_exec.config_overrides({"protocol": "tiny"})["threads"] == 2
    with pytest.raises(StudyError, match=r"threads=3: a Ray task's torch threads follow --cpus-per-task \(2, so 2\)"):
        ray_exec.config_overrides({"threads": 3})
    assert make_executor("ray").config_overrides({"threads": 3})["threads"] == 3  # no CPU request: --threads sets it
    assert make_executor("ray", cpus_per_task=0.5).config_overrides({})["threads"] == 1
    with pytest.raises(StudyError, match=r"device='cuda': a Ray task sees a GPU only when it asks for one"):
        run_study_jobs("E3", "/nonexistent/E3", [0], {"protocol": "tiny", "device": "cuda"}, cells=CELLS[:1],
                       executor=make_executor("ray"))
    with pytest.raises(StudyError, match=r"gpus_per_task=1: the runs train on device 'cpu'; give --device cuda"):
        run_study_jobs("E3", "/nonexistent/E3", [0], {"protocol": "tiny"}, cells=CELLS[:1],
                       executor=make_executor("ray", gpus_per_task=1))
    assert not Path("/nonexistent").exists()


def test_a_study_with_every_run_done_starts_no_ray(tmp_path, data_root, monkeypatch):
    """A finished study rerun with --executor ray starts no Ray instance: starting and stopping one costs seconds for
    nothing."""
    ray = pytest.importorskip("ray", reason="ray not installed (pip install -e .[cluster]); scripts/test.sh installs it")
    out = tmp_path / "E3"
    run_study_jobs("E3", out, [0], base(data_root, steps=1), progress=False, cells=CELLS[:1])

    def no_start(*a, **kw):
        raise AssertionError("Ray started with no run left to do")

    monkeypatch.setattr(ray, "init", no_start)
    summary = run_study_jobs("E3", out, [0], base(data_root, steps=1), progress=False, cells=CELLS[:1],
                             executor=make_executor("ray", cpus_per_task=1))
    assert [o.status for o in summary.outcomes] == ["done before"]


def closed_port() -> int:
    """A localhost port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, message", [
    ("", "must be a Ray cluster address"), (5, "must be a Ray cluster address"),
    ("headnode", "not host:port"), ("headnode:", "not host:port"), (":6379", "not host:port"),
    ("headnode:70000", "not host:port"), ("ray://headnode", "not host:port"),
])
def test_a_malformed_ray_address_is_refused_in_one_line(address, message):
    with pytest.raises(StudyError, match=re.escape(f"address={address!r}: ") + ".*" + re.escape(message)):
        check_ray_address(address)


def test_a_ray_address_where_nothing_listens_is_refused_at_once(capsys):
    """ray.init would retry an unreachable head for minutes; the command says so in one line before it starts."""
    port = closed_port()
    with pytest.raises(StudyError, match=rf"address='ray://127.0.0.1:{port}': nothing answers there"):
        check_ray_address(f"ray://127.0.0.1:{port}")
    check_ray_address("auto")  # left to Ray, which looks up RAY_ADDRESS or this machine's cluster itself
    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        check_ray_address(f"127.0.0.1:{listening.getsockname()[1]}")
    code = main(["study", "--experiment", "E3", "--protocol", "tiny", "--executor", "ray", "--address",
                 f"127.0.0.1:{port}", "--out", "/nonexistent/E3"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"simb study: error: --address '127.0.0.1:{port}': nothing answers there"), err
    assert not Path("/nonexistent").exists()


def test_a_dataset_whose_generator_finishes_during_the_refusal_is_used(tmp_path, monkeypatch):
    """Refused as in use, then the holder finishes before is_locked looks: the study tries again instead of
    failing on a dataset that is now ready; a refusal that never goes away (a lock of this process) still fails."""
    from agents_free_training import study_executors
    from agents_free_training.run_config import resolve_config
    from kernels import SimbError

    cfg = resolve_config({"protocol": "tiny", "data_root": str(tmp_path)})
    calls = []

    def refused_once(c, split, progress):
        calls.append(split)
        if len(calls) == 1:
            raise SimbError(f"{tmp_path}: in use by another simb process (pid 1 on h: generating since now); wait")

    monkeypatch.setattr(study_executors, "ensure_dataset", refused_once)
    study_executors.ensure_datasets([cfg], progress=False)
    assert calls == ["train", "train", "test"]

    def always_refused(c, split, progress):
        calls.append(split)
        raise SimbError(f"{tmp_path}: in use by another simb process (pid {os.getpid()}); wait")

    calls.clear()
    monkeypatch.setattr(study_executors, "ensure_dataset", always_refused)
    with pytest.raises(SimbError, match="in use by another simb process"):
        study_executors.ensure_datasets([cfg], progress=False)
    assert calls == ["train"] * 4
