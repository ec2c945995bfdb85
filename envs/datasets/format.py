"""The simb dataset format: its keys and shapes, the request that defines a dataset's bytes, its metadata and
fingerprint, and how a dataset's metadata differs from what a caller expects.

A dataset is a tensordict memmap directory: one `<key>.memmap` file per key, tensordict's `meta.json` with our
metadata under META_KEY, and one marker file per finished chunk under CHUNK_DIR.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import torch
from tensordict import TensorDict

import kernels
from kernels.scene_config import SceneConfig, split_stream

from ..atomic_files import is_temp_of
from ..dir_lock import LOCK_FILE

FORMAT = "simb-dataset/1"
META_KEY = "simb"
"""Our metadata lives under this entry of tensordict's own meta.json, which TensorDict.load_memmap skips."""

CHUNK_DIR = "chunks"
"""One marker file per finished chunk (its checksum): finished chunks are never regenerated on resume."""

CHUNK_BYTES_TARGET = 128 * 2**20
"""Default chunk size aims at this many output bytes, so a chunk fits comfortably in each worker's memory."""

KEYS = ("pixels", "boxes", "position", "velocity", "ball_mask", "env_mask", "borders", "bar_center", "seed", "scene_index")
"""Every key of a dataset, in checksum order."""

STAGING_SUFFIX = ".simb-new"
"""A forced regeneration builds `.<name>.simb-new` beside the old dataset and swaps it in once complete."""

NOT_IN_FINGERPRINT = ("simb_errors.py",)
"""Source files of kernels/ that cannot change a dataset's bytes; every other one is part of the fingerprint."""

WRITER_FILES = ("format.py", "executors.py", "write.py")
"""Source files of this package that decide a dataset's bytes (layout, chunking, writing): in the fingerprint."""


_SIMB_FILES = frozenset({"meta.json", LOCK_FILE, *(f"{k}.memmap" for k in KEYS)})
META_NAME = r"meta\.json"
"""meta.json's name as a regular expression (for its temporary files, which a killed writer leaves)."""
_MARKER = re.compile(r"\d{6}\.json")


def is_simb_file(name: str) -> bool:
    """Whether a file at a dataset's top level, by its name, is one simb writes (a temporary meta.json included)."""
    return name in _SIMB_FILES or is_temp_of(META_NAME, name)


def is_simb_chunk_file(name: str) -> bool:
    """Whether a file in a dataset's chunks/, by its name, is one simb writes: a marker or a marker's temporary file."""
    return _MARKER.fullmatch(name) is not None or is_temp_of(_MARKER.pattern, name)


def simb_version() -> str:
    try:
        from importlib.metadata import version

        return version("simb")
    except Exception:  # running from a source tree that is not installed
        return "0.1.0+src"


@lru_cache(maxsize=None)
def generator_fingerprint() -> str:
    """sha256 (hex) over what decides a dataset's bytes: the simb and warp-lang versions and every source file of
    kernels/ but those in NOT_IN_FINGERPRINT, and this package's WRITER_FILES. Recorded as `generator_fingerprint` in each dataset's metadata."""
    try:
        from importlib.metadata import version

        warp_version = version("warp-lang")
    except Exception:
        warp_version = "unknown"
    h = hashlib.sha256(f"simb {simb_version()}\nwarp-lang {warp_version}\n".encode())
    here = Path(kernels.__file__).resolve().parent
    files = [(p.relative_to(here).as_posix(), p) for p in sorted(here.rglob("*.py"))]
    files += [(f"datasets/{name}", Path(__file__).resolve().with_name(name)) for name in WRITER_FILES]
    for rel, path in files:
        if rel not in NOT_IN_FINGERPRINT:
            data = path.read_bytes()
            h.update(f"{rel} {len(data)}\n".encode())
            h.update(data)
    return h.hexdigest()


def _fields(height: int, width: int, balls: int, videos: int, frames: int) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    V, T, H, W, N = videos, frames, height, width, balls
    return {
        "pixels": ((V, T, H, W, 3), torch.uint8),
        "boxes": ((V, T, N, 4), torch.float32),
        "position": ((V, T, N, 2), torch.float32),
        "velocity": ((V, T, N, 2), torch.float32),
        "ball_mask": ((V, T, H, W), torch.uint8),
        "env_mask": ((V, H, W), torch.uint8),
        "borders": ((V, 4), torch.int32),
        "bar_center": ((V,), torch.int32),
        "seed": ((V,), torch.int64),
        "scene_index": ((V,), torch.int64),
    }


