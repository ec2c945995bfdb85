"""Generation in shards: any split into shards, run in any order or at once as separate processes, gives
the bytes, checksums and metadata of one process; a killed shard resumes; bad --shard values are one line; a dataset
missing a shard is incomplete everywhere (verify, read_video, training); chunks as Ray tasks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from envs.datasets import verify, write
from envs.datasets import format as dataset_format
from kernels import SimbError, preset
from envs.dir_lock import DirLock, SharedDirLock

from cli_kill import kill_generate_mid_run

SIMB = dict(scene_config=preset("simb"), preset_name="simb", split="train", seed=4, progress=False)
CLI = [sys.executable, "-m", "agents_free_training.cli"]


def small(root, **kw):
    """5 SimB videos x 3 frames in chunks of 1 (5 chunks: uneven over 2, 3 and 4 shards) unless told otherwise."""
    return write.generate_dataset(root, **{**SIMB, "videos": 5, "frames": 3, "chunk_size": 1, **kw})


def tree(root: Path) -> dict[str, bytes]:
    """Every file's bytes under root (not the lock file); meta.json without the run's wall time, keys in order."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".simb.lock":
            data = p.read_bytes()
            if p.name == "meta.json":
                meta = json.loads(data)
                assert meta["simb"].pop("wall_time_s_last_run") >= 0
                data = json.dumps(meta).encode()
            out[str(p.relative_to(root))] = data
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, bytes]:
    return tree(small(tmp_path_factory.mktemp("one") / "d"))


def one_line(e: BaseException) -> str:
    assert "\n" not in str(e), str(e)
    return str(e)


# --- which chunks a shard writes -------------------------------------------------------------------------------
def test_shards_partition_the_chunks():
    for chunks in (1, 2, 5, 7, 12):
        for n in range(1, 9):
            parts = [write.shard_chunks(chunks, (i, n)) for i in range(1, n + 1)]
            assert [c for p in parts for c in p] == list(range(chunks)), (chunks, n)
            assert max(map(len, parts)) - min(map(len, parts)) <= 1


# --- same bytes, any split, any order --------------------------------------------------------------------------
@pytest.mark.parametrize("n,order", [(1, [1]), (2, [1, 2]), (2, [2, 1]), (3, [3, 1, 2]), (4, [2, 4, 1, 3]),
                                     (7, [5, 1, 7, 2, 6, 3, 4])])
def test_any_split_in_any_order_gives_the_bytes_of_one_process(tmp_path, reference, n, order):
    root = tmp_path / "d"
    owning = {i for i in order if write.shard_chunks(5, (i, n))}  # 7 shards of 5 chunks: two have none
    for k, i in enumerate(order):
        small(root, shard=(i, n))
        assert dataset_format.read_meta(root)["complete"] == owning.issubset(order[:k + 1])  # once every chunk's shard ran
    assert tree(root) == reference
    assert verify.verify_dataset(root).ok


def test_shards_with_default_chunks_match_one_process(tmp_path):
    kw = dict(videos=6, frames=2, chunk_size=None)
    one = tree(small(tmp_path / "one", **kw))
    small(tmp_path / "d", shard=(2, 2), **{**kw, "chunk_size": 2})  # then a shard of another layout:
    with pytest.raises(SimbError, match="chunk_size: dataset has 2, expected 3"):
        small(tmp_path / "d", shard=(1, 2), **{**kw, "chunk_size": 3})
    small(tmp_path / "d2", shard=(1, 2), **kw)
    small(tmp_path / "d2", shard=(2, 2), **kw)
    assert tree(tmp_path / "d2") == one


def _shard_process(root: str, i: int, n: int, barrier, out) -> None:
    from agents_free_training.cli import main

    barrier.wait()  # all shards start at the same moment, on a directory that does not exist yet
    sys.stdout = sys.stderr = open(out, "w")  # what it said, errors included, for the test to read
    code = main(["generate", "--preset", "simb", "--videos", "5", "--frames", "3", "--seed", "4", "--chunk-size", "1",
                 "--out", root, "--shard", f"{i}/{n}"])
    sys.stdout.close()
    os._exit(code)


