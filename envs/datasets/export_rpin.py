"""`simb export --format rpin`: a generated dataset in the layout the published RPIN code reads for SimB.

What the published code (github.com/HaozhiQi/RPIN: rpin/datasets/simb.py, tools/prepare_billiard.py, configs/simb)
reads, and so what is written here, for a split named S:

- ``OUT/S.hkl``: a hickle file of a dict with ``X``, the frames as float32 in [0, 1], [V, T, H, W, 3] (RGB, as the
  dataset stores them); ``y``, the ball centres [V, T, N, 2] float64 in (row, column) order (the preparation script
  makes x1 = y[..., 1] - r, y1 = y[..., 0] - r); ``r``, the radii [V, N] float64. The SimB config preloads
  (INPUT.PRELOAD_TO_MEMORY), so the loader takes its frames from ``X`` (hickle.load reads the whole file).
- ``OUT/S/<video:05d>/``: one folder per video; the loader lists them (sorted, so at most 100,000 videos) to count
  the videos and to find the annotations beside them. With preloading no frame files are read, so none are written
  (the preparation script's per-frame pickles of 255 X would add 4 bytes a pixel channel again).
- ``OUT/S/<video:05d>.pkl``: the box annotations, a pickled float64 array [T, N, 5] of (ball index, x1, y1, x2, y2)
  in pixels, x the column: what the preparation script makes from y and r, here from the dataset's own boxes.

Memory is bounded by a chunk of videos: the HDF5 datasets are written slice by slice in place of the tiny ones
hickle lays out (its group, attributes and type table are hickle's own), so ``hickle.load`` reads the file.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import io
import os
import pickle
import re
import shutil
import sys
from pathlib import Path

import numpy as np

from kernels.simb_errors import SimbError

from ..atomic_files import is_disk_full
from ..dir_lock import DirLock
from .read import dataset_meta, read_videos

EXPORT_FORMATS = ("rpin",)
"""Formats `simb export` writes."""

MAX_VIDEOS = 100_000
"""The loader sorts the video folders by name: five-digit names sort in video order up to this many."""

EXTRA = "rpin"
"""The optional extra that installs hickle and h5py (pip install -e .[rpin])."""


def import_hickle():
    """(hickle, h5py), or a one-line SimbError naming the extra that installs them."""
    try:
        return importlib.import_module("hickle"), importlib.import_module("h5py")
    except ImportError as e:
        raise SimbError(f"format='rpin': needs the {e.name} package (pip install -e .[{EXTRA}])") from None


def default_chunk_videos(frames: int, height: int, width: int, budget_bytes: int = 64 << 20) -> int:
    """Videos per chunk so that one chunk's float32 frames take about budget_bytes (at least one video)."""
    return max(1, budget_bytes // (frames * height * width * 3 * 4))


def export_rpin(root: str | os.PathLike, out: str | os.PathLike, split: str | None = None,
                chunk_videos: int | None = None, force: bool = False) -> Path:
    """Write dataset `root` as RPIN's SimB split `split` (default: the dataset's own split) under `out`; returns
    the .hkl path. Refuses (SimbError) an incomplete dataset, or an existing export unless force; an unfinished
    one (killed, or stopped by a full disk) is replaced."""
    import_hickle()
    meta = dataset_meta(root)
    if not meta.get("complete"):
        raise SimbError(f"root={str(root)!r}: incomplete dataset; finish it with the same generate command first")
    split = meta["split"] if split is None else split
    if not isinstance(split, str) or not split or "/" in split or split.startswith("."):
        raise SimbError(f"split={split!r}: must be a plain name such as train or test")
    sc, V, T = meta["scene_config"], meta["videos"], meta["frames"]
    H, W, N = sc["height"], sc["width"], sc["num_balls"]
    if V > MAX_VIDEOS:
        raise SimbError(f"root={str(root)!r}: {V} videos; RPIN's loader orders at most {MAX_VIDEOS} five-digit folders")
    chunk = default_chunk_videos(T, H, W) if chunk_videos is None else chunk_videos
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise SimbError(f"chunk_videos={chunk!r}: must be an integer >= 1")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SimbError(f"out={str(out)!r}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    with DirLock(out, "exporting a dataset"):  # two exports into one folder would interleave their files
        return _export_locked(root, out, split, chunk, force, (V, T, H, W, N), float(sc["radius"]))


def _export_locked(root, out: Path, split: str, chunk: int, force: bool, sizes: tuple, radius: float) -> Path:
    hkl, folder = out / f"{split}.hkl", out / split
    # The .hkl is renamed in place last: an export without it (killed, or out of disk space) is unfinished, and
    # the same command replaces it without --force. A finished one is kept unless forced.
    if not force and hkl.exists():
        raise SimbError(f"out={str(out)!r}: already holds {hkl.name}; use force to replace it")
    hkl.unlink(missing_ok=True)  # forced: from here on the export reads as unfinished until it is whole again
    if folder.exists():
        _remove_export_folder(folder)
    folder.mkdir(parents=True)
    partial = hkl.with_name(hkl.name + ".partial")
    failed, noise, hook = None, io.StringIO(), sys.unraisablehook
    sys.unraisablehook = _quiet_hdf5_close(hook)
    try:
        # h5py prints a traceback for each of its objects that cannot close once the disk is full: kept from the
        # user when that is the error (the one line below says it), passed on otherwise.
        with contextlib.redirect_stderr(noise):
            try:
                _write_export(root, partial, folder, chunk, sizes, radius)
            except (OSError, RuntimeError) as e:
                if not is_disk_full(e):
                    raise
                failed = (f"out={str(out)!r}: No space left on device writing {partial.name}; free some space, then "
                          f"rerun the same command")
            gc.collect()  # the failed file's objects close here, inside the redirection
    finally:
        sys.unraisablehook = hook
        if failed is None:
            sys.stderr.write(noise.getvalue())
    if failed:
        partial.unlink(missing_ok=True)
        raise SimbError(failed)
    os.replace(partial, hkl)
    return hkl


def _quiet_hdf5_close(hook):
    """An unraisable-exception hook that drops h5py's objects' failures to close (they raise in __dealloc__ once the
    disk is full) and passes anything else on."""
    def quiet(unraisable) -> None:
        if "h5py" not in repr(getattr(unraisable, "object", "")):
            hook(unraisable)
    return quiet


def _write_export(root, partial: Path, folder: Path, chunk: int, sizes: tuple, radius: float) -> None:
    """The hickle file (at `partial`) and the box annotations, one chunk of videos at a time."""
    hickle, h5py = import_hickle()
    V, T, H, W, N = sizes
    shapes = {"X": ((V, T, H, W, 3), np.float32), "y": ((V, T, N, 2), np.float64), "r": ((V, N), np.float64)}
    # hickle lays out the dict (group, per-key attributes, type table) with one-video stand-ins; each stand-in is
    # then replaced by a full-size dataset with the same attributes, filled one chunk at a time.
    hickle.dump({k: np.zeros((1, *shape[1:]), dtype) for k, (shape, dtype) in shapes.items()}, partial, mode="w")
    with h5py.File(partial, "r+") as f:
        group = f["data"]
        for key, (shape, dtype) in shapes.items():
            name = f'"{key}"'  # hickle's name for a str dict key
            attrs = dict(group[name].attrs)
            del group[name]
            ds = group.create_dataset(name, shape=shape, dtype=dtype)
            for k, v in attrs.items():
                ds.attrs[k] = v
        radii = np.full((chunk, N), radius)  # [chunk, N]
        index = np.broadcast_to(np.arange(N, dtype=np.float64)[None, :, None], (T, N, 1))  # [T, N, 1]
        for v0 in range(0, V, chunk):
            v1 = min(V, v0 + chunk)
            rows = read_videos(root, v0, v1, ("pixels", "position", "boxes"))
            group['"X"'][v0:v1] = rows["pixels"].astype(np.float32) / np.float32(255)  # [c, T, H, W, 3]
            group['"y"'][v0:v1] = rows["position"][..., ::-1].astype(np.float64)  # [c, T, N, 2] (row, column)
            group['"r"'][v0:v1] = radii[: v1 - v0]
            for i, boxes in enumerate(rows["boxes"]):  # [T, N, 4] (x1, y1, x2, y2) px
                video = v0 + i
                (folder / f"{video:05d}").mkdir(exist_ok=True)
                rois = np.concatenate([index, boxes.astype(np.float64)], -1)
                with open(folder / f"{video:05d}.pkl", "wb") as fh:  # [T, N, 5]
                    pickle.dump(rois, fh, pickle.HIGHEST_PROTOCOL)


def _remove_export_folder(folder: Path) -> None:
    """Delete an earlier export's split folder, refusing one that holds anything an export does not write."""
    ours = re.compile(r"\d{5}(\.pkl)?")
    foreign = [p.name for p in folder.iterdir() if not ours.fullmatch(p.name) or (p.is_dir() and any(p.iterdir()))]
    if foreign:
        raise SimbError(f"out={str(folder.parent)!r}: {folder.name}/ holds files an export does not write "
                        f"({', '.join(sorted(foreign)[:3])}); remove them or export elsewhere")
    shutil.rmtree(folder)
