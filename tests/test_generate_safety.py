"""The dataset generator, verify and show under hostile use: nothing of the user's deleted, nothing replaced
before the new dataset is complete, read-only verify, disk full, worker death, locks, stale generators, one-line errors."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from envs.datasets import executors, verify, write
from envs.datasets import format as dataset_format
from kernels import SimbError, preset, videos
from envs.dir_lock import DirLock
from full_disk import tmpfs

KEYS = ["pixels", "boxes", "position", "velocity", "ball_mask", "env_mask", "borders", "bar_center", "seed", "scene_index"]
SIMB = dict(scene_config=preset("simb"), preset_name="simb", split="train", seed=0, progress=False)


def small(root, **kw):
    """A small SimB dataset (4 videos x 3 frames, chunks of 2) unless told otherwise."""
    args = {**SIMB, "videos": 4, "frames": 3, "chunk_size": 2, **kw}
    return write.generate_dataset(root, **args)


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file's bytes and mtime under root (but the lock file, which each generate run rewrites)."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".simb.lock"}


def assert_matches_direct_render(root: Path, cfg=None, seed=0, split="train"):
    meta = dataset_format.read_meta(root)
    td = TensorDict.load_memmap(root)
    direct = videos.render_videos(cfg or preset(meta["preset"]), seed, split, 0, meta["videos"], meta["frames"])
    for k in KEYS:
        assert torch.equal(td[k], direct[k]), k


def one_line(e: BaseException) -> str:
    msg = str(e)
    assert "\n" not in msg, msg
    return msg


# --- item 2 and 14: validate before touching anything; replace only when the new dataset is complete -------------
def test_force_with_unplaceable_balls_keeps_the_old_dataset(tmp_path):
    root = small(tmp_path / "d")
    before = snapshot(root)
    cfg = preset("simb", num_balls=20, radius=6.0)  # passes the packing bound, but no scene can be placed
    with pytest.raises(SimbError, match="could not place 20 balls") as e:
        write.generate_dataset(root, **{**SIMB, "scene_config": cfg}, videos=2, frames=3, force=True)
    one_line(e.value)
    assert snapshot(root) == before and verify.verify_dataset(root).ok
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # no staging directory left beside it


def test_unplaceable_balls_leave_no_shell(tmp_path):
    cfg = preset("simb", num_balls=20, radius=6.0)
    with pytest.raises(SimbError, match="could not place"):
        write.generate_dataset(tmp_path / "new", **{**SIMB, "scene_config": cfg}, videos=2, frames=3)
    assert not (tmp_path / "new").exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SimbError, match="could not place"):
        write.generate_dataset(tmp_path / "empty", **{**SIMB, "scene_config": cfg}, videos=2, frames=3)
    assert list((tmp_path / "empty").iterdir()) == []


def test_forced_regeneration_replaces_the_old_dataset_only_when_complete(tmp_path, monkeypatch):
    root = small(tmp_path / "d")
    before = snapshot(root)
    real = executors._generate_chunk
    calls = []

    def dying(job):
        if len(calls) == 1:
            raise KeyboardInterrupt  # as if killed after one chunk of the new dataset
        calls.append(job[2])
        return real(job)

    monkeypatch.setattr(executors, "_generate_chunk", dying)
    with pytest.raises(KeyboardInterrupt):
        small(root, videos=6, force=True)
    assert snapshot(root) == before and verify.verify_dataset(root).ok  # the old dataset is untouched
    monkeypatch.setattr(executors, "_generate_chunk", real)
    small(root, videos=6, force=True)  # the same command finishes the replacement
    meta = dataset_format.read_meta(root)
    assert meta["complete"] and meta["videos"] == 6 and verify.verify_dataset(root).ok
    assert_matches_direct_render(root)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


# --- item 3: never delete what simb did not write ------------------------------------------------------------------
def test_force_never_deletes_foreign_files(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    (user / "thesis").mkdir()
    for force in (False, True):
        with pytest.raises(SimbError) as e:
            small(user, force=force)
        msg = one_line(e.value)
        assert msg.startswith("out_dir=") and "notes.txt" in msg and "thesis" in msg, msg
    assert (user / "notes.txt").read_text() == "mine" and (user / "thesis").is_dir()
    assert sorted(p.name for p in user.iterdir()) == ["notes.txt", "thesis"]
    # A simb dataset with a file of the user's in it is not replaced either.
    root = small(tmp_path / "d")
    (root / "README.txt").write_text("my notes on this dataset")
    with pytest.raises(SimbError, match="README.txt"):
        small(root, videos=6, force=True)
    assert (root / "README.txt").exists() and verify.verify_dataset(root).ok


# --- item 4 and 13: fingerprint, stale datasets, which parameters differ ------------------------------------------
def test_fingerprint_is_recorded_and_mismatches_are_listed(tmp_path):
    root = small(tmp_path / "d")
    meta = dataset_format.read_meta(root)
    fp = dataset_format.generator_fingerprint()
    assert meta["generator_fingerprint"] == fp and len(fp) == 64 and dataset_format.generator_fingerprint() == fp
    assert dataset_format.dataset_mismatch(meta, preset="simb", scene_config=preset("simb"), height=64, width=64, frames=3,
                                num_balls=3, videos=4) == []
    diffs = dataset_format.dataset_mismatch(meta, preset="simb-border", scene_config=preset("simb-border"), height=96, frames=40,
                                 num_balls=3, fingerprint="f" * 64)
    assert "preset: dataset has 'simb', expected 'simb-border'" in diffs
    assert "height: dataset has 64, expected 96" in diffs
    assert "width: dataset has 64, expected 192" in diffs
    assert "border_range: dataset has [0, 0], expected [0, 15]" in diffs
    assert "frames: dataset has 3, expected 40" in diffs
    assert any(d.startswith(f"generator_fingerprint: dataset has {fp[:12]}") for d in diffs), diffs
    assert len([d for d in diffs if d.startswith("height:")]) == 1  # not listed twice
    assert dataset_format.dataset_mismatch(None, frames=3) == ["dataset: not a simb dataset (no simb metadata)"]


def test_other_parameters_are_named(tmp_path):
    root = small(tmp_path / "d")
    with pytest.raises(SimbError) as e:
        small(root, videos=5, frames=4)
    msg = one_line(e.value)
    assert "videos: dataset has 4, expected 5" in msg and "frames: dataset has 3, expected 4" in msg, msg
    assert "force" in msg


def test_stale_dataset_is_refused_in_one_line(tmp_path):
    root = small(tmp_path / "d")
    import json

    td_meta = json.loads((root / "meta.json").read_text())
    td_meta["simb"]["generator_fingerprint"] = "0" * 64  # as if made by older kernels
    (root / "meta.json").write_text(json.dumps(td_meta))
    with pytest.raises(SimbError) as e:
        small(root)
    msg = one_line(e.value)
    assert "stale" in msg and "000000000000" in msg and "force" in msg, msg
    small(root, force=True)
    assert dataset_format.read_meta(root)["generator_fingerprint"] == dataset_format.generator_fingerprint() and verify.verify_dataset(root).ok


# --- item 7 and 9: verify is read-only; show refuses what is not there --------------------------------------------
def test_verify_of_a_truncated_file_changes_nothing(tmp_path):
    root = small(tmp_path / "d")
    os.truncate(root / "pixels.memmap", 1000)
    before = snapshot(root)
    rep = verify.verify_dataset(root)
    assert not rep.ok and "pixels.memmap" in rep.message and "truncated" in rep.message and "\n" not in rep.message
    assert snapshot(root) == before
    assert os.path.getsize(root / "pixels.memmap") == 1000


def test_verify_and_show_on_a_read_only_mount(tmp_path, capsys):
    from agents_free_training.cli import main

    with tmpfs(tmp_path / "mnt", "8m") as mnt:
        root = small(mnt / "d")
        os.truncate(root / "boxes.memmap", 10)
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        assert main(["verify", str(root)]) == 2  # damaged files: refused, as by every reader
        cap = capsys.readouterr()
        lines = (cap.out + cap.err).strip().splitlines()
        assert len(lines) == 1 and "boxes.memmap" in lines[0] and "truncated" in lines[0], lines
        assert os.path.getsize(root / "boxes.memmap") == 10
        assert main(["show", str(root), "--out", str(tmp_path / "s.png")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "boxes.memmap" in err[0], err


def test_show_refuses_truncated_and_never_generated_videos(tmp_path, monkeypatch):
    from envs.datasets.show import show_video

    root = small(tmp_path / "d")
    os.truncate(root / "pixels.memmap", 100)
    with pytest.raises(SimbError) as e:
        show_video(root, 1, tmp_path / "a.png")
    msg = one_line(e.value)
    assert "video=1" in msg and "pixels.memmap" in msg and "truncated" in msg, msg
    assert not (tmp_path / "a.png").exists() and os.path.getsize(root / "pixels.memmap") == 100

    real = executors._generate_chunk
    monkeypatch.setattr(executors, "_generate_chunk", lambda job: real(job) if job[2] == 0 else (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        small(tmp_path / "part")
    show_video(tmp_path / "part", 1, tmp_path / "ok.png")  # chunk 0 is there
    with pytest.raises(SimbError) as e:
        show_video(tmp_path / "part", 2, tmp_path / "b.png")
    msg = one_line(e.value)
    assert "video=2" in msg and "not generated" in msg and "1 of 2 chunk" in msg, msg
    assert not (tmp_path / "b.png").exists()


@pytest.mark.parametrize("frames,scale,out,needle", [
    (0, None, "s.png", "frames=0: must be an integer >= 1"),
    (-3, None, "s.png", "frames=-3: must be an integer >= 1"),
    (4, 0, "s.png", "scale=0: must be an integer >= 1"),
    (4, None, "s.jpg", "must end in .png"),
])
def test_show_bad_arguments(tmp_path, frames, scale, out, needle):
    from envs.datasets.show import show_video

    root = small(tmp_path / "d")
    with pytest.raises(SimbError) as e:
        show_video(root, 0, tmp_path / out, frames=frames, scale=scale)
    assert needle in one_line(e.value)


def test_show_and_verify_of_what_is_not_a_dataset(tmp_path):
    from envs.datasets.show import show_video

    for target in (tmp_path / "nothing", tmp_path):
        with pytest.raises(SimbError, match="root=.*not a simb dataset"):
            verify.verify_dataset(target)
        with pytest.raises(SimbError, match="root=.*not a simb dataset"):
            show_video(target, 0, tmp_path / "x.png")


# --- item 8, 9, 12: disk full and requests larger than the disk ----------------------------------------------------
def test_request_larger_than_the_free_space_is_refused(tmp_path):
    with pytest.raises(SimbError) as e:
        write.generate_dataset(tmp_path / "huge", **SIMB, videos=1_000_000_000, frames=100)
    msg = one_line(e.value)
    assert "free" in msg and "PB" in msg and "needs" in msg, msg
    assert not (tmp_path / "huge").exists()


def test_chunk_larger_than_the_memory_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(write, "_memory_available", lambda: 100_000)  # a chunk of 2 SimB videos x 3 frames is ~100 kB
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d", workers=2)
    msg = one_line(e.value)
    assert msg.startswith("chunk_size=2: ") and "of memory per worker" in msg and "100 kB is available" in msg, msg
    assert not (tmp_path / "d").exists()


def test_disk_full_while_writing_is_one_line_and_resumable(tmp_path, monkeypatch):
    with tmpfs(tmp_path / "mnt", "2m") as mnt:
        # 10 videos x 8 frames of 64 x 64 is 1.3 MB of frames and masks: 2 MB holds it, unless something else is there.
        filler = mnt / "filler"
        filler.write_bytes(b"\1" * (1400 << 10))
        with pytest.raises(SimbError) as e:
            small(mnt / "d", videos=10, frames=8, chunk_size=2)
        msg = one_line(e.value)
        assert "free" in msg and "needs" in msg, msg  # refused before writing, both numbers named
        assert not (mnt / "d").exists()

        # Now let the free-space check pass (as if the space went while writing): the write fails with ENOSPC.
        real = write.shutil.disk_usage
        monkeypatch.setattr(write.shutil, "disk_usage", lambda p: real(p)._replace(free=1 << 40))
        for workers in (1, 2):
            with pytest.raises(SimbError) as e:
                small(mnt / "d", videos=10, frames=8, chunk_size=2, workers=workers)
            msg = one_line(e.value)
            assert "No space left on device" in msg and "rerun" in msg, msg
            assert not list(mnt.rglob("*.tmp"))
            rep = verify.verify_dataset(mnt / "d")
            assert rep.bad_chunks == [] and not rep.complete  # finished chunks stay valid
        filler.unlink()
        small(mnt / "d", videos=10, frames=8, chunk_size=2)  # the same command resumes
        assert verify.verify_dataset(mnt / "d").ok
        assert_matches_direct_render(mnt / "d")


def test_a_dead_worker_is_an_error_not_a_hang(tmp_path):
    import multiprocessing as mp
    import signal

    result = {}

    def run():
        try:
            small(tmp_path / "d", videos=40, frames=30, chunk_size=1, workers=2)
            result["ok"] = True
        except BaseException as e:  # noqa: BLE001 - reported below
            result["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    deadline = time.time() + 60
    while time.time() < deadline and not list((tmp_path / "d" / "chunks").glob("*.json")):
        time.sleep(0.02)
    victims = [p for p in mp.active_children() if p.pid]
    assert victims, "no worker processes seen"
    os.kill(victims[0].pid, signal.SIGKILL)
    t.join(90)
    assert not t.is_alive(), "generate_dataset hangs after a worker died"
    err = result.get("error")
    assert isinstance(err, SimbError), result
    assert "worker" in one_line(err) and "rerun" in str(err)
    assert verify.verify_dataset(tmp_path / "d").bad_chunks == []


# --- item 9 and 13: paths that cannot hold a dataset -----------------------------------------------------------
@pytest.mark.parametrize("out,needle", [("/proc/simb-x", "/proc"), ("/sys/simb-x", "/sys")])
def test_pseudo_file_systems_are_refused(out, needle):
    with pytest.raises(SimbError) as e:
        write.generate_dataset(out, **SIMB, videos=2, frames=2)
    msg = one_line(e.value)
    assert msg.startswith(f"out_dir='{out}'") and needle in msg and "Errno" not in msg, msg


def test_file_too_large_leaves_nothing(tmp_path, monkeypatch):
    """A file-system limit hit while creating the files ("File too large") leaves no shell behind."""
    import errno

    def too_large(self, *a, **k):
        (tmp_path / "d" / "pixels.memmap").write_bytes(b"")  # what tensordict leaves when the truncate fails
        raise OSError(errno.EFBIG, "File too large")

    monkeypatch.setattr(TensorDict, "memmap_like", too_large)
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d")
    assert "File too large" in one_line(e.value)
    assert not (tmp_path / "d").exists()


# --- item 10: one generator per dataset directory ------------------------------------------------------------------
def test_a_second_generator_on_the_same_directory_is_refused(tmp_path):
    (tmp_path / "d").mkdir()
    with DirLock(tmp_path / "d", "generating a dataset"):
        with pytest.raises(SimbError) as e:
            small(tmp_path / "d")
        msg = one_line(e.value)
        assert "in use by another simb process" in msg and f"pid {os.getpid()}" in msg, msg
    small(tmp_path / "d")
    assert verify.verify_dataset(tmp_path / "d").ok


def test_a_generator_beaten_to_the_directory_it_made_leaves_the_winners_files(tmp_path, monkeypatch):
    """Two generators start on one new directory: the first makes it, the second locks it first and writes. The
    first, refused, must not delete what the second is writing (it removed every simb file in 'its' directory)."""
    d = tmp_path / "new"
    real = DirLock.acquire

    def beaten(self):  # the other process got here between our mkdir and our lock
        if self.path.parent != d:
            return real(self)
        winner = real(DirLock(d, "the other generator"))
        small(tmp_path / "elsewhere")
        for name in ("meta.json", "pixels.memmap"):
            shutil.copy(tmp_path / "elsewhere" / name, d / name)  # its files, half written
        (d / "chunks").mkdir()
        try:
            return real(self)  # refused: the other process holds it
        finally:
            winner.release()

    monkeypatch.setattr(write.DirLock, "acquire", beaten)
    with pytest.raises(SimbError, match="in use by another simb process"):
        small(d)
    assert {p.name for p in d.iterdir()} == {"meta.json", "pixels.memmap", "chunks", ".simb.lock"}


# --- messages name fields, not flags ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kw,message", [
    (dict(videos=0), "videos=0: must be an integer >= 1"),
    (dict(videos=2.5), "videos=2.5: must be an integer >= 1"),
    (dict(videos=True), "videos=True: must be an integer >= 1"),
    (dict(frames=-1), "frames=-1: must be an integer >= 1"),
    (dict(workers=0), "workers=0: must be an integer >= 1"),
    (dict(seed=-1), "seed=-1: must be an integer in [0, 2**32)"),
    (dict(seed=2**32), "seed=4294967296: must be an integer in [0, 2**32)"),
    (dict(chunk_size=0), "chunk_size=0: must be an integer >= 1"),
    (dict(split="dev"), "split='dev': unknown"),
])
def test_library_messages_name_fields(tmp_path, kw, message):
    with pytest.raises(SimbError) as e:
        small(tmp_path / "d", **kw)
    assert one_line(e.value).startswith(message)
    assert not (tmp_path / "d").exists()


def test_load_scene_config_is_gone():
    assert not hasattr(write, "load_scene_config")