@pytest.mark.parametrize("n", [3, 2])
def test_shards_as_concurrent_processes_give_the_bytes_of_one_process(tmp_path, reference, n):
    """n shard processes (forked: one import for all) started together through the CLI: one creates the files,
    the others wait and join, the one that finds every chunk finished completes the metadata, exactly once."""
    import multiprocessing as mp

    import agents_free_training.cli  # noqa: F401 - imported once here, not in each forked shard
    import envs.datasets.write  # noqa: F401 - the CLI imports it lazily, in the command

    ctx = mp.get_context("fork")
    root = tmp_path / "new" / "d"
    barrier = ctx.Barrier(n)
    procs = [ctx.Process(target=_shard_process, args=(str(root), i, n, barrier, tmp_path / f"out{i}"))
             for i in range(1, n + 1)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    said = [(tmp_path / f"out{i}").read_text() if (tmp_path / f"out{i}").exists() else "" for i in range(1, n + 1)]
    assert [p.exitcode for p in procs] == [0] * n, said
    assert sum("the dataset is complete (5 chunk(s))" in t for t in said) == 1, said
    # The others finished before every chunk was (or after the dataset was completed, if they reached the last
    # locked section later): what each says is what it saw under the lock, not what the directory shows afterwards.
    assert sum("finished: the dataset is complete once every shard has run" in t
               or "another shard had already completed the dataset" in t for t in said) == n - 1, said
    assert tree(root) == reference
    assert verify.verify_dataset(root).ok


def test_a_shard_reports_what_it_saw_not_what_another_shard_did_after(tmp_path, monkeypatch, capsys):
    """The CI defect: shard 1 of 2 released its lock, shard 2 completed the dataset, and only then did shard 1's
    report look at the directory and claim the dataset complete, so two shards said they completed it."""
    import agents_free_training.cli.commands as commands
    from agents_free_training.cli import main

    real = commands.generate_dataset

    def then_the_other_shard(*args, **kw):
        root = real(*args, **kw)  # shard 1/2 has finished and released its lock; before it reports, shard 2 runs
        small(root, shard=(2, 2))
        return root

    monkeypatch.setattr(commands, "generate_dataset", then_the_other_shard)
    root = tmp_path / "d"
    assert main(["generate", "--preset", "simb", "--videos", "5", "--frames", "3", "--seed", "4", "--chunk-size", "1",
                 "--out", str(root), "--shard", "1/2"]) == 0
    said = capsys.readouterr().out
    assert "2 of 5 chunk(s) finished: the dataset is complete once every shard has run" in said, said
    assert dataset_format.read_meta(root)["complete"]  # shard 2 did complete it


# --- a killed shard resumes ------------------------------------------------------------------------------------
def test_a_killed_shard_resumes(tmp_path):
    # Killed as it marks its third chunk (kill_generate_mid_run dies at that rename, whatever the machine's load).
    args = ["generate", "--preset", "simb", "--videos", "48", "--frames", "100", "--seed", "5", "--chunk-size", "2",
            "--quiet"]
    full = write.generate_dataset(tmp_path / "full", preset("simb"), "simb", "train", 48, 100, 5, chunk_size=2,
                                progress=False)
    part = tmp_path / "part"
    done = kill_generate_mid_run([*args, "--shard", "1/2"], part)
    assert len(done) == 2 and max(done) < 12, done  # killed mid-way, inside its share (chunks 0-11)
    kw = dict(videos=48, frames=100, seed=5, chunk_size=2)
    write.generate_dataset(part, **{**SIMB, **kw}, shard=(2, 2))
    assert not dataset_format.read_meta(part)["complete"]
    write.generate_dataset(part, **{**SIMB, **kw}, shard=(1, 2))  # the killed shard's command again
    assert tree(part) == tree(full)


def test_a_shard_killed_while_creating_the_files_is_recovered(tmp_path, reference, monkeypatch):
    real = write._Target.create

    def dies(self, keep_lock=False):
        real(self, keep_lock)
        (self.root / "meta.json").write_text("{}")  # as if killed before our metadata was written
        raise KeyboardInterrupt

    monkeypatch.setattr(write._Target, "create", dies)
    with pytest.raises(KeyboardInterrupt):
        small(tmp_path / "d", shard=(1, 2))
    monkeypatch.setattr(write._Target, "create", real)
    small(tmp_path / "d", shard=(2, 2))
    small(tmp_path / "d", shard=(1, 2))
    assert tree(tmp_path / "d") == reference


# --- bad values ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["0/2", "3/2", "a/b", "-1/2", "1/0", "1", "1/2/3", "", "1.5/2", "2/-2"])
def test_bad_shard_values_are_one_line_naming_the_value(tmp_path, capsys, value):
    from agents_free_training.cli import main

    out = tmp_path / "out"
    assert main(["generate", "--videos", "2", "--frames", "2", "--out", str(out), "--shard", value]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"--shard {value!r}: must be I/N" in lines[0] and "1 <= I <= N" in lines[0], lines
    assert not out.exists()


@pytest.mark.parametrize("shard", [(0, 2), (3, 2), (1, 0), (-1, 2), (1.0, 2), (True, 1), "1/2", (1, 2, 3)])
def test_bad_shard_arguments_of_the_library(tmp_path, shard):
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d", shard=shard)
    assert one_line(e.value).startswith(f"shard={shard!r}: must be I/N")
    assert not (tmp_path / "d").exists()


def test_shard_with_force_or_other_parameters_is_refused(tmp_path):
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d", shard=(1, 2), force=True)
    assert one_line(e.value).startswith("shard=1/2: cannot be combined with force=True")
    assert not (tmp_path / "d").exists()
    small(tmp_path / "d", shard=(1, 2))
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d", shard=(2, 2), videos=6)
    msg = one_line(e.value)
    assert "videos: dataset has 5, expected 6" in msg and "same arguments" in msg, msg
    assert not dataset_format.read_meta(tmp_path / "d")["complete"]


def test_unplaceable_balls_in_a_shard_leave_nothing(tmp_path):
    cfg = preset("simb", num_balls=20, radius=6.0)
    with pytest.raises(SimbError, match="could not place"):
        small(tmp_path / "new", scene_config=cfg, shard=(2, 2))
    assert not (tmp_path / "new").exists()


# --- incomplete is incomplete ----------------------------------------------------------------------------------
def test_a_dataset_missing_a_shard_is_incomplete_everywhere(tmp_path, capsys):
    from agents_free_training.batches import ensure_dataset
    from agents_free_training.errors import StudyError
    from agents_free_training.run_config import resolve_config
    from envs.datasets.show import show_video

    root = tmp_path / "d"
    kw = dict(videos=6, frames=40, chunk_size=2)  # 3 chunks; 40 frames so a training run could use it
    small(root, shard=(1, 3), **kw)
    small(root, shard=(3, 3), **kw)
    rep = verify.verify_dataset(root)
    assert not rep.ok and not rep.complete and rep.bad_chunks == []
    assert "incomplete, 1 of 3 chunk(s) not generated yet (chunks 1)" in rep.message, rep.message
    from agents_free_training.cli import main

    assert main(["verify", str(root)]) == 1
    assert "incomplete" in capsys.readouterr().out
    with pytest.raises(SimbError, match="video=2: not generated yet"):
        show_video(root, 2, tmp_path / "s.png")
    cfg = resolve_config({"protocol": "tiny", "data_root": str(tmp_path / "cache"), "threads": 1,
                          "train_data": str(root)})
    with pytest.raises(StudyError) as e:
        ensure_dataset(cfg, "train", progress=False)
    assert "complete: dataset has false, expected true" in one_line(e.value)
    small(root, shard=(2, 3), **kw)
    assert verify.verify_dataset(root).ok and ensure_dataset(cfg, "train", progress=False) == root


def test_every_chunk_finished_but_not_marked_complete(tmp_path, reference, monkeypatch):
    """Where no shard saw every chunk finished (it was stopped first), verify says so and any shard completes it."""
    monkeypatch.setattr(write._Target, "finish", lambda self, t0: None)
    small(tmp_path / "d", shard=(1, 2))
    small(tmp_path / "d", shard=(2, 2))
    monkeypatch.undo()
    rep = verify.verify_dataset(tmp_path / "d")
    assert not rep.ok and "all 5 chunk(s) are finished but the dataset was not marked complete" in rep.message
    small(tmp_path / "d", shard=(1, 2))
    assert tree(tmp_path / "d") == reference


# --- locks: shards share, plain runs exclude ----------------------------------------------------------------------
HOLD = """
import fcntl, json, os, sys, time
fd = os.open(os.path.join(sys.argv[1], ".simb.lock"), os.O_RDWR | os.O_CREAT)
{lock}
os.ftruncate(fd, 0)
os.write(fd, json.dumps({{"pid": os.getpid(), "host": "h", "purpose": "a test holder", "since": "now"}}).encode())
print("held", flush=True)
{then}
time.sleep(60)
"""
LOCKS = {  # the protocol of envs.dir_lock, by plain fcntl (a process that starts in milliseconds)
    "exclusive": "fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)",  # DirLock: the whole file
    "shared": "fcntl.lockf(fd, fcntl.LOCK_SH | fcntl.LOCK_NB, 1, 0)",  # SharedDirLock: byte 0 shared
    "section": "fcntl.lockf(fd, fcntl.LOCK_SH | fcntl.LOCK_NB, 1, 0); fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, 1)",
}


def hold_in_another_process(directory: Path, kind: str, then: str = "") -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD.format(lock=LOCKS[kind], then=then), str(directory)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def can_lock_in_another_process(directory: Path, kind: str) -> bool:
    code = f"import fcntl, os, sys; fd = os.open(os.path.join(sys.argv[1], '.simb.lock'), os.O_RDWR); {LOCKS[kind]}"
    return subprocess.run([sys.executable, "-c", code, str(directory)], capture_output=True).returncode == 0


def test_shards_share_the_lock_and_plain_runs_exclude_them(tmp_path, reference):
    root = tmp_path / "d"
    root.mkdir()
    p = hold_in_another_process(root, "shared")  # a shard running elsewhere
    try:
        with pytest.raises(SimbError) as e:
            small(root)  # a plain run is refused while a shard runs
        assert "in use by another simb process" in one_line(e.value) and "a test holder" in str(e.value)
        for i in (1, 2):
            small(root, shard=(i, 2))  # shards run beside it
    finally:
        p.kill()
        p.wait()
    assert tree(root) == reference
    p = hold_in_another_process(root, "exclusive")  # a plain run elsewhere
    try:
        with pytest.raises(SimbError, match="in use by another simb process"):
            small(root, shard=(1, 2))
    finally:
        p.kill()
        p.wait()


def test_in_process_locks_do_not_drop_each_other(tmp_path):
    """A refused second lock in the same process does not open and close the lock file: closing it would drop every
    POSIX lock the process holds on it, and another process could then take the directory."""
    for first, second in ((DirLock, DirLock), (DirLock, SharedDirLock), (SharedDirLock, DirLock)):
        d = tmp_path / f"{first.__name__}-{second.__name__}"
        d.mkdir()
        with first(d, "first"):
            with pytest.raises(SimbError, match=f"in use by another simb process .pid {os.getpid()} .*first since"):
                second(d, "second").acquire()
            assert not can_lock_in_another_process(d, "exclusive")
        assert can_lock_in_another_process(d, "exclusive")


def test_the_setup_section_waits_for_another_process(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    # the holder leaves the section when told (a line on its stdin), not after a fixed time a loaded machine can
    # spend on starting the processes below
    p = hold_in_another_process(d, "section", then="sys.stdin.readline(); fcntl.lockf(fd, fcntl.LOCK_UN, 1, 1); "
                                                    "print('out', flush=True)")
    try:
        assert can_lock_in_another_process(d, "shared") and not can_lock_in_another_process(d, "exclusive")
        with SharedDirLock(d, "me", wait_s=0.2) as lock:
            with pytest.raises(SimbError, match="held its setup step for over 0.2 s"):
                with lock.section():
                    pass
        t0 = time.monotonic()
        threading.Timer(0.5, lambda: (p.stdin.write("\n"), p.stdin.flush())).start()
        with SharedDirLock(d, "me") as lock:
            with lock.section():
                waited = time.monotonic() - t0
        assert p.stdout.readline().strip() == "out" and waited > 0.3
    finally:
        p.kill()
        p.wait()


# --- executors -------------------------------------------------------------------------------------------------
def test_executor_ray_without_ray_is_one_line(tmp_path, capsys, monkeypatch):
    from agents_free_training.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "out"
    assert main(["generate", "--videos", "2", "--frames", "2", "--out", str(out), "--executor", "ray"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--executor 'ray'" in lines[0] and "pip install -e .[cluster]" in lines[0], lines
    assert not out.exists()
    with pytest.raises(SimbError, match="executor='dask': unknown; choose one of local, ray"):
        small(out, executor="dask")


def test_executor_ray_gives_the_bytes_of_one_process(tmp_path, reference, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    small(tmp_path / "d", shard=(2, 2))
    small(tmp_path / "d", shard=(1, 2), executor="ray", workers=1)  # starts a local Ray and stops it again
    assert not ray.is_initialized()
    assert tree(tmp_path / "d") == reference
