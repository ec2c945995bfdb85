"""One training run on K processes or GPUs: torchrun's environment, BatchNorm over the global batch, and `--nproc`.

`simb train --nproc K ...` runs torch.distributed.run in-process, which starts K copies of `simb train ...` (the same
flags, without --nproc); `torchrun --nproc-per-node K -m agents_free_training.cli train ...` does the same by hand.
Each process finds its rank in the environment (env:// rendezvous) and:

- takes the contiguous slice [r B/K, (r+1) B/K) of every step's B windows (batches.StepBatches), so the data order
  stays a pure function of the step and a resume repeats it;
- normalises with BatchNorm whose batch statistics are those of the whole global batch (norms.py's
  `SyncBatchNorm2d` for native numerics, `SyncExactBatchNorm2d` for exact ones: the per-rank sums are all-reduced
  differentiably, so the running statistics and the gradients are those of one process over B windows, up to float summation order);
  GroupNorm is per sample and needs nothing;
- draws the `random` hourglass maps of the whole global batch from the model's generator and keeps its own slice
  (`ShardedRandomMaps`), so every rank's generator is where one process's would be and checkpoints carry that state;
- averages gradients with DistributedDataParallel: each rank's loss is the mean over its B/K windows, and the mean of
  the K local means is the global mean, so DDP's averaged gradient is the single-process gradient;
- logs the mean of the K local losses (the global batch's loss).

Rank 0 alone takes the run directory's lock and writes config.json, metrics.jsonl and checkpoints; it broadcasts its
verdict (the checkpoint to resume from, or the one-line error that refused the run) to the other ranks, which never
touch the run directory. Backend gloo on CPU, nccl on CUDA (process r uses cuda:LOCAL_RANK).
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import sys
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel

from kernels.simb_errors import SimbError

from .batches import DATA_WORKER_LOST_STATUS
from .errors import StudyError
from .model import RandomMaps
from .norms import ExactBatchNorm2d, SyncBatchNorm2d, SyncExactBatchNorm2d
from .run_config import TrainConfig

TIMEOUT_ENV = "SIMB_DIST_TIMEOUT_S"
"""Environment variable: seconds a rank waits in a training collective before the run fails (default 600)."""

DEFAULT_TIMEOUT_S = 600
SETUP_TIMEOUT_S = 6 * 3600
"""How long ranks > 0 wait for rank 0's verdict: rank 0 may be generating the dataset first."""

LAUNCHER_PID_ENV = "SIMB_TORCHRUN_PID"
"""Set by `simb train --nproc`: the launcher's pid, so a worker that finds itself orphaned at start exits."""

TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")

PEER_LOST_STATUS = 5
"""Exit status of a rank whose collective failed because another rank died: the dead rank is the one to name."""

OWN_STOP_STATUSES = (2, 3, DATA_WORKER_LOST_STATUS)
"""Exit statuses of a rank that stopped itself and printed why (bad input, a non-finite loss, a lost data worker)."""


# --------------------------------------------------------------------------------------------------
# How many processes, and what they can run
def divisors(n: int) -> list[int]:
    return [k for k in range(1, n + 1) if n % k == 0]


def torchrun_world_size() -> int | None:
    """WORLD_SIZE when this process was started by torchrun (RANK, WORLD_SIZE and LOCAL_RANK set), else None."""
    if not all(k in os.environ for k in TORCHRUN_ENV):
        return None
    try:
        return int(os.environ["WORLD_SIZE"])
    except ValueError:
        raise StudyError(f"WORLD_SIZE={os.environ['WORLD_SIZE']!r}: must be an integer (set by torchrun)") from None


