"""The agents-free trainer: RPCIN learns from passive rollouts, resumably, with the reference's loss and schedule."""

from __future__ import annotations

import json
import math
import os
import shutil
import re
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from envs.atomic_files import atomic_write_text, remove_stale_temps
from envs.dir_lock import LOCK_FILE, DirLock
from envs.progress import progress_bar

from .batches import TrainBatches
from .distributed import World
from .errors import StudyError
from .model import RPCIN, count_parameters
from .objective import WarmupCosineLR, lr_at, prediction_loss, tau_at, time_weights
from .run_config import TrainConfig, autocast, check_precision_support, config_json, to_dict, with_defaults
from .run_dir import (CHECKPOINT, CONFIG, METRICS, RESULTS, RUN_FILES, atomic_torch_save, build_model, git_commit,
                      load_checkpoint, read_json, run_meta)
from .run_logger import check_logger, log_record, make_logger
from .seeds import random_input_seed
from .windows import split_window

NONFINITE_STOP_STATUS = 3
"""Exit status of a run that stopped itself (non-finite loss or gradients); bad input exits 2."""


def nonfinite_gradients(model: torch.nn.Module) -> list[str]:
    """Names of parameters with non-finite gradient entries; those entries are set to 0 in place."""
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    # Almost every step is finite: one multi-tensor max-|g| (finite exactly when every entry is; NaN and inf
    # propagate) answers that instead of an isfinite + all pair per parameter tensor.
    if not grads or torch.isfinite(torch.nn.utils.get_total_norm(grads, float("inf"))):
        return []
    bad = []
    for name, p in model.named_parameters():
        if p.grad is not None and not torch.isfinite(p.grad).all():
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
            bad.append(name)
    return bad


@dataclass
class StepReport:
    """What one optimiser step did."""

    loss: float
    """The time-weighted loss of the step's batch (before the update)."""
    nonfinite_grad_params: list[str]
    """Parameters whose non-finite gradient entries were zeroed (cfg.nonfinite_grads == "zero")."""
    stepped: bool
    """False when the loss was not finite: nothing was updated."""


def train_step(model: RPCIN, opt: torch.optim.Optimizer, cfg: TrainConfig, step: int, pixels: torch.Tensor,
               boxes: torch.Tensor, loss_mean=None, schedule: torch.optim.lr_scheduler.LRScheduler | None = None
               ) -> StepReport:
    """One step of the reference's schedule on one batch: pixels uint8 [B, L, H, W, 3], boxes [B, L, N, 4] px.

    With cfg.precision "bf16" the forward pass runs under bf16 autocast; the predictions are cast back to float32,
    so the loss, the gradients reaching the float32 weights and Adam's state are float32.

    loss_mean: on one of K processes (distributed.World.mean_loss), the loss tensor -> the global batch's loss, so
    every rank reports, and stops on, the same value.

    schedule: the run's learning-rate scheduler (objective.WarmupCosineLR), stepped after the update so the next step runs at
    its rate; None keeps the optimiser's rate as it is (the benchmarks time steps at the peak rate).
    """
    device = next(model.parameters()).device
    window = split_window(pixels.to(device, non_blocking=True), boxes.to(device, non_blocking=True), cfg.t_ref)
    with autocast(cfg):
        pred = model(window.frames, window.ref_boxes, cfg.t_pred)  # [B, T_pred, N, 4]
    loss = prediction_loss(pred.float(), window.targets, time_weights(tau_at(cfg, step), cfg.t_pred).to(device))
    value = loss.item() if loss_mean is None else loss_mean(loss)
    if not math.isfinite(value):
        return StepReport(value, [], stepped=False)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    bad = nonfinite_gradients(model)
    if bad and cfg.nonfinite_grads == "stop":
        return StepReport(value, bad, stepped=False)
    opt.step()
    if schedule is not None:
        schedule.step()
    return StepReport(value, bad, stepped=True)


def make_optimizer(model: RPCIN, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam with the reference's L2 penalty added to the gradient (not decoupled), updating as cfg.adam says."""
    kernel = {"foreach": {"foreach": True}, "loop": {"foreach": False}, "fused": {"fused": True}}[cfg.adam]
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **kernel)


