"""`simb verify`: recompute every finished chunk's checksum from a dataset's files and compare it with the metadata."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from kernels.simb_errors import SimbError

from .format import KEYS, _meta_fields
from .read import DAMAGED_HINT, _dataset_meta, _file_problems, _finished_chunks, _read_rows


def _ranges(chunks: Sequence[int], most: int = 4) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    runs: list[list[int]] = []
    for c in chunks:
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs]
    return ", ".join(text[:most]) + (f" and {len(text) - most} more runs" if len(text) > most else "")


@dataclass
class VerifyReport:
    ok: bool
    complete: bool
    bad_chunks: list[int]
    message: str


def verify_dataset(root: str | os.PathLike) -> VerifyReport:
    """Recompute every finished chunk's checksum from the files and compare it with the metadata. Only reads:
    a truncated file is reported, never extended. SimbError where root is not a simb dataset."""
    root = Path(root)
    meta = _dataset_meta(root)
    cs, V = meta["chunk_size"], meta["videos"]
    n_chunks = -(-V // cs)
    complete = bool(meta.get("complete"))
    problems = _file_problems(root, meta)
    if problems:
        return VerifyReport(False, complete, [], f"{root}: {'; '.join(problems)}: {DAMAGED_HINT}")
    recorded = _finished_chunks(root, meta)
    fields = _meta_fields(meta)
    bad = []
    try:
        for c in sorted(recorded):
            start, stop = c * cs, min(V, (c + 1) * cs)
            h = hashlib.sha256()
            for k in KEYS:
                h.update(k.encode())
                _read_rows(root, k, *fields[k], start, stop, sink=h.update)
            if h.hexdigest() != recorded[c]:
                bad.append(c)
    except OSError as e:
        raise SimbError(f"root={str(root)!r}: cannot read its files ({e.strerror or e})") from None
    missing = n_chunks - len(recorded)
    if bad:
        msg = f"{root}: checksum mismatch in chunk(s) {bad} of {n_chunks}: the data was modified or corrupted"
    elif not complete and missing == 0:
        msg = (f"{root}: incomplete: all {n_chunks} chunk(s) are finished but the dataset was not marked complete (its "
               f"last shard stopped before its final step); rerun the same generate command (any one shard's) to "
               f"complete it")
    elif not complete:
        absent = [c for c in range(n_chunks) if c not in recorded]
        msg = (f"{root}: incomplete, {missing} of {n_chunks} chunk(s) not generated yet (chunks {_ranges(absent)}); "
               f"rerun the same generate command, or the shards that did not finish")
    else:
        msg = f"{root}: OK, {n_chunks} chunk(s), {V} videos x {meta['frames']} frames"
    return VerifyReport(not bad and complete, complete, bad, msg)


__all__ = [
    "generate_dataset",
    "verify_dataset",
    "check_dataset_files",
    "render_videos",
    "read_meta",
    "read_video",
    "dataset_mismatch",
    "generator_fingerprint",
    "dataset_fields",
    "parse_shard",
    "shard_chunks",
    "chunk_status",
    "EXECUTORS",
    "VerifyReport",
]