def check_processes(cfg: TrainConfig, nproc: int | None) -> int:
    """The number of processes the run trains on (1: this process alone), or a one-line StudyError.

    nproc: `--nproc` (None when not given). Under torchrun the world size comes from its environment, and a
    --nproc given there must agree with it."""
    if nproc is not None and (not isinstance(nproc, int) or nproc < 1):
        raise StudyError(f"nproc={nproc!r}: must be an integer >= 1")
    env = torchrun_world_size()
    if env is not None and nproc is not None and nproc != env:
        raise StudyError(f"nproc={nproc}: this process was started by torchrun with WORLD_SIZE={env}; "
                         f"give --nproc {env} or leave it out")
    k, name = (env, "WORLD_SIZE") if env is not None else (nproc or 1, "nproc")
    if k < 1:
        raise StudyError(f"{name}={k}: must be >= 1")
    if k == 1:
        return 1
    if cfg.batch_size % k:
        allowed = ", ".join(map(str, divisors(cfg.batch_size)))
        raise StudyError(f"{name}={k}: must divide the batch size {cfg.batch_size} (each process takes "
                         f"batch/{name} windows of every step); allowed: {allowed}")
    if cfg.precision != "fp32":
        raise StudyError(f"precision={cfg.precision!r}: {name}={k} trains in fp32 only (the synchronized "
                         f"BatchNorm is not written for bf16 autocast); use --precision fp32")
    if cfg.device.startswith("cuda"):
        if ":" in cfg.device:
            raise StudyError(f"device={cfg.device!r}: with {name}={k} process r uses cuda:LOCAL_RANK; give cuda")
        local = int(os.environ.get("LOCAL_WORLD_SIZE", k))
        have = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if have < local:
            raise StudyError(f"{name}={k}: needs {local} GPUs for device cuda (one per process), "
                             f"this machine has {have}")
    return k


# --------------------------------------------------------------------------------------------------
# Random maps that see the global batch
class ShardedRandomMaps(RandomMaps):
    """RandomMaps drawing the maps of the global batch (K times this rank's frames) and keeping this rank's slice.

    Every rank's generator then advances as one process's would, and the maps rank r uses are exactly those one
    process would give to its windows r B/K .. (r+1) B/K - 1 (for every random_share)."""

    shard_rank = 0
    shard_size = 1
    stream_device: torch.device | None = None

    def forward(self, count, map_shape, frames_per_sample, device, dtype):  # -> [count, C, h, w] channels_last
        full = super().forward(count * self.shard_size, map_shape, frames_per_sample, device, dtype)
        return full[self.shard_rank * count:(self.shard_rank + 1) * count]

    def set_extra_state(self, state: dict) -> None:
        # Rank 0 saved its stream as cuda:0; a Philox state (seed, offset) continues on this rank's GPU unchanged.
        dev = self.stream_device
        if dev is not None and dev.type == "cuda" and torch.device(state["device"]).type == "cuda":
            state = {**state, "device": str(dev)}
        super().set_extra_state(state)


def synchronize_model(model: nn.Module, group, size: int, rank: int, device: torch.device) -> nn.Module:
    """Turn `model`'s BatchNorm layers and random maps into their global-batch versions, in place (same state dict)."""
    for m in model.modules():
        if type(m) is nn.BatchNorm2d:
            m.__class__ = SyncBatchNorm2d
        elif type(m) is ExactBatchNorm2d:
            m.__class__ = SyncExactBatchNorm2d
        elif type(m) is RandomMaps:
            m.__class__ = ShardedRandomMaps
            m.shard_rank, m.shard_size, m.stream_device = rank, size, device
            continue
        elif isinstance(m, nn.modules.batchnorm._BatchNorm):
            raise StudyError(f"norm={type(m).__name__}: no synchronized form for several processes")
        else:
            continue
        m.sync_group, m.sync_size = group, size
    return model


