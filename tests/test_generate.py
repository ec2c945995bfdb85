"""The dataset generator: layout, determinism across workers and resume, refusals of bad input, and the CLI end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from envs.datasets import executors, verify, write
from envs.datasets import format as dataset_format
from kernels import SimbError, preset, videos

from cli_kill import kill_generate_mid_run, kill_simb_at_rename

KEYS = ["pixels", "boxes", "position", "velocity", "ball_mask", "env_mask", "borders", "bar_center", "seed", "scene_index"]


def simb(*args, cwd=None, check=True):
    r = subprocess.run([sys.executable, "-m", "agents_free_training.cli", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True, timeout=300)
    if check and r.returncode != 0:
        raise AssertionError(f"simb {args} failed ({r.returncode}): {r.stderr}")
    return r


def assert_same_data(a: Path, b: Path):
    ta, tb = TensorDict.load_memmap(a), TensorDict.load_memmap(b)
    for k in KEYS:
        assert torch.equal(ta[k], tb[k]), k


def test_layout_and_meta(tmp_path):
    cfg = preset("simb-split")
    root = write.generate_dataset(tmp_path / "d", cfg, "simb-split", "train", videos=5, frames=7, seed=3, progress=False)
    td = TensorDict.load_memmap(root)
    assert td.batch_size == torch.Size([5])
    expect = {
        "pixels": ((5, 7, 96, 192, 3), torch.uint8),
        "boxes": ((5, 7, 3, 4), torch.float32),
        "position": ((5, 7, 3, 2), torch.float32),
        "velocity": ((5, 7, 3, 2), torch.float32),
        "ball_mask": ((5, 7, 96, 192), torch.uint8),
        "env_mask": ((5, 96, 192), torch.uint8),
    }
    for k, (shape, dtype) in expect.items():
        assert td[k].shape == shape and td[k].dtype == dtype, k
    meta = dataset_format.read_meta(root)
    assert meta["complete"] and meta["preset"] == "simb-split" and meta["seed"] == 3 and meta["videos"] == 5
    assert meta["scene_config"]["bar_center_range"] == [64, 128]
    assert len(meta["chunks"]) == -(-5 // meta["chunk_size"]) and meta["simb_version"]
    assert verify.verify_dataset(root).ok
    # Matches a direct render of the same videos.
    direct = videos.render_videos(cfg, 3, "train", 0, 5, 7)
    for k in KEYS:
        assert torch.equal(td[k], direct[k]), k


def test_train_and_test_splits_differ(tmp_path):
    cfg = preset("simb")
    a = videos.render_videos(cfg, 0, "train", 0, 50, 1)["position"][:, 0]
    b = videos.render_videos(cfg, 0, "test", 0, 50, 1)["position"][:, 0]
    assert (a[:, None] - b[None]).abs().amax((-1, -2)).min() > 1e-3


def test_workers_and_chunking_do_not_change_bytes(tmp_path):
    cfg = preset("simb-border")
    kw = dict(scene_config=cfg, preset_name="simb-border", split="test", videos=13, frames=6, seed=1, progress=False)
    one = write.generate_dataset(tmp_path / "one", workers=1, chunk_size=13, **kw)
    two = write.generate_dataset(tmp_path / "two", workers=2, chunk_size=3, **kw)
    assert_same_data(one, two)


def test_a_smaller_dataset_is_the_first_videos_of_a_larger_one(tmp_path):
    """Video i is a function of (seed, split, i) alone, so the scaling study's scenes axis nests: its 100- and
    1,000-video training sets are the first videos of its 10,000-video one (checked on those sets too: the 1,000
    videos equal the 10,000-video set's first 1,000, pixels and boxes). Small sizes here."""
    kw = dict(scene_config=preset("simb"), preset_name="simb", split="train", frames=5, seed=0, progress=False)
    small = TensorDict.load_memmap(write.generate_dataset(tmp_path / "small", videos=4, chunk_size=3, **kw))
    large = TensorDict.load_memmap(write.generate_dataset(tmp_path / "large", videos=11, chunk_size=5, **kw))
    for k in KEYS:
        assert torch.equal(small[k], large[k][:4]), k
    assert not torch.equal(large["pixels"][4], large["pixels"][0])


def test_resume_after_interruption_gives_same_bytes_and_keeps_finished_chunks(tmp_path, monkeypatch):
    cfg = preset("simb")
    kw = dict(scene_config=cfg, preset_name="simb", split="train", videos=10, frames=5, seed=2, chunk_size=2, progress=False)
    full = write.generate_dataset(tmp_path / "full", **kw)

    real = executors._generate_chunk
    calls = []

    def dying(job):
        if len(calls) == 3:
            raise KeyboardInterrupt  # as if killed after three chunks
        calls.append(job[2])
        return real(job)

    monkeypatch.setattr(executors, "_generate_chunk", dying)
    with pytest.raises(KeyboardInterrupt):
        write.generate_dataset(tmp_path / "part", **kw)
    assert not dataset_format.read_meta(tmp_path / "part")["complete"]
    assert not verify.verify_dataset(tmp_path / "part").ok
    markers = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "part" / "chunks").glob("*.json")}
    assert len(markers) == 3

    calls.clear()
    monkeypatch.setattr(executors, "_generate_chunk", lambda job: (calls.append(job[2]), real(job))[1])
    write.generate_dataset(tmp_path / "part", **kw)
    assert sorted(calls) == [3, 4]  # finished chunks are not regenerated
    for name, mtime in markers.items():
        assert (tmp_path / "part" / "chunks" / name).stat().st_mtime_ns == mtime
    assert_same_data(full, tmp_path / "part")
    assert verify.verify_dataset(tmp_path / "part").ok


