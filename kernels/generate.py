"""Deterministic, resumable, multi-process dataset generation into a tensordict memmap directory (`simb generate`)."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from .errors import SimbError
from .scene_config import SceneConfig, split_stream

FORMAT = "simb-dataset/1"
META_KEY = "simb"
"""Our metadata lives under this entry of tensordict's own meta.json, which TensorDict.load_memmap skips."""

CHUNK_DIR = "chunks"
"""One marker file per finished chunk (its checksum): finished chunks are never regenerated on resume."""

CHUNK_BYTES_TARGET = 128 * 2**20
"""Default chunk size aims at this many output bytes, so a chunk fits comfortably in each worker's memory."""


def simb_version() -> str:
    try:
        from importlib.metadata import version

        return version("simb")
    except Exception:  # running from a source tree that is not installed
        return "0.1.0+src"


def dataset_fields(cfg: SceneConfig, videos: int, frames: int) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Shape and dtype of every key, in checksum order."""
    V, T, H, W, N = videos, frames, cfg.height, cfg.width, cfg.num_balls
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
        return {
            "format": FORMAT,
            "preset": self.preset,
            "scene_config": self.scene_config.to_dict(),
            "split": self.split,
            "split_stream": split_stream(self.split),
            "seed": self.seed,
            "videos": self.videos,
            "frames": self.frames,
            "chunk_size": self.chunk_size,
        }

    @property
    def num_chunks(self) -> int:
        return -(-self.videos // self.chunk_size)

    def chunk_range(self, c: int) -> tuple[int, int]:
        return c * self.chunk_size, min(self.videos, (c + 1) * self.chunk_size)


def _normalise(obj):
    """JSON round trip, so tuples and lists compare equal."""
    return json.loads(json.dumps(obj))


def read_meta(root: Path) -> dict | None:
    """Our metadata from a dataset directory, or None when there is none."""
    path = Path(root) / "meta.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text()).get(META_KEY)
    except (json.JSONDecodeError, AttributeError):
        return None


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _write_meta(root: Path, simb_meta: dict) -> None:
    path = root / "meta.json"
    td_meta = json.loads(path.read_text())
    td_meta[META_KEY] = simb_meta
    _write_json_atomic(path, td_meta)


def _check_writable(out: Path) -> None:
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise SimbError(f"--out {str(out)!r}: not writable ({str(probe)!r} is not a writable directory)")


def chunk_checksum(data: TensorDict, keys) -> str:
    """sha256 over the chunk's bytes, key by key in a fixed order."""
    h = hashlib.sha256()
    for k in keys:
        h.update(k.encode())
        h.update(data[k].contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def render_videos(cfg: SceneConfig, seed: int, split: str, start: int, stop: int, frames: int, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Videos start..stop-1 of (config, seed, split), exactly as stored in a dataset (also used by the env's tests)."""
    from .simulator import BilliardSim

    B = stop - start
    sim = BilliardSim(cfg, B, device=device, frames=frames, outputs=("pixels", "ball_mask"))
    sim.reset(seed, split_stream(split), torch.arange(start, stop, dtype=torch.int64))
    failed = sim.failed_scenes()
    if len(failed):
        raise SimbError(
            f"could not place {cfg.num_balls} balls of radius {cfg.radius:g} in scene {start + int(failed[0])} "
            f"after {cfg.init_max_tries} tries: use fewer or smaller balls"
        )
    fb = sim.run()
    return {
        "pixels": fb.pixels,
        "boxes": fb.boxes,
        "position": fb.position,
        "velocity": fb.velocity,
        "ball_mask": fb.ball_mask,
        "env_mask": sim.env_mask,
        "borders": sim.borders,
        "bar_center": sim.bar_center,
        "seed": torch.full((B,), seed, dtype=torch.int64),
        "scene_index": torch.arange(start, stop, dtype=torch.int64),
    }


def _generate_chunk(args: tuple[str, GenerateRequest, int]) -> tuple[int, str, int]:
    """Worker body: render one chunk, write it into the memmap, then (and only then) its marker."""
    root_s, req, c = args
    root = Path(root_s)
    start, stop = req.chunk_range(c)
    out = render_videos(req.scene_config, req.seed, req.split, start, stop, req.frames)
    td = TensorDict.load_memmap(root)
    keys = list(dataset_fields(req.scene_config, 1, 1))
    for k in keys:
        td[k][start:stop] = out[k]
    checksum = chunk_checksum(TensorDict(out, [stop - start]), keys)
    _write_json_atomic(root / CHUNK_DIR / f"{c:06d}.json", {"chunk": c, "start": start, "stop": stop, "sha256": checksum})
    return c, checksum, stop - start


def _worker_init() -> None:
    # Each worker is one Warp CPU thread; keep torch from oversubscribing the cores for its copies.
    torch.set_num_threads(1)


def generate_dataset(
    out_dir: str | os.PathLike,
    scene_config: SceneConfig,
    preset_name: str,
    split: str,
    videos: int,
    frames: int,
    seed: int,
    workers: int = 1,
    force: bool = False,
    chunk_size: int | None = None,
    progress: bool = True,
) -> Path:
    """Write (or resume) a dataset; returns its directory. Raises SimbError on bad input before writing anything."""
    if not isinstance(videos, int) or videos < 1:
        raise SimbError(f"--videos {videos!r}: must be an integer >= 1")
    if not isinstance(frames, int) or frames < 1:
        raise SimbError(f"--frames {frames!r}: must be an integer >= 1")
    if not isinstance(workers, int) or workers < 1:
        raise SimbError(f"--workers {workers!r}: must be an integer >= 1")
    if not 0 <= seed < 2**32:
        raise SimbError(f"--seed {seed!r}: must be in [0, 2**32)")
    split_stream(split)
    chunk_size_given = chunk_size
    if chunk_size is None:
        chunk_size = default_chunk_size(scene_config, frames)
    if chunk_size < 1:
        raise SimbError(f"--chunk-size {chunk_size!r}: must be >= 1")
    req = GenerateRequest(scene_config, preset_name, split, videos, frames, seed, chunk_size)
    root = Path(out_dir)
    _check_writable(root)
    identity = _normalise(req.identity())

    existing = read_meta(root) if root.exists() else None
    if root.exists() and any(root.iterdir()):
        if existing is None and not force:
            raise SimbError(f"--out {str(root)!r}: exists and is not a simb dataset; pass --force to overwrite it")
        if existing is not None and not force:
            # The chunk layout does not change a byte of the data: a resume keeps the layout it started with.
            if chunk_size_given is None and "chunk_size" in existing:
                req = GenerateRequest(scene_config, preset_name, split, videos, frames, seed, int(existing["chunk_size"]))
                identity = _normalise(req.identity())
            same = {k: existing.get(k) for k in identity} == identity
            if not same:
                raise SimbError(
                    f"--out {str(root)!r}: holds a dataset made with other parameters; pass --force to overwrite it"
                )
            if existing.get("complete"):
                if progress:
                    print(f"{root}: already complete ({videos} videos); pass --force to regenerate")
                return root
        if force:
            shutil.rmtree(root)
            existing = None

    t0 = time.time()
    if existing is None:
        root.mkdir(parents=True, exist_ok=True)
        fields = dataset_fields(scene_config, videos, frames)
        # Zero-stride views: memmap_like only needs shapes and dtypes, and creates sparse files at once.
        skeleton = TensorDict({k: torch.zeros((), dtype=dt).expand(shape) for k, (shape, dt) in fields.items()}, [videos])
        skeleton.memmap_like(root, num_threads=0)
        (root / CHUNK_DIR).mkdir()
        _write_meta(root, {**identity, "complete": False, "simb_version": simb_version(), "chunks": {}})

    done = {int(p.stem) for p in (root / CHUNK_DIR).glob("*.json")}
    pending = [c for c in range(req.num_chunks) if c not in done]
    from tqdm import tqdm

    bar = tqdm(total=videos, initial=videos - sum(req.chunk_range(c)[1] - req.chunk_range(c)[0] for c in pending),
               unit="video", desc=f"generate {preset_name}/{split}", disable=not progress)
    jobs = [(str(root), req, c) for c in pending]
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            _, _, n = _generate_chunk(job)
            bar.update(n)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
            for _, _, n in pool.imap_unordered(_generate_chunk, jobs):
                bar.update(n)
    bar.close()

    checksums = {}
    for c in range(req.num_chunks):
        marker = json.loads((root / CHUNK_DIR / f"{c:06d}.json").read_text())
        checksums[str(c)] = marker["sha256"]
    meta = read_meta(root) or {}
    meta.update({**identity, "complete": True, "simb_version": simb_version(), "chunks": checksums})
    meta["wall_time_s_last_run"] = round(time.time() - t0, 3)
    _write_meta(root, meta)
    return root


@dataclass
class VerifyReport:
    ok: bool
    complete: bool
    bad_chunks: list[int]
    message: str


def verify_dataset(root: str | os.PathLike) -> VerifyReport:
    """Recompute every chunk's checksum and compare it with meta.json."""
    root = Path(root)
    meta = read_meta(root)
    if meta is None or meta.get("format") != FORMAT:
        return VerifyReport(False, False, [], f"{root}: not a simb dataset (no simb entry in meta.json)")
    td = TensorDict.load_memmap(root)
    keys = list(dataset_fields(SceneConfig(**_scene_kwargs(meta["scene_config"])), 1, 1))
    cs = meta["chunk_size"]
    n_chunks = -(-meta["videos"] // cs)
    recorded = meta.get("chunks", {})
    if not meta.get("complete"):
        recorded = {}
        for p in (root / CHUNK_DIR).glob("*.json"):
            recorded[str(int(p.stem))] = json.loads(p.read_text())["sha256"]
    bad = []
    for c in range(n_chunks):
        if str(c) not in recorded:
            continue
        start, stop = c * cs, min(meta["videos"], (c + 1) * cs)
        if chunk_checksum(td[start:stop], keys) != recorded[str(c)]:
            bad.append(c)
    complete = bool(meta.get("complete"))
    missing = n_chunks - len(recorded)
    if bad:
        msg = f"{root}: checksum mismatch in chunk(s) {bad} of {n_chunks}: the data was modified or corrupted"
    elif not complete:
        msg = f"{root}: incomplete, {missing} of {n_chunks} chunk(s) not generated yet (rerun the same generate command)"
    else:
        msg = f"{root}: OK, {n_chunks} chunk(s), {meta['videos']} videos x {meta['frames']} frames"
    return VerifyReport(not bad and complete, complete, bad, msg)


def _scene_kwargs(d: dict) -> dict:
    """SceneConfig fields from JSON (lists back to tuples)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        out[k] = v
    return out


def load_scene_config(meta: dict) -> SceneConfig:
    return SceneConfig(**_scene_kwargs(meta["scene_config"]))


__all__ = [
    "generate_dataset",
    "verify_dataset",
    "render_videos",
    "read_meta",
    "load_scene_config",
    "dataset_fields",
    "VerifyReport",
]