def dataset_fields(cfg: SceneConfig, videos: int, frames: int) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Shape and dtype of every key, in checksum order."""
    return _fields(cfg.height, cfg.width, cfg.num_balls, videos, frames)


def _meta_fields(meta: dict) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    sc = meta["scene_config"]
    return _fields(sc["height"], sc["width"], sc["num_balls"], meta["videos"], meta["frames"])


def _row_bytes(shape: tuple[int, ...], dtype: torch.dtype) -> int:
    return math.prod(shape[1:]) * torch.empty((), dtype=dtype).element_size()


def default_chunk_size(cfg: SceneConfig, frames: int) -> int:
    per_video = frames * cfg.height * cfg.width * 4 + cfg.height * cfg.width
    return int(max(1, min(256, CHUNK_BYTES_TARGET // per_video)))


@dataclass(frozen=True)
class GenerateRequest:
    """What defines a dataset's bytes (and so must match when a run is resumed)."""

    scene_config: SceneConfig
    preset: str
    split: str
    videos: int
    frames: int
    seed: int
    chunk_size: int

    def identity(self) -> dict:
        return _normalise({
            "format": FORMAT,
            "preset": self.preset,
            "scene_config": self.scene_config.to_dict(),
            "split": self.split,
            "split_stream": split_stream(self.split),
            "seed": self.seed,
            "videos": self.videos,
            "frames": self.frames,
            "chunk_size": self.chunk_size,
        })

    @property
    def num_chunks(self) -> int:
        return -(-self.videos // self.chunk_size)

    def chunk_range(self, c: int) -> tuple[int, int]:
        return c * self.chunk_size, min(self.videos, (c + 1) * self.chunk_size)

    def bytes_per_video(self) -> int:
        return sum(_row_bytes(s, dt) for s, dt in dataset_fields(self.scene_config, 1, self.frames).values())


def _normalise(obj):
    """JSON round trip, so tuples and lists compare equal."""
    return json.loads(json.dumps(obj))


# --- metadata and its comparison ------------------------------------------------------------------------------------
def read_meta(root: Path) -> dict | None:
    """Our metadata from a dataset directory, or None when there is none."""
    path = Path(root) / "meta.json"
    try:
        meta = json.loads(path.read_text()).get(META_KEY)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return None
    return meta if isinstance(meta, dict) else None


def _flat(meta: dict) -> dict:
    """Metadata with the scene parameters lifted to the top level (so each difference is named by its field)."""
    out = {k: v for k, v in meta.items() if k != "scene_config"}
    out.update(meta.get("scene_config") or {})
    return out


def _value(v) -> str:
    return "nothing" if v is None else repr(v) if isinstance(v, str) else json.dumps(v)


def _short(fp) -> str:
    return fp[:12] if isinstance(fp, str) else "nothing"


def _differences(have: dict, want: dict) -> list[str]:
    return [f"{k}: dataset has {_value(have.get(k))}, expected {_value(v)}" for k, v in want.items() if have.get(k) != v]


def dataset_mismatch(
    meta: dict | None,
    *,
    preset: str | None = None,
    scene_config: SceneConfig | dict | None = None,
    height: int | None = None,
    width: int | None = None,
    num_balls: int | None = None,
    frames: int | None = None,
    videos: int | None = None,
    split: str | None = None,
    seed: int | None = None,
    fingerprint: str | bool = True,
    complete: bool = True,
) -> list[str]:
    """How a dataset's metadata (`read_meta(root)`) differs from what a caller expects: one
    'field: dataset has X, expected Y' line per difference, [] when it fits. None arguments are not checked; scene
    parameters are named by their SceneConfig field. `fingerprint=True` compares with this code's
    generator_fingerprint() (a different one means the bytes may differ from what this code writes), a string with
    that fingerprint, False not at all; `complete=True` also requires a finished dataset."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        return ["dataset: not a simb dataset (no simb metadata)"]
    want: dict = {}
    if preset is not None:
        want["preset"] = preset
    if scene_config is not None:
        want.update(scene_config.to_dict() if isinstance(scene_config, SceneConfig) else scene_config)
    given = dict(height=height, width=width, num_balls=num_balls, frames=frames, videos=videos, split=split, seed=seed)
    want.update({k: v for k, v in given.items() if v is not None})
    if complete:
        want["complete"] = True
    diffs = _differences(_flat(meta), _normalise(want))
    if fingerprint is not False:
        expected = generator_fingerprint() if fingerprint is True else fingerprint
        have = meta.get("generator_fingerprint")
        if have != expected:
            diffs.append(f"generator_fingerprint: dataset has {_short(have)}, expected {_short(expected)}")
    return diffs


def chunk_checksum(data: TensorDict, keys) -> str:
    """sha256 over the chunk's bytes, key by key in a fixed order."""
    h = hashlib.sha256()
    for k in keys:
        h.update(k.encode())
        h.update(data[k].contiguous().view(torch.uint8).numpy())
    return h.hexdigest()


def _done_chunks(root: Path) -> set[int]:
    return {int(p.name[:6]) for p in (root / CHUNK_DIR).glob("*.json") if _MARKER.fullmatch(p.name)}