def test_resume_after_kill_of_the_cli(tmp_path):
    """A real SIGKILL mid-run, then the same command: same bytes as an uninterrupted run."""
    args = ["generate", "--preset", "simb", "--videos", "24", "--frames", "40", "--seed", "5", "--chunk-size", "2", "--quiet"]
    simb(*args, "--out", tmp_path / "full")
    part = tmp_path / "part"
    assert kill_generate_mid_run(args, part) == [0, 1]  # killed mid-way: 2 of 12 chunks marked
    left = sorted(p.name for p in (part / "chunks").glob("*.tmp"))
    assert len(left) == 1 and left[0].startswith("000002.json."), left  # killed while marking chunk 2
    simb(*args, "--out", part)
    assert_same_data(tmp_path / "full", part)
    assert simb("verify", part).returncode == 0
    assert not list(part.rglob("*.tmp"))  # the temporary marker the kill left went with chunk 2's new one


def test_a_dataset_killed_while_marking_a_chunk_is_regenerated_with_force(tmp_path):
    """The temporary marker a SIGKILL leaves is simb's: --force replaces the dataset instead of refusing it as
    holding files simb did not write."""
    args = ["generate", "--preset", "simb", "--videos", "8", "--frames", "10", "--seed", "5", "--chunk-size", "2", "--quiet"]
    part = tmp_path / "part"
    assert kill_generate_mid_run(args, part, after_chunks=1) == [0]
    (part / "notes.txt").write_text("mine")  # a file simb did not write: still refused, and kept
    r = simb(*args, "--force", "--out", part, check=False)
    assert r.returncode == 2 and "holds files simb did not write (notes.txt)" in r.stderr, r.stderr
    (part / "notes.txt").unlink()
    simb(*args, "--force", "--out", part)
    simb(*args, "--out", tmp_path / "full")
    assert_same_data(tmp_path / "full", part)
    assert not list(part.rglob("*.tmp"))


def test_a_dataset_killed_while_writing_its_first_metadata_is_made_again(tmp_path):
    """Killed as it renames its first meta.json into place: the rerun names it an interrupted creation, and --force
    replaces it, the temporary meta.json included, instead of refusing a directory of files simb did not write."""
    args = ["generate", "--preset", "simb", "--videos", "4", "--frames", "10", "--seed", "5", "--chunk-size", "2", "--quiet"]
    part = tmp_path / "part"
    kill_simb_at_rename([*args, "--out", part], r"meta\.json", 1)
    assert [p.name for p in part.glob("meta.json.*.tmp")], sorted(p.name for p in part.iterdir())
    r = simb(*args, "--out", part, check=False)
    assert r.returncode == 2 and "its creation was interrupted); pass --force" in r.stderr, r.stderr
    simb(*args, "--force", "--out", part)
    simb(*args, "--out", tmp_path / "full")
    assert_same_data(tmp_path / "full", part)
    assert not list(part.rglob("*.tmp"))