def restore_training_state(model: RPCIN, opt: torch.optim.Optimizer, schedule: WarmupCosineLR, ckpt: dict) -> None:
    """Weights, optimiser and schedule where a checkpoint left them. The optimiser's state holds the rate of the next
    step; the scheduler's, its position. A checkpoint without scheduler state (written before the schedule was an
    lr_scheduler) puts the schedule at its step."""
    model.load_state_dict(ckpt["model"])
    kernels = [(g["foreach"], g["fused"]) for g in opt.param_groups]
    opt.load_state_dict(ckpt["optimizer"])
    # The checkpoint's groups name the update kernel that wrote them (runs before cfg.adam: the per-tensor loop,
    # the same floats as foreach); the optimiser keeps the one the config asks for.
    for g, (foreach, fused) in zip(opt.param_groups, kernels):
        g["foreach"], g["fused"] = foreach, fused
    if "scheduler" in ckpt:
        schedule.load_state_dict(ckpt["scheduler"])
    else:
        schedule.seek(int(ckpt["step"]))


def check_device(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise StudyError(f"device={device!r}: no CUDA device on this machine; use cpu")


# --------------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    final_loss: float
    wall_time_s: float
    samples_per_s: float
    data_wait_fraction: float


class Trainer:
    """Trains one run in `run_dir`; `run()` resumes from the directory's checkpoint when there is one.

    The run directory is locked while training (a second trainer there is refused, naming the first), and
    `force` starts over in a directory that holds another config, deleting only the files simb writes there.

    Args:
        cfg: the run's config, from ``resolve_config`` (a protocol fills every field not given).
        run_dir: where config.json, metrics.jsonl, checkpoint.pt and results.json go.
        progress: show a progress bar and the model's size.
        force: start over in a directory that holds another config.
        logger: also mirror the metrics into a TorchRL logger: none, csv, tensorboard, wandb or mlflow.
        world: this process's place in a run on several processes (distributed.World), or None for one process.
            Rank 0 owns the run directory (lock, config, metrics, checkpoints); the others only train.

    Example:
        >>> import tempfile
        >>> from agents_free_training.run_config import resolve_config
        >>> tmp = tempfile.mkdtemp()
        >>> cfg = resolve_config({"protocol": "tiny", "steps": 2, "data_root": tmp + "/data", "threads": 1})
        >>> Trainer(cfg, tmp + "/run", progress=False).run().steps
        2
    """

    def __init__(self, cfg: TrainConfig, run_dir: str | os.PathLike, progress: bool = True, force: bool = False,
                 logger: str = "none", world: World | None = None) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.force = force
        self.logger = logger  # not part of the config: where metrics are mirrored does not change what is learned
        self.world = world
        self.main = world is None or world.is_main  # writes the run directory

    def run(self) -> TrainResult:
        cfg = self.cfg
        check_device(cfg.device)
        check_precision_support(cfg)
        check_logger(self.logger)
        if not self.main:
            return self._run_locked()  # rank 0 holds the lock and owns the directory
        d = self.run_dir
        if d.exists() and not d.is_dir():
            raise StudyError(f"run_dir={str(d)!r}: exists and is not a directory")
        created = not d.exists()
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StudyError(f"run_dir={str(d)!r}: cannot be created ({e.strerror})") from None
        try:
            with DirLock(d, "training"):
                # every writer of the run's files (training, evaluation) holds this lock: their temporary files
                # here are what a killed one left (a checkpoint's is as large as the checkpoint)
                remove_stale_temps(d, "|".join(re.escape(name) for name in RUN_FILES))
                return self._run_locked()
        except BaseException as e:
            if self.world is not None:
                self.world.announce_failure(e)  # the other ranks wait for rank 0's verdict: they stop too
            if created and {p.name for p in d.iterdir()} <= {LOCK_FILE}:
                shutil.rmtree(d)  # only the lock file this call made: a refused run leaves nothing behind
            raise

    # ..............................................................................................
    def _check_dir(self) -> dict | None:
        """Check that the run directory belongs to this config; return its checkpoint, if any."""
        d, cfg = self.run_dir, self.cfg
        if (d / CONFIG).exists():
            try:
                old = read_json(d / CONFIG, "run config").get("config", {})
            except StudyError as e:
                if not self.force:
                    raise StudyError(f"{e}; restore it, or start over there with force=True") from None
                old = None  # unreadable: with force it is replaced like any other config
            if old is not None:
                old = with_defaults(old)  # fields added since the run started read at their defaults
            new = json.loads(config_json(cfg))
            if old != new:
                if not self.force:
                    diff = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new))
                            if old.get(k) != new.get(k)]
                    raise StudyError(f"run_dir={str(d)!r}: holds a run with another configuration ({'; '.join(diff)}); "
                                     f"use another run directory, or force=True to start over there")
                for p in (CHECKPOINT, METRICS, RESULTS, CONFIG):
                    (d / p).unlink(missing_ok=True)
        return load_checkpoint(d / CHECKPOINT) if (d / CHECKPOINT).exists() else None

    def _run_locked(self) -> TrainResult:
        cfg, world = self.cfg, self.world
        ckpt = self._check_dir() if self.main else world.receive_setup()
        torch.set_num_threads(cfg.threads)
        if world is None:
            model = build_model(cfg).to(torch.device(cfg.device))
        else:
            model = world.prepare(build_model(cfg)).to(world.device)
        opt = make_optimizer(model, cfg)
        schedule = WarmupCosineLR(opt, cfg)  # made before the optimiser's state is loaded: that state has the rate
        start, wall, wait = 0, 0.0, 0.0
        model.reseed_random_input(random_input_seed(cfg.seed, "train"))
        if ckpt is not None:
            restore_training_state(model, opt, schedule, ckpt)
            start, wall, wait = ckpt["step"], ckpt["train_time_s"], ckpt["data_wait_s"]
        if start >= cfg.steps:
            if world is not None and self.main:
                world.announce_setup(ckpt)
            return self._result(ckpt.get("last_loss", float("nan")), wall, wait)
        # The dataset is checked (or made) before config.json; by rank 0 before the other ranks look at it.
        batches = TrainBatches(cfg, progress=self.progress, shard=None if world is None else world.shard)
        if self.main:
            if not (self.run_dir / CONFIG).exists():
                meta = run_meta(cfg, batches.root)
                if world is not None:
                    meta["processes"] = world.size
                atomic_write_text(self.run_dir / CONFIG, json.dumps(meta, indent=1))
            elif ckpt is not None:
                self._record_resume(start)
            if world is not None:
                world.announce_setup(ckpt)
        logger = make_logger(self.logger, self.run_dir, json.loads(config_json(cfg)), start) if self.main else None
        if self.main:
            self._truncate_metrics(start)
        if self.progress:
            print(f"RPCIN: {count_parameters(model):,} parameters; {cfg.protocol} protocol, {cfg.steps} steps of "
                  f"batch {cfg.batch_size}, T_pred {cfg.t_pred}, source {cfg.source}")
        model.train()
        step_model, step_kw = (model, {}) if world is None else (world.wrap(model), {"loss_mean": world.mean_loss})
        bar = progress_bar(total=cfg.steps, initial=start, desc=f"train {self.run_dir.name}", unit="step",
                           disable=not self.progress, dynamic_ncols=True)
        last_loss = float("nan")
        nonfinite_steps, nonfinite_params = 0, 0
        t_log, n_log, wait_log = time.perf_counter(), 0, 0.0
        done = start  # steps finished
        try:
            for step, (pixels, boxes) in batches.iterate(start):
                t0 = time.perf_counter()
                wait_step = batches.last_wait_s
                report = train_step(step_model, opt, cfg, step, pixels, boxes, schedule=schedule, **step_kw)
                if not report.stepped:
                    what = (f"non-finite loss ({report.loss})" if report.nonfinite_grad_params == [] else
                            f"non-finite gradients in {len(report.nonfinite_grad_params)} parameter tensors "
                            f"(first: {report.nonfinite_grad_params[0]})")
                    raise StudyError(f"step={step}: {what}: stopped; the last good checkpoint (step "
                                     f"{self._checkpoint_step()}) is kept in {str(self.run_dir / CHECKPOINT)!r}",
                                     exit_status=NONFINITE_STOP_STATUS)
                if report.nonfinite_grad_params:
                    nonfinite_steps += 1
                    nonfinite_params = len(report.nonfinite_grad_params)
                last_loss = report.loss
                dt = time.perf_counter() - t0
                wall += dt + wait_step
                wait += wait_step
                wait_log += wait_step
                n_log += 1
                done = step + 1
                if done % cfg.log_every == 0 or done == cfg.steps:
                    now = time.perf_counter()
                    elapsed = now - t_log
                    rec = {"step": done, "loss": last_loss, "lr": lr_at(cfg, step), "tau": tau_at(cfg, step),
                           "samples_per_s": n_log * cfg.batch_size / elapsed,
                           "data_wait_fraction": wait_log / elapsed, "wall_time_s": round(wall, 3),
                           "nonfinite_grad_steps": nonfinite_steps, "nonfinite_grad_params": nonfinite_params}
                    nonfinite_steps, nonfinite_params = 0, 0
                    if self.main:
                        self._append_metrics(rec)
                    log_record(logger, rec)
                    t_log, n_log, wait_log = now, 0, 0.0
                if self.main and (done % cfg.checkpoint_every == 0 or done == cfg.steps):
                    if logger is not None:  # on disk before the checkpoint: a kill after it must not lose them
                        logger.flush()
                    self._save(model, opt, schedule, done, wall, wait, last_loss)
                bar.set_postfix(loss=f"{last_loss:.4g}", refresh=False)
                bar.update(1)
        except (RuntimeError, OSError, EOFError):  # DataLoader's own error, or the dead worker's pipe reset
            lost = batches.lost_worker(done)
            if lost is None:
                raise
            raise lost from None
        finally:
            bar.close()
            batches.close()
            if logger is not None:
                logger.close()
        if world is not None:
            world.check_replicas(model)
        return self._result(last_loss, wall, wait)

    # ..............................................................................................
    def _record_resume(self, step: int) -> None:
        """config.json lists each resume: the code (commit) and time it went on from which step."""
        path = self.run_dir / CONFIG
        meta = read_json(path, "run config")
        entry = {"step": step, "git_commit": git_commit(), "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
        if self.world is not None:
            entry["processes"] = self.world.size
        meta.setdefault("resumes", []).append(entry)
        atomic_write_text(path, json.dumps(meta, indent=1))

    def _checkpoint_step(self) -> int:
        p = self.run_dir / CHECKPOINT
        return int(load_checkpoint(p)["step"]) if p.exists() else 0

    def _save(self, model, opt, schedule, step, wall, wait, last_loss) -> None:
        atomic_torch_save(
            {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": schedule.state_dict(),
             "step": step, "train_time_s": wall,
             "data_wait_s": wait, "last_loss": last_loss, "config": to_dict(self.cfg)},
            self.run_dir / CHECKPOINT,
        )

    def _append_metrics(self, rec: dict) -> None:
        """One line of metrics.jsonl, opened by name each time: a handle kept for the whole run would go on writing
        into the old file if anything replaced it by rename (a `git stash` or checkout of a committed run did), and
        every later line would be lost."""
        with open(self.run_dir / METRICS, "a") as log:
            log.write(json.dumps(rec) + "\n")

    def _truncate_metrics(self, step: int) -> None:
        """Drop log lines written after the checkpoint we resume from (all of them when there is none), so the
        log reads as one run."""
        p = self.run_dir / METRICS
        if p.exists():
            keep = []
            for line in p.read_text().splitlines():
                try:
                    if line and json.loads(line)["step"] <= step:
                        keep.append(line)
                except (ValueError, KeyError, TypeError):
                    break  # a line cut by a kill: it and anything after it are not part of the run
            atomic_write_text(p, "".join(ln + "\n" for ln in keep))

    def _result(self, last_loss, wall, wait) -> TrainResult:
        steps = self.cfg.steps
        return TrainResult(self.run_dir, steps, last_loss, wall, steps * self.cfg.batch_size / max(wall, 1e-9),
                           wait / max(wall, 1e-9))
