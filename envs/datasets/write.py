"""Deterministic, resumable, multi-process dataset generation into a tensordict memmap directory (`simb generate`).

Safety rules: a request is validated completely (scene placement and free space included) before anything is
written; nothing simb did not write is ever deleted; a dataset is replaced (force=True) only once its successor is
complete, by building the new one beside it (`.<name>.simb-new`) and swapping the two; a directory being generated
is locked (envs.dir_lock). Chunks are written with pwrite, so a full disk is an OSError (turned into one
SimbError line), not a SIGBUS. verify.py and read.py only read.

Shards (`shard=(i, n)`): n processes, on one machine or on several that share the file system, each write their
share of the chunks of one dataset at the same time. They hold the directory's lock shared (a plain run holds it
exclusively, so plain runs and shards exclude each other); the first to arrive creates the files and metadata in a
short exclusive section, the others wait for it and check theirs match; the one that finds every chunk finished
completes the metadata. Until then the dataset is incomplete: verify says so, training refuses it. Chunks are pure
functions of (request, chunk index), so any split gives the bytes of one process.
"""


from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import torch
from tensordict import TensorDict

from kernels.scene_config import SceneConfig, split_stream
from kernels.simb_errors import SimbError
from kernels.videos import placed_scenes

from ..atomic_files import atomic_write_json, remove_stale_temps
from ..dir_lock import LOCK_FILE, DirLock, SharedDirLock
from ..progress import progress_bar
from .executors import EXECUTORS, _import_ray, _run_chunks
from .format import (CHUNK_DIR, FORMAT, KEYS, META_KEY, STAGING_SUFFIX, META_NAME, _SIMB_FILES, GenerateRequest,
                     _differences, _done_chunks, _flat, _short, dataset_fields, default_chunk_size,
                     generator_fingerprint, is_simb_chunk_file, is_simb_file, read_meta, simb_version)


# --- files ----------------------------------------------------------------------------------------------------------
def _write_meta(root: Path, simb_meta: dict) -> None:
    """Put simb_meta into tensordict's meta.json. Every caller holds the dataset's lock (a section of it, for
    shards), so a temporary meta.json there is one a killed writer left: it goes."""
    remove_stale_temps(root, META_NAME)
    path = root / "meta.json"
    td_meta = json.loads(path.read_text())
    td_meta[META_KEY] = simb_meta
    atomic_write_json(path, td_meta)


