"""Reading a simb dataset: its metadata, a check of its files' sizes, and rows of videos (only ever reading)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from kernels.simb_errors import SimbError

from .format import CHUNK_DIR, FORMAT, _done_chunks, _meta_fields, _row_bytes, read_meta


def _dataset_meta(root: Path) -> dict:
    meta = read_meta(root)
    if meta is None or meta.get("format") != FORMAT:
        why = "no such directory" if not root.exists() else "no simb entry in its meta.json"
        raise SimbError(f"root={str(root)!r}: not a simb dataset ({why})")
    return meta


def _file_problems(root: Path, meta: dict) -> list[str]:
    """Missing, truncated or overlong memmap files (their sizes against the metadata), each naming its path."""
    problems = []
    for k, (shape, dt) in _meta_fields(meta).items():
        expected = shape[0] * _row_bytes(shape, dt)
        path = root / f"{k}.memmap"
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            problems.append(f"{path} is missing")
            continue
        if size < expected:
            problems.append(f"{path} is truncated ({size} of {expected} bytes)")
        elif size > expected:
            problems.append(f"{path} is too long ({size} bytes, expected {expected})")
    return problems


DAMAGED_HINT = "the dataset is damaged; regenerate it with simb generate --force"
"""How every reader ends a refusal of a dataset whose files do not have the sizes its metadata records."""


def check_dataset_files(root: str | os.PathLike, name: str = "root") -> None:
    """SimbError, in one line naming each file and its size against the metadata's, unless every memmap file of the
    dataset at root has exactly the size its metadata records (checked by stat alone, before anything maps a file:
    a shared mapping of a short file would extend it with zeros). `name` is the argument the caller was given."""
    root = Path(root)
    meta = _dataset_meta(root)
    problems = _file_problems(root, meta)
    if problems:
        raise SimbError(f"{name}={str(root)!r}: {'; '.join(problems)}: {DAMAGED_HINT}")


def _finished_chunks(root: Path, meta: dict) -> dict[int, str]:
    """Checksum of every finished chunk: from the metadata when complete, else from the chunk markers."""
    if meta.get("complete"):
        return {int(c): s for c, s in meta.get("chunks", {}).items()}
    out = {}
    for c in sorted(_done_chunks(root)) if (root / CHUNK_DIR).is_dir() else []:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            out[c] = json.loads((root / CHUNK_DIR / f"{c:06d}.json").read_text())["sha256"]
    return out


def _read_rows(root: Path, key: str, shape, dtype, start: int, stop: int, sink=None) -> np.ndarray | None:
    """Rows start..stop-1 of a memmap file by plain reads (no mapping, nothing written): into sink(bytes) block by
    block, or returned as an array."""
    row = _row_bytes(shape, dtype)
    remaining, parts = (stop - start) * row, []
    with open(root / f"{key}.memmap", "rb") as f:
        f.seek(start * row)
        while remaining:
            block = f.read(min(remaining, 16 << 20))
            if not block:
                raise SimbError(f"root={str(root)!r}: {key}.memmap ends early (truncated while reading)")
            remaining -= len(block)
            sink(block) if sink else parts.append(block)
    if sink:
        return None
    np_dtype = torch.empty((), dtype=dtype).numpy().dtype
    return np.frombuffer(b"".join(parts), dtype=np_dtype).reshape(stop - start, *shape[1:])


def read_video(root: str | os.PathLike, video: int, keys=("pixels", "boxes")) -> dict[str, np.ndarray]:
    """keys of one video as arrays, read-only; SimbError when the video is not there (out of range, never
    generated, or in a truncated file)."""
    V = _dataset_meta(Path(root))["videos"]
    if isinstance(video, bool) or not isinstance(video, int) or not 0 <= video < V:
        raise SimbError(f"video={video!r}: the dataset holds videos 0..{V - 1}")
    return {k: v[0] for k, v in read_videos(root, video, video + 1, keys, what=f"video={video}").items()}


def read_videos(root: str | os.PathLike, start: int, stop: int, keys=("pixels", "boxes"),
                what: str | None = None) -> dict[str, np.ndarray]:
    """keys of videos start..stop-1 as arrays [stop - start, ...], by plain reads (no mapping: the memory used is
    what is returned); SimbError, starting with `what` (default the range), when one of them is not there."""
    root = Path(root)
    meta = _dataset_meta(root)
    V, cs = meta["videos"], meta["chunk_size"]
    what = what or f"videos={start}..{stop - 1}"
    if not 0 <= start < stop <= V:
        raise SimbError(f"{what}: the dataset holds videos 0..{V - 1}")
    problems = [p for p in _file_problems(root, meta) if Path(p.split(".memmap")[0]).name in keys]
    if problems:
        raise SimbError(f"{what}: cannot be read: {'; '.join(problems)}: {DAMAGED_HINT}")
    n_chunks = -(-V // cs)
    done = _finished_chunks(root, meta)
    if any(c not in done for c in range(start // cs, (stop - 1) // cs + 1)):
        raise SimbError(f"{what}: not generated yet: {str(root)!r} is incomplete ({len(done)} of {n_chunks} "
                        f"chunk(s) finished); rerun the same generate command to finish it")
    fields = _meta_fields(meta)
    try:
        return {k: _read_rows(root, k, *fields[k], start, stop) for k in keys}
    except OSError as e:
        raise SimbError(f"root={str(root)!r}: cannot read {what} ({e.strerror or e})") from None


def dataset_meta(root: str | os.PathLike) -> dict:
    """simb's metadata of a dataset directory (scene_config, preset, split, videos, frames, complete, ...);
    SimbError where root is not a simb dataset."""
    return _dataset_meta(Path(root))


def chunk_status(root: str | os.PathLike) -> tuple[int, int, bool]:
    """(finished chunks, chunks, complete) of a dataset, from its metadata and chunk markers (nothing recomputed)."""
    root = Path(root)
    meta = _dataset_meta(root)
    return len(_finished_chunks(root, meta)), -(-meta["videos"] // meta["chunk_size"]), bool(meta.get("complete"))