def test_complete_dataset_is_not_overwritten_without_force(tmp_path):
    cfg = preset("simb")
    kw = dict(scene_config=cfg, preset_name="simb", split="train", frames=3, seed=0, progress=False)
    root = write.generate_dataset(tmp_path / "d", videos=4, **kw)
    before = TensorDict.load_memmap(root)["pixels"].clone()
    with pytest.raises(SimbError, match="other parameters .*videos: dataset has 4, expected 5.*pass force=True"):
        write.generate_dataset(root, videos=5, **kw)
    assert torch.equal(TensorDict.load_memmap(root)["pixels"], before)
    write.generate_dataset(root, videos=5, force=True, **kw)
    assert TensorDict.load_memmap(root).batch_size[0] == 5
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(SimbError, match="not empty and not a simb dataset .holds notes.txt."):
        write.generate_dataset(tmp_path / "other", videos=2, **kw)


def test_verify_reports_corruption(tmp_path):
    root = write.generate_dataset(tmp_path / "d", preset("simb"), "simb", "train", 6, 3, 0, chunk_size=2, progress=False)
    td = TensorDict.load_memmap(root)
    td["pixels"][3, 1, 5, 5, 0] ^= 1  # flip one bit of video 3 (chunk 1)
    rep = verify.verify_dataset(root)
    assert not rep.ok and rep.bad_chunks == [1] and "mismatch" in rep.message
    r = simb("verify", root, check=False)
    assert r.returncode == 1 and "chunk(s) [1]" in r.stdout


@pytest.mark.parametrize(
    "args,message",
    [
        (["--preset", "nope"], "'nope'"),  # our "unknown; choose one of" or argparse's "invalid choice"
        (["--videos", "0"], "0: must be an integer >= 1"),
        (["--frames", "0"], "0: must be an integer >= 1"),
        (["--radius", "40"], "40.0: too large for the table"),
        (["--preset", "simb-split", "--bar-min", "1", "--bar-max", "100"], "bar outside the table"),
        (["--split", "dev"], "'dev'"),
        (["--workers", "0"], "0: must be an integer >= 1"),
        (["--balls", "60", "--radius", "5"], "60 of radius 5: cannot fit"),
    ],
)
def test_bad_input_is_refused_with_one_line_and_nothing_written(tmp_path, capsys, args, message):
    from agents_free_training.cli import main

    out = tmp_path / "out"
    assert main(["generate", "--videos", "2", "--frames", "2", "--out", str(out), *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not out.exists()


def test_bad_input_exit_status_as_a_subprocess(tmp_path):
    r = simb("generate", "--videos", "0", "--out", tmp_path / "out", check=False)
    err = r.stderr.strip()  # the CLI names the flag (--videos 0) or, until it maps fields to flags, the field (videos=0)
    assert r.returncode == 2 and err.startswith("simb generate: error: ") and err.endswith("0: must be an integer >= 1")
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_unwritable_output_is_refused(tmp_path):
    if os.geteuid() == 0:
        blocker = tmp_path / "file"  # root ignores permissions: use a path under a regular file instead
        blocker.write_text("x")
        out = blocker / "sub"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out = ro / "sub"
    r = simb("generate", "--videos", "2", "--frames", "2", "--out", out, check=False)
    assert r.returncode == 2 and "not writable" in r.stderr


def test_generate_and_show_end_to_end(tmp_path):
    out = tmp_path / "ds"
    r = simb("generate", "--preset", "simb-split", "--split", "test", "--videos", "3", "--frames", "12", "--seed", "0",
             "--out", out, "--workers", "2")
    assert "wrote" in r.stdout
    meta = json.loads((out / "meta.json").read_text())["simb"]
    assert meta["split"] == "test" and meta["complete"]
    png, gif = tmp_path / "scene.png", tmp_path / "scene.gif"
    simb("show", out, "--video", "2", "--out", png)
    simb("show", out, "--video", "1", "--out", gif)
    from PIL import Image

    assert Image.open(png).size[0] > 192 and Image.open(gif).n_frames == 12
    r = simb("show", out, "--video", "9", "--out", png, check=False)
    assert r.returncode == 2 and "9: the dataset holds videos 0..2" in r.stderr


def test_no_gpu_warning_at_start_up(tmp_path):
    """Warp's native "no CUDA driver" line is kept off stderr (simb runs on the CPU there); the command still works."""
    from kernels.simulator import NO_DRIVER_WARNING

    r = simb("generate", "--preset", "simb", "--videos", 2, "--frames", 3, "--out", tmp_path / "d", "--workers", 1)
    assert NO_DRIVER_WARNING not in r.stderr and NO_DRIVER_WARNING not in r.stdout


def test_native_stderr_filter_passes_other_lines(capfd):
    from kernels.simulator import _native_stderr_without

    with _native_stderr_without("drop me"):
        os.write(2, b"drop me: this line\nkeep me\n")
    err = capfd.readouterr().err
    assert "keep me" in err and "drop me" not in err