def _size(n: int) -> str:
    for unit, scale in (("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} B"


def _entries(d: Path) -> list[Path]:
    """Entries of a directory that count as content (simb's lock file does not)."""
    return [p for p in d.iterdir() if p.name != LOCK_FILE]


def _foreign_entries(d: Path) -> list[str]:
    """What in d simb did not write (names relative to d, directories with a trailing /)."""
    out = []
    for p in sorted(d.iterdir()):
        if p.is_symlink() or not (p.is_file() or p.is_dir()):
            out.append(p.name)
        elif p.is_dir() and p.name == CHUNK_DIR:
            out += [f"{CHUNK_DIR}/{q.name}" for q in sorted(p.iterdir())
                    if q.is_symlink() or not q.is_file() or not is_simb_chunk_file(q.name)]
        elif p.is_dir() or not is_simb_file(p.name):
            out.append(p.name + ("/" if p.is_dir() else ""))
    return out


def _names(names: list[str], most: int = 5) -> str:
    more = f" and {len(names) - most} more" if len(names) > most else ""
    return ", ".join(names[:most]) + more


def _remove_simb_files(d: Path, rmdir: bool, keep_lock: bool = False) -> None:
    """Delete what simb wrote in d (and d itself when rmdir and nothing else is left); anything else stays, and the
    lock file with keep_lock (deleting a lock file others hold locks on would let a newcomer lock a new one)."""
    chunks = d / CHUNK_DIR
    if chunks.is_dir() and not chunks.is_symlink():
        for q in chunks.iterdir():
            if is_simb_chunk_file(q.name) and q.is_file() and not q.is_symlink():
                q.unlink()
        with contextlib.suppress(OSError):
            chunks.rmdir()
    remove_stale_temps(d, META_NAME)
    for name in _SIMB_FILES:
        p = d / name
        if keep_lock and name == LOCK_FILE:
            continue
        if p.is_file() and not p.is_symlink():
            p.unlink()
    if rmdir:
        with contextlib.suppress(OSError):
            d.rmdir()


def _disk_bytes(d: Path) -> int:
    return sum(p.stat().st_blocks * 512 for p in d.rglob("*") if p.is_file())


def _exchange(a: Path, b: Path) -> None:
    """Swap the names of two directories: atomically where Linux's renameat2(RENAME_EXCHANGE) works."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        if fn(-100, os.fsencode(a), -100, os.fsencode(b), 2) == 0:  # AT_FDCWD, RENAME_EXCHANGE
            return
        err = ctypes.get_errno()
        if err not in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(a))
    except AttributeError:  # no renameat2 in this C library
        pass
    old = a.with_name(a.name + ".simb-old")
    os.rename(a, old)
    os.rename(b, a)
    os.rename(old, b)


def _memory_available() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_out_dir(root: Path) -> Path:
    """Refuse a place that cannot hold a dataset; returns the nearest existing directory (for the free space)."""
    where = f"out_dir={str(root)!r}"
    probe = root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if probe == root and not root.is_dir():
        raise SimbError(f"{where}: exists and is not a directory")
    if not probe.is_dir():
        raise SimbError(f"{where}: not writable ({str(probe)!r} is a file, not a directory)")
    try:
        st = os.statvfs(probe)
    except OSError as e:
        raise SimbError(f"{where}: cannot inspect {str(probe)!r} ({e.strerror})") from None
    if st.f_blocks == 0:
        raise SimbError(f"{where}: {str(probe)!r} is on a virtual file system (like /proc or /sys) that holds no "
                        f"data files; choose a directory on a disk")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise SimbError(f"{where}: not writable ({str(probe)!r} is not a writable directory)")
    return probe


# --- generate -------------------------------------------------------------------------------------------------------
def _need_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise SimbError(f"{name}={value!r}: must be an integer >= {low}")


_SHARD_RULE = "must be I/N, shard I of N, with whole numbers 1 <= I <= N (like 1/4 ... 4/4)"


def parse_shard(text: str) -> tuple[int, int]:
    """'I/N' (as `simb generate --shard` takes it) -> (I, N); SimbError naming the text otherwise."""
    parts = str(text).strip().split("/")
    if len(parts) == 2 and all(p.strip().isascii() and p.strip().isdigit() for p in parts):
        i, n = int(parts[0]), int(parts[1])
        if 1 <= i <= n:
            return i, n
    raise SimbError(f"shard={str(text)!r}: {_SHARD_RULE}")


def _check_shard(shard) -> tuple[int, int]:
    ok = isinstance(shard, tuple) and len(shard) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                              for v in shard)
    if not ok or not 1 <= shard[0] <= shard[1]:
        raise SimbError(f"shard={shard!r}: {_SHARD_RULE}")
    return shard


def shard_chunks(num_chunks: int, shard: tuple[int, int]) -> range:
    """The chunks shard (i, n) writes: the i-th of n contiguous, nearly equal runs of 0..num_chunks-1 (empty where
    n > num_chunks leaves shard i none). Every chunk belongs to exactly one shard."""
    i, n = shard
    return range((i - 1) * num_chunks // n, i * num_chunks // n)


class _Target:
    """The directory a request is generated into, and how its failures are reported."""

    def __init__(self, root: Path, where: str, req: GenerateRequest, identity: dict) -> None:
        self.root, self.where, self.req, self.identity = root, where, req, identity

    def pending(self, share: Sequence[int] | None = None) -> Sequence[int]:
        """The chunks (of share, default all) without a marker."""
        done = _done_chunks(self.root) if (self.root / CHUNK_DIR).is_dir() else set()
        every = range(self.req.num_chunks) if share is None else share  # a range, not a list: a huge request is refused at once
        return [c for c in every if c not in done] if done else every

    def videos(self, chunks: Sequence[int]) -> int:
        if isinstance(chunks, range) and chunks.step == 1:
            return self.req.chunk_range(chunks[-1])[1] - self.req.chunk_range(chunks[0])[0] if chunks else 0
        return sum(self.req.chunk_range(c)[1] - self.req.chunk_range(c)[0] for c in chunks)

    def preflight(self, pending: Sequence[int], space_at: Path, workers: int, kept: int = 0) -> None:
        """Everything that can fail before a byte is written: free space, memory for a chunk, and scene placement
        (of the first pending chunk, its first scene alone first, so an impossible request fails at once)."""
        req = self.req
        if not pending:
            return
        self._check_space(pending, space_at, kept)
        chunk = min(req.chunk_size, req.videos) * req.bytes_per_video()
        avail = _memory_available()
        if avail is not None and chunk * min(workers, len(pending)) > avail:
            raise SimbError(f"chunk_size={req.chunk_size}: rendering a chunk of {min(req.chunk_size, req.videos)} "
                            f"video(s) needs {_size(chunk)} of memory per worker, {_size(avail)} is available: use "
                            f"fewer workers, a smaller chunk_size, fewer frames or smaller frames")
        start, stop = req.chunk_range(pending[0])
        for a, b in ((start, start + 1), (start + 1, stop)):
            if a < b:
                placed_scenes(req.scene_config, req.seed, req.split, a, b, 1, ())

    def _check_space(self, pending: Sequence[int], space_at: Path, kept: int) -> None:
        req = self.req
        needed = self.videos(pending) * req.bytes_per_video() + 4096 * (len(pending) + len(KEYS) + 4)
        free = shutil.disk_usage(space_at).free
        if needed > free:
            also = f" (the dataset there now, {_size(kept)}, is kept until its replacement is complete)" if kept else ""
            raise SimbError(f"{self.where}: not enough free space: the dataset needs {_size(needed)} and the file "
                            f"system at {str(space_at)!r} has {_size(free)} free{also}")

    def create(self, keep_lock: bool = False) -> None:
        """The empty dataset: sparse memmap files, tensordict's meta.json, our metadata. On failure nothing stays
        (but the lock file with keep_lock: other shards hold locks on it)."""
        req = self.req
        try:
            fields = dataset_fields(req.scene_config, req.videos, req.frames)
            # Zero-stride views: memmap_like only needs shapes and dtypes, and creates sparse files at once.
            skeleton = TensorDict({k: torch.zeros((), dtype=dt).expand(s) for k, (s, dt) in fields.items()}, [req.videos])
            skeleton.memmap_like(self.root, num_threads=0)
            (self.root / CHUNK_DIR).mkdir(exist_ok=True)
            _write_meta(self.root, {**self.identity, "complete": False, "simb_version": simb_version(),
                                    "generator_fingerprint": generator_fingerprint(), "chunks": {}})
        except OSError as e:
            _remove_simb_files(self.root, rmdir=False, keep_lock=keep_lock)
            raise SimbError(f"{self.where}: cannot create the dataset's files ({e.strerror or e}); nothing was kept") from None

    def fill(self, pending: Sequence[int], workers: int | None, progress: bool, executor: str = "local") -> None:
        """Generate the pending chunks, then mark the dataset complete."""
        t0 = time.time()
        self.render(pending, range(self.req.num_chunks), workers, progress, executor)
        self.finish(t0)

    def render(self, pending: Sequence[int], share: Sequence[int], workers: int | None, progress: bool,
               executor: str, desc: str = "") -> None:
        """Generate the pending chunks (of `share`, which the progress bar counts)."""
        req, root = self.req, self.root
        total = self.videos(share)
        bar = progress_bar(total=total, initial=total - self.videos(pending), unit="video",
                           desc=f"generate {req.preset}/{req.split}{desc}", disable=not progress)
        try:
            _run_chunks([(str(root), req, c) for c in pending], workers, bar, executor)
        except (OSError, BrokenProcessPool) as e:
            done = len(_done_chunks(root))
            cause = ("a worker process died (killed by a signal, out of memory, or failed to start)" if isinstance(e, BrokenProcessPool)
                     else f"writing failed ({e.strerror or e})")
            raise SimbError(f"{self.where}: {cause}; {done} of {req.num_chunks} chunk(s) are finished and kept: "
                            f"rerun the same command to resume") from None
        finally:
            bar.close()

    def all_done(self) -> bool:
        return len(_done_chunks(self.root)) >= self.req.num_chunks if (self.root / CHUNK_DIR).is_dir() else False

    def finish(self, t0: float) -> None:
        """Mark the dataset complete, with every chunk's checksum (from its marker). Every way of generating a
        dataset (one process, shards in any order) ends here, so their metadata is the same."""
        req, root = self.req, self.root
        checksums = {}
        for c in range(req.num_chunks):
            checksums[str(c)] = json.loads((root / CHUNK_DIR / f"{c:06d}.json").read_text())["sha256"]
        meta = read_meta(root) or {}
        meta.update({**self.identity, "complete": True, "simb_version": simb_version(),
                     "generator_fingerprint": generator_fingerprint(), "chunks": checksums})
        meta["wall_time_s_last_run"] = round(time.time() - t0, 3)
        _write_meta(root, meta)


def generate_dataset(
    out_dir: str | os.PathLike,
    scene_config: SceneConfig,
    preset_name: str,
    split: str,
    videos: int,
    frames: int,
    seed: int,
    workers: int | None = 1,
    force: bool = False,
    chunk_size: int | None = None,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
    executor: str = "local",
    on_shard_end: Callable[[int, int, bool], None] | None = None,
) -> Path:
    """Write (or resume) a dataset; returns its directory. Raises SimbError (one line) on bad input before writing
    anything; force=True replaces a simb dataset there, once the new one is complete.

    Args:
        out_dir: the dataset directory (created; a killed run resumes there with the same arguments).
        scene_config: the scenes' parameters, e.g. ``PRESETS["simb"]``.
        preset_name: the preset's name, recorded in the metadata.
        split: "train", "test" or "val"; each split has its own seed stream.
        videos: number of videos V.
        frames: frames per video T.
        seed: scene seed in [0, 2**32): scene k of (preset, seed, split) is a pure function of these.
        workers: worker processes (Warp CPU kernels run on one thread each); with executor="ray", Ray tasks in
            flight at once. None: 1 worker process, or as many Ray tasks as Ray schedules.
        force: replace a simb dataset made with other parameters (never files simb did not write).
        chunk_size: videos per chunk (default: about 128 MB a chunk).
        progress: show a progress bar.
        shard: (i, n) writes only the i-th of n shares of the chunks (1 <= i <= n): run n such calls, at the same
            time or not, on one machine or several sharing the file system, with otherwise equal arguments; the
            one that finds every chunk finished marks the dataset complete. Any split gives the same bytes.
        executor: "local" (worker processes on this machine) or "ray" (each chunk a Ray task: the `cluster` extra; on the
            cluster RAY_ADDRESS names, else on a local Ray started for this call).
        on_shard_end: with shard, called once inside the shard's last locked section with (finished chunks, chunks,
            whether this call marked the dataset complete): what the shard saw before other shards move on, so a
            report of it cannot be overtaken by another shard completing the dataset a moment later.

    Example:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from kernels import PRESETS
        >>> root = generate_dataset(tempfile.mkdtemp() + "/simb", PRESETS["simb"], "simb", "test", 2, 5, 0,
        ...                         progress=False)
        >>> TensorDict.load_memmap(root)["pixels"].shape
        torch.Size([2, 5, 64, 64, 3])
    """
    _need_int("videos", videos, 1)
    _need_int("frames", frames, 1)
    if workers is not None:
        _need_int("workers", workers, 1)
    if executor not in EXECUTORS:
        raise SimbError(f"executor={executor!r}: unknown; choose one of {', '.join(EXECUTORS)}")
    if shard is not None:
        i, n = _check_shard(shard)
        if force:
            raise SimbError(f"shard={i}/{n}: cannot be combined with force=True (shards fill one dataset together; "
                            f"replace it first with one unsharded run with force=True, or use another directory)")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise SimbError(f"seed={seed!r}: must be an integer in [0, 2**32)")
    split_stream(split)
    if not isinstance(scene_config, SceneConfig):
        raise SimbError(f"scene_config={scene_config!r}: must be a SceneConfig")
    if chunk_size is not None:
        _need_int("chunk_size", chunk_size, 1)
    if executor == "ray":
        _import_ray()
    root = Path(out_dir)
    where = f"out_dir={str(root)!r}"
    space_at = _check_out_dir(root)
    if root.is_dir() and read_meta(root) is None:
        foreign = _foreign_entries(root)
        if foreign:
            raise SimbError(f"{where}: not empty and not a simb dataset (holds {_names(foreign)}); simb writes only "
                            f"into a new or empty directory and never deletes files it did not write")
    if shard is not None:
        try:
            return _generate_shard(root, where, space_at, scene_config, preset_name, split, videos, frames, seed,
                                   workers, chunk_size, progress, shard, executor, on_shard_end)
        except OSError as e:
            raise SimbError(f"{where}: {e.strerror or e} ({e.filename}); finished chunks are kept: rerun the same "
                            f"command to resume") from None

    created = []  # directories made here, removed again if nothing is generated
    for d in reversed([root, *root.parents]):
        if not d.exists():
            try:
                d.mkdir()
            except FileExistsError:  # another process made it a moment ago: not ours to remove
                continue
            except OSError as e:
                raise SimbError(f"{where}: cannot create directory {str(d)!r} ({e.strerror})") from None
            created.append(d)
    lock = DirLock(root, "generating a dataset")
    try:
        lock.acquire()
    except BaseException as e:
        # Refused (SimbError): another process took the directory between our mkdir and our lock, and is writing
        # in it now. Only a lock that failed otherwise leaves our directories ours to remove.
        for d in reversed(created if not isinstance(e, SimbError) else []):
            _remove_simb_files(d, rmdir=True)
        if isinstance(e, OSError):
            raise SimbError(f"{where}: cannot lock it ({e.strerror or e})") from None
        raise
    try:
        return _generate_locked(root, where, space_at, scene_config, preset_name, split, videos, frames, seed,
                                workers, force, chunk_size, progress, created, executor)
    except OSError as e:  # what the steps above do not turn into their own message (the metadata's last write)
        raise SimbError(f"{where}: {e.strerror or e} ({e.filename}); finished chunks are kept: rerun the same "
                        f"command to resume") from None
    finally:
        lock.release()


def _memory_workers(workers: int | None, executor: str) -> int:
    """How many chunks may be rendered at once on this machine (for the memory check)."""
    return workers or (1 if executor == "local" else os.cpu_count() or 1)


def _generate_locked(root, where, space_at, cfg, preset_name, split, videos, frames, seed, workers, force, chunk_size,
                     progress, created, executor="local") -> Path:
    req = GenerateRequest(cfg, preset_name, split, videos, frames, seed, chunk_size or default_chunk_size(cfg, frames))
    existing = read_meta(root)
    if existing is not None and existing.get("format") == FORMAT and not force:
        # The chunk layout does not change a byte of the data: a resume keeps the layout it started with.
        if chunk_size is None and isinstance(existing.get("chunk_size"), int):
            req = GenerateRequest(cfg, preset_name, split, videos, frames, seed, existing["chunk_size"])
        diffs = _differences(_flat(existing), _flat(req.identity()))
        if diffs:
            raise SimbError(f"{where}: holds a dataset made with other parameters ({'; '.join(diffs)}); "
                            f"pass force=True to replace it")
        have, now = existing.get("generator_fingerprint"), generator_fingerprint()
        if have != now:
            raise SimbError(f"{where}: stale: made by another version of the generator (fingerprint {_short(have)}, "
                            f"this code {_short(now)}), so its bytes may differ from what this code writes; pass "
                            f"force=True to regenerate it")
        if existing.get("complete"):
            if progress:
                print(f"{root}: already complete ({videos} videos); force=True (simb generate --force) regenerates it")
            return root
        target = _Target(root, where, req, req.identity())
        pending = target.pending()
        target.preflight(pending, space_at, _memory_workers(workers, executor))
        target.fill(pending, workers, progress, executor)
        return root

    if _entries(root):  # a simb dataset (or what is left of one) to replace
        foreign = _foreign_entries(root)
        if foreign:
            raise SimbError(f"{where}: holds files simb did not write ({_names(foreign)}) beside the dataset; simb "
                            f"replaces only its own files: move them away first")
        if not force:
            raise SimbError(f"{where}: holds an unfinished dataset without simb metadata (its creation was "
                            f"interrupted); pass force=True to replace it")
        return _replace(root, where, space_at, req, workers, progress, executor)

    target = _Target(root, where, req, req.identity())
    try:
        pending = target.pending()
        target.preflight(pending, space_at, _memory_workers(workers, executor))
        target.create()
    except BaseException:
        _remove_simb_files(root, rmdir=False)
        for d in reversed(created):
            with contextlib.suppress(OSError):
                d.rmdir()
        raise
    target.fill(pending, workers, progress, executor)
    return root


def _shard_request(root: Path, cfg, preset_name, split, videos, frames, seed, chunk_size):
    """The dataset's metadata there now (None where there is none yet) and the request; a resume, or a shard that
    arrives after another created the dataset, keeps the chunk layout recorded there unless chunk_size is given."""
    existing = read_meta(root) if root.is_dir() else None
    if chunk_size is None and existing is not None and isinstance(existing.get("chunk_size"), int):
        chunk_size = existing["chunk_size"]
    return existing, GenerateRequest(cfg, preset_name, split, videos, frames, seed,
                                     chunk_size or default_chunk_size(cfg, frames))


def _check_same(existing: dict, req: GenerateRequest, where: str) -> None:
    """A shard joins a dataset only where it was made with the same parameters by the same generator code."""
    hint = "every shard needs the same arguments; to replace the dataset, run one unsharded generate with force=True"
    diffs = _differences(_flat(existing), _flat(req.identity()))
    if diffs:
        raise SimbError(f"{where}: holds a dataset made with other parameters ({'; '.join(diffs)}); {hint}")
    have, now = existing.get("generator_fingerprint"), generator_fingerprint()
    if have != now:
        raise SimbError(f"{where}: stale: made by another version of the generator (fingerprint {_short(have)}, this "
                        f"code {_short(now)}), so its bytes may differ from what this code writes; {hint}")


def _generate_shard(root: Path, where: str, space_at: Path, cfg, preset_name, split, videos, frames, seed, workers,
                    chunk_size, progress, shard: tuple[int, int], executor: str,
                    on_shard_end: Callable[[int, int, bool], None] | None = None) -> Path:
    """Shard (i, n) of a dataset, beside any other shards running now (see the module's docstring)."""
    i, n = shard
    existing, req = _shard_request(root, cfg, preset_name, split, videos, frames, seed, chunk_size)
    if existing is not None:
        _check_same(existing, req, where)
    target = _Target(root, where, req, req.identity())
    share = shard_chunks(req.num_chunks, shard)
    # Everything that can fail on the request itself fails here, before a directory is made.
    target.preflight(target.pending(share), space_at, _memory_workers(workers, executor))
    for d in reversed([root, *root.parents]):
        try:
            d.mkdir()
        except FileExistsError:  # there already, or another shard made it a moment ago
            pass
        except OSError as e:
            raise SimbError(f"{where}: cannot create directory {str(d)!r} ({e.strerror})") from None
    lock = SharedDirLock(root, f"generating shard {i}/{n} of a dataset")
    lock.acquire()
    try:
        with lock.section():  # the first shard creates the files; the others wait here, then check them
            existing, req = _shard_request(root, cfg, preset_name, split, videos, frames, seed, chunk_size)
            target = _Target(root, where, req, req.identity())
            if existing is None:
                foreign = _foreign_entries(root)
                if foreign:
                    raise SimbError(f"{where}: not empty and not a simb dataset (holds {_names(foreign)}); simb "
                                    f"writes only into a new or empty directory and never deletes files it did not write")
                # Files without metadata are what a creator killed in this section left: no one else is creating.
                _remove_simb_files(root, rmdir=False, keep_lock=True)
                target.create(keep_lock=True)
            else:
                _check_same(existing, req, where)
        share = shard_chunks(req.num_chunks, shard)
        pending = target.pending(share)
        if pending:
            target.preflight(pending, space_at, _memory_workers(workers, executor))
        t0 = time.time()
        target.render(pending, share, workers, progress, executor, desc=f" shard {i}/{n}")
        with lock.section():  # the shard that finds every chunk finished completes the metadata, once
            meta = read_meta(root) or {}
            completed_here = not meta.get("complete") and target.all_done()
            if completed_here:
                target.finish(t0)
            if on_shard_end is not None:
                on_shard_end(len(_done_chunks(root)), req.num_chunks, completed_here)
        return root
    finally:
        lock.release()


def _replace(root: Path, where: str, space_at: Path, req: GenerateRequest, workers: int | None, progress: bool,
             executor: str = "local") -> Path:
    """Build the new dataset beside the old one, resuming an interrupted build, then swap and delete the old one."""
    staging = root.parent / f".{root.name}{STAGING_SUFFIX}"
    identity = req.identity()
    target = _Target(staging, where, req, identity)
    if staging.exists():
        meta = read_meta(staging)
        same = meta is not None and not _differences(_flat(meta), _flat(identity)) \
            and meta.get("generator_fingerprint") == generator_fingerprint()
        if not same:
            foreign = _foreign_entries(staging) if staging.is_dir() else [staging.name]
            if foreign:
                raise SimbError(f"{where}: {str(staging)!r}, where its replacement is built, holds files simb did "
                                f"not write ({_names(foreign)}): move them away first")
            _remove_simb_files(staging, rmdir=False)
    fresh = not staging.exists() or not _entries(staging)
    pending = target.pending() if not fresh else range(req.num_chunks)
    target.preflight(pending, space_at, _memory_workers(workers, executor), kept=_disk_bytes(root))
    staging.mkdir(exist_ok=True)
    with DirLock(staging, "generating a dataset"):
        if fresh:
            try:
                target.create()
            except BaseException:
                _remove_simb_files(staging, rmdir=True)
                raise
        target.fill(pending, workers, progress, executor)
        _exchange(root, staging)
        _remove_simb_files(staging, rmdir=True)  # the old dataset, now under the staging name
    return root