# --------------------------------------------------------------------------------------------------
# The process group of one run
def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its launcher dies (torchrun starts workers in sessions of their own,
    so killing the launcher's process group would otherwise leave them training)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if launcher and launcher.isascii() and launcher.isdigit() and os.getppid() != int(launcher):
        os._exit(1)  # the launcher died before the request took effect


def timeout_s() -> float:
    raw = os.environ.get(TIMEOUT_ENV, str(DEFAULT_TIMEOUT_S))
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise StudyError(f"{TIMEOUT_ENV}={raw!r}: must be a number of seconds > 0")
    return value


class World:
    """This process's place in a K-process run, from torchrun's environment; a context manager that joins the
    process group (gloo on CPU, nccl on CUDA) and leaves it (destroy_process_group)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.rank = int(os.environ["RANK"])
        self.size = int(os.environ["WORLD_SIZE"])
        self.local_rank = int(os.environ["LOCAL_RANK"])
        self.cuda = cfg.device.startswith("cuda")
        self.device = torch.device("cuda", self.local_rank) if self.cuda else torch.device("cpu")
        self.backend = "nccl" if self.cuda else "gloo"
        self.timeout = timedelta(seconds=timeout_s())
        self.group = None
        self.setup_group = None
        self.announced = False
        self._ddp: DistributedDataParallel | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def shard(self) -> tuple[int, int]:
        return self.rank, self.size

    def __enter__(self) -> "World":
        _die_with_parent()
        if self.cuda:
            torch.cuda.set_device(self.device)
        dist.init_process_group(self.backend, init_method="env://", timeout=self.timeout)
        self.group = dist.new_group(timeout=self.timeout)  # the norms' and the loss's collectives, apart from DDP's
        self.setup_group = dist.new_group(backend="gloo", timeout=timedelta(seconds=SETUP_TIMEOUT_S))
        return self

    def __exit__(self, kind, value, tb) -> None:
        # No barrier: every collective has completed by now on every rank (the last is check_replicas, or the
        # verdict), and a rank that stopped early must not be waited for.
        if dist.is_initialized():
            dist.destroy_process_group()

    # ..............................................................................................
    def prepare(self, model: nn.Module) -> nn.Module:
        """Synchronized norms and sharded random maps, in place (before the model moves to its device)."""
        return synchronize_model(model, self.group, self.size, self.rank, self.device)

    def wrap(self, model: nn.Module) -> DistributedDataParallel:
        """The DDP wrapper that averages gradients (made once). Buffers are not re-broadcast before each forward: the
        running statistics come from all-reduced batch statistics, the same on every rank (check_replicas checks).
        Synthetic hourglass inputs leave the stem unused;
        DDP then leaves those gradients None, as one process does."""
        if self._ddp is None:
            unused = getattr(getattr(model, "config", None), "hourglass_input", "visual") != "visual"
            self._ddp = DistributedDataParallel(model, device_ids=[self.local_rank] if self.cuda else None,
                                                forward_sync_buffers=False, find_unused_parameters=unused)
        return self._ddp

    def mean_loss(self, loss: Tensor) -> float:
        """The global batch's loss: the mean of the K local means (equal local batches)."""
        total = loss.detach().clone()
        dist.all_reduce(total, group=self.group)
        return (total / self.size).item()

    # ..............................................................................................
    def announce_setup(self, checkpoint: dict | None) -> None:
        """Rank 0: the run directory is checked, the dataset ready; send the checkpoint to resume from (or None)."""
        dist.broadcast_object_list([("ok", checkpoint)], src=0, group=self.setup_group)
        self.announced = True

    def announce_failure(self, exc: BaseException) -> None:
        """Rank 0, refused before training: tell the waiting ranks why, so they stop with the same status."""
        if self.announced or not dist.is_initialized():
            return
        self.announced = True
        if isinstance(exc, SimbError):
            what = (str(exc), getattr(exc, "exit_status", 2))
        else:
            what = (f"rank 0 stopped before training ({type(exc).__name__}: {exc})", 1)
        try:
            dist.broadcast_object_list([("error", what)], src=0, group=self.setup_group)
            dist.barrier(group=self.setup_group)  # leaving before they have read it would cut their connection
        except Exception:  # the others are gone already: nothing left to tell
            pass

    def receive_setup(self) -> dict | None:
        """Ranks > 0: wait for rank 0's verdict; the checkpoint to resume from, or rank 0's error raised here."""
        box: list = [None]
        dist.broadcast_object_list(box, src=0, group=self.setup_group)
        kind, payload = box[0]
        if kind == "error":
            dist.barrier(group=self.setup_group)
            raise StudyError(payload[0], exit_status=payload[1])
        return payload

    def check_replicas(self, model: nn.Module) -> None:
        """Every rank's parameters, buffers and random stream equal rank 0's, bit for bit (a StudyError if not)."""
        state = [t for t in model.state_dict().values() if isinstance(t, Tensor)]
        extra = [v["state"] for v in model.state_dict().values() if isinstance(v, dict) and "state" in v]
        mine = torch.cat([t.detach().reshape(-1).to("cpu", torch.float64) for t in state + extra])
        theirs = mine.clone()
        dist.broadcast(theirs, src=0, group=self.setup_group)
        differ = torch.tensor([float((mine != theirs).sum())])
        dist.all_reduce(differ, group=self.setup_group)
        if differ.item():
            raise StudyError(f"nproc={self.size}: the ranks' models differ in {int(differ.item())} entries after "
                             f"training (a synchronisation bug); the checkpoint holds rank 0's", exit_status=1)


# --------------------------------------------------------------------------------------------------
# The launcher behind `simb train --nproc K`
def worker_argv(parser: argparse.ArgumentParser, args: argparse.Namespace, drop: tuple[str, ...]) -> list[str]:
    """The flags of `args` (parsed by `parser`) that differ from their defaults, as a command line again."""
    out: list[str] = []
    for action in parser._actions:  # argparse has no public accessor for a parser's actions
        longs = [s for s in action.option_strings if s.startswith("--")]
        if not longs or action.dest in drop or action.dest == "help":
            continue
        value = getattr(args, action.dest, None)
        if value is None or value == action.default:
            continue
        flag = longs[0]
        if isinstance(action, argparse.BooleanOptionalAction):
            out.append(flag if value else "--no-" + flag[2:])
        elif isinstance(action, argparse._StoreTrueAction):
            out.append(flag)
        elif isinstance(action, argparse._StoreAction) and action.nargs is None:
            out += [flag, str(value)]
        else:
            raise TypeError(f"{flag}: no command-line form for {type(action).__name__}")
    return out


def lost_peer(exc: BaseException) -> bool:
    """Whether a collective failed because another rank went away (its connection closed or reset)."""
    return isinstance(exc, dist.DistError) or (isinstance(exc, RuntimeError) and "gloo" in str(exc))


def _blamed(failures: dict) -> int:
    """The rank whose failure stopped the run: one killed by a signal the launcher does not send (SIGKILL, SIGSEGV,
    ...), else the lowest that exited by itself, else the lowest (the launcher SIGTERMs the others once one fails,
    and a rank whose peer died exits with PEER_LOST_STATUS)."""
    killed = sorted(r for r, f in failures.items() if f.exitcode < 0 and -f.exitcode != signal.SIGTERM)
    own = sorted(r for r, f in failures.items() if f.exitcode > 0 and f.exitcode != PEER_LOST_STATUS)
    return (killed or own or sorted(failures))[0]


def failure_report(failures: dict, nproc: int) -> tuple[str | None, int]:
    """(the line to print, or None where the rank printed its own; the exit status) of a failed K-process run."""
    rank = _blamed(failures)
    code = failures[rank].exitcode
    if code < 0:
        name = signal.Signals(-code).name
        hint = " (what the OOM killer sends when memory runs out)" if -code == signal.SIGKILL else ""
        return (f"rank {rank} of {nproc} was killed by {name}{hint}; the run stopped: rerun the same command to "
                f"resume from its last checkpoint"), 128 - code
    if code in OWN_STOP_STATUSES:
        return None, code
    return f"rank {rank} of {nproc} exited with status {code} (its output is above); the run stopped", code


def launch(nproc: int, command: list[str], threads: int) -> int:
    """Run `python -m agents_free_training.cli <command>` on nproc processes with torch.distributed.run (in this
    process: it is the launcher), standalone rendezvous on a free local port; the exit status of the run."""
    # torch.distributed.run is the launcher only `--nproc` needs; importing it costs every other command nothing.
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import get_args_parser, run

    timeout_s()  # a bad SIMB_DIST_TIMEOUT_S is refused once, here, not by each rank
    os.environ[LAUNCHER_PID_ENV] = str(os.getpid())
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))  # each rank sets its own threads; this stops a warning
    # A killed rank's multiprocessing resource tracker frees what the rank left and warns about it on our stderr;
    # the launcher's one line already says the rank died.
    os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [os.environ.get("PYTHONWARNINGS"),
                                                          "ignore::UserWarning:multiprocessing.resource_tracker"]))
    logging.getLogger("torch.distributed.elastic").setLevel(logging.CRITICAL)  # failures are reported below
    args = get_args_parser().parse_args(["--standalone", "--nproc-per-node", str(nproc), "--max-restarts", "0",
                                         "--module", "agents_free_training.cli", *command])
    try:
        run(args)
    except ChildFailedError as e:
        line, code = failure_report(e.failures, nproc)
        if line:
            print(f"simb train: error: {line}", file=sys.stderr)
        return code
    except SignalException as e:
        print(f"simb train: interrupted ({e.sigval.name}); rerun the same command to resume", file=sys.stderr)
        return 130
    return 0
