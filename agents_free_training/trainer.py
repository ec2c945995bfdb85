"""The agents-free trainer: RPCIN learns from passive rollouts, resumably, with the reference's loss and schedule."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from .run_config import TrainConfig, config_json, from_dict, to_dict
from .model import RPCIN, count_parameters

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
METRICS = "metrics.jsonl"
RESULTS = "results.json"


class TrainingError(RuntimeError):
    """A run cannot go on (non-finite loss, mismatched resume); the message says why and what was kept."""


# --------------------------------------------------------------------------------------------------
# Box maths shared by training and evaluation
def normalise_boxes(boxes: Tensor, height: int, width: int) -> Tensor:
    """Pixel (x1, y1, x2, y2) -> the reference's normalised (cx, cy, w, h): [..., 4] -> [..., 4]."""
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack([(x1 + x2) / 2 / width, (y1 + y2) / 2 / height, (x2 - x1 + 1) / width, (y2 - y1 + 1) / height], -1)


def flip_windows(frames: Tensor, boxes: Tensor, flip_x: Tensor, flip_y: Tensor) -> tuple[Tensor, Tensor]:
    """Flip whole windows: frames [B, T, H, W, 3], boxes [B, T, N, 4] px; flip_x, flip_y [B] bool.

    A pixel column c maps to W - 1 - c, so a point x maps to W - x (and a box's x1, x2 swap roles).
    """
    H, W = frames.shape[2], frames.shape[3]
    frames = torch.where(flip_x[:, None, None, None, None], frames.flip(3), frames)
    frames = torch.where(flip_y[:, None, None, None, None], frames.flip(2), frames)
    x1, y1, x2, y2 = boxes.unbind(-1)
    fx, fy = flip_x[:, None, None], flip_y[:, None, None]
    boxes = torch.stack([torch.where(fx, W - x2, x1), torch.where(fy, H - y2, y1),
                         torch.where(fx, W - x1, x2), torch.where(fy, H - y1, y2)], -1)
    return frames, boxes


def to_model_frames(pixels: Tensor) -> Tensor:
    """uint8 [B, T, H, W, 3] -> float32 [B, T, 3, H, W] in [0, 1]."""
    return pixels.permute(0, 1, 4, 2, 3).float().div_(255.0)


def time_weights(tau: float, steps: int) -> Tensor:
    """tau^t / sum_t tau^t for t = 0..steps-1: [steps]."""
    w = torch.tensor(tau, dtype=torch.float64) ** torch.arange(steps, dtype=torch.float64)
    return (w / w.sum()).float()


def tau_at(cfg: TrainConfig, step: int) -> float:
    """tau rises linearly from tau_start to 1 over training."""
    return cfg.tau_start + (1.0 - cfg.tau_start) * min(1.0, step / max(1, cfg.steps - 1))


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up from 0 over warmup_steps, then cosine decay over the whole run."""
    if step < cfg.warmup_steps:
        return cfg.lr * step / cfg.warmup_steps
    return 0.5 * cfg.lr * (1 + math.cos(math.pi * step / cfg.steps))


def prediction_loss(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Squared error summed over (cx, cy, w, h), averaged over balls and batch, weighted over steps.

    pred, target [B, T, N, 4]; weights [T] summing to 1.
    """
    per_step = (pred - target).pow(2).sum(-1).mean((0, 2))  # [T]
    return (per_step * weights).sum()


def nonfinite_gradients(model: torch.nn.Module) -> list[str]:
    """Names of parameters with non-finite gradient entries; those entries are set to 0 in place."""
    bad = []
    for name, p in model.named_parameters():
        if p.grad is not None and not torch.isfinite(p.grad).all():
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
            bad.append(name)
    return bad


# --------------------------------------------------------------------------------------------------
# Run directory bookkeeping
def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_run_config(run_dir: Path) -> TrainConfig:
    meta = json.loads((Path(run_dir) / CONFIG).read_text())
    return from_dict(meta["config"])


def build_model(cfg: TrainConfig) -> RPCIN:
    torch.manual_seed(cfg.seed)
    return RPCIN(cfg.model)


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
    """Trains one run in `run_dir`; `run()` resumes from the directory's checkpoint when there is one."""

    def __init__(self, cfg: TrainConfig, run_dir: str | os.PathLike, progress: bool = True, force: bool = False) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.force = force

    # ..............................................................................................
    def _prepare_dir(self) -> dict | None:
        """Create the run directory or check that it belongs to this config; return the checkpoint, if any."""
        d = self.run_dir
        if d.exists() and (d / CONFIG).exists():
            old = json.loads((d / CONFIG).read_text())
            if old["config"] != json.loads(config_json(self.cfg)):
                if not self.force:
                    diff = sorted(k for k in old["config"] if old["config"][k] != to_dict(self.cfg).get(k))
                    raise TrainingError(f"{d} holds a run with another configuration (differs in {diff}); "
                                        f"pass --force to start over there")
                for p in (CHECKPOINT, METRICS, RESULTS):
                    (d / p).unlink(missing_ok=True)
        d.mkdir(parents=True, exist_ok=True)
        ckpt = torch.load(d / CHECKPOINT, weights_only=False, map_location="cpu") if (d / CHECKPOINT).exists() else None
        meta = {
            "config": json.loads(config_json(self.cfg)),
            "git_commit": git_commit(),
            "torch": torch.__version__,
            "host": platform.node(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        if ckpt is None or not (d / CONFIG).exists():
            atomic_write_text(d / CONFIG, json.dumps(meta, indent=1))
        return ckpt

    def run(self) -> TrainResult:
        from tqdm import tqdm

        from .batches import TrainBatches

        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        ckpt = self._prepare_dir()
        if cfg.device.startswith("cuda") and not torch.cuda.is_available():
            raise TrainingError(f"device={cfg.device!r}: no CUDA device here; use --device cpu")
        device = torch.device(cfg.device)
        model = build_model(cfg).to(device)
        if self.progress:
            print(f"RPCIN: {count_parameters(model):,} parameters; {cfg.protocol} protocol, {cfg.steps} steps of "
                  f"batch {cfg.batch_size}, T_pred {cfg.t_pred}, source {cfg.source}")
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        start, wall_before, samples_before, wait_before = 0, 0.0, 0, 0.0
        if ckpt is not None:
            model.load_state_dict(ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
            torch.set_rng_state(ckpt["torch_rng"])
            start = ckpt["step"]
            wall_before, wait_before = ckpt["train_time_s"], ckpt["data_wait_s"]
            samples_before = start * cfg.batch_size
            self._truncate_metrics(start)
        else:
            torch.manual_seed(cfg.seed + 1)  # the stream of `random` hourglass inputs, saved in checkpoints
        if start >= cfg.steps:
            return self._result(ckpt.get("last_loss", float("nan")), wall_before, wait_before)

        batches = TrainBatches(cfg)
        model.train()
        H, W = cfg.model.image_height, cfg.model.image_width
        log = open(self.run_dir / METRICS, "a")
        bar = tqdm(total=cfg.steps, initial=start, desc=f"train {self.run_dir.name}", unit="step",
                   disable=not self.progress, dynamic_ncols=True)
        wall, wait = wall_before, wait_before
        last_loss = float("nan")
        nonfinite_steps, nonfinite_log = 0, 0
        t_log, n_log, wait_log = time.perf_counter(), 0, 0.0
        try:
            for step, (pixels, boxes) in batches.iterate(start):
                t0 = time.perf_counter()
                wait_step = batches.last_wait_s
                for g in opt.param_groups:
                    g["lr"] = lr_at(cfg, step)
                pixels, boxes = pixels.to(device, non_blocking=True), boxes.to(device, non_blocking=True)
                frames = to_model_frames(pixels)  # [B, T, 3, H, W]
                target = normalise_boxes(boxes[:, cfg.t_ref:], H, W)  # [B, T_pred, N, 4]
                pred = model(frames[:, : cfg.t_ref], boxes[:, : cfg.t_ref], cfg.t_pred)  # [B, T_pred, N, 4]
                loss = prediction_loss(pred, target, time_weights(tau_at(cfg, step), cfg.t_pred))
                if not torch.isfinite(loss):
                    raise TrainingError(
                        f"non-finite loss ({loss.item()}) at step {step}: stopped; the last good checkpoint "
                        f"(step {self._ckpt_step()}) is kept in {self.run_dir / CHECKPOINT}"
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                bad = nonfinite_gradients(model)
                if bad:
                    if cfg.nonfinite_grads == "stop":
                        raise TrainingError(
                            f"non-finite gradients in {len(bad)} parameter tensors (first: {bad[0]}) at step {step}: "
                            f"stopped; the last good checkpoint (step {self._ckpt_step()}) is kept"
                        )
                    nonfinite_steps += 1
                    nonfinite_log = len(bad)
                opt.step()
                last_loss = loss.item()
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
                           "nonfinite_grad_steps": nonfinite_steps, "nonfinite_grad_params": nonfinite_log}
                    nonfinite_steps, nonfinite_log = 0, 0
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                    t_log, n_log, wait_log = now, 0, 0.0
                if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                    self._save(model, opt, done, wall, wait, last_loss)
                bar.set_postfix(loss=f"{last_loss:.4g}", refresh=False)
                bar.update(1)
        finally:
            bar.close()
            log.close()
            batches.close()
        return self._result(last_loss, wall, wait)

    # ..............................................................................................
    def _ckpt_step(self) -> int:
        p = self.run_dir / CHECKPOINT
        return torch.load(p, weights_only=False)["step"] if p.exists() else 0

    def _save(self, model, opt, step, wall, wait, last_loss) -> None:
        atomic_torch_save(
            {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
             "torch_rng": torch.get_rng_state(), "train_time_s": wall, "data_wait_s": wait, "last_loss": last_loss,
             "config": to_dict(self.cfg)},
            self.run_dir / CHECKPOINT,
        )

    def _truncate_metrics(self, step: int) -> None:
        """Drop log lines written after the checkpoint we resume from, so the log reads as one run."""
        p = self.run_dir / METRICS
        if p.exists():
            keep = [ln for ln in p.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            atomic_write_text(p, "".join(ln + "\n" for ln in keep))

    def _result(self, last_loss, wall, wait) -> TrainResult:
        steps = self.cfg.steps
        return TrainResult(self.run_dir, steps, last_loss, wall, steps * self.cfg.batch_size / max(wall, 1e-9),
                           wait / max(wall, 1e-9))


def load_trained_model(run_dir: str | os.PathLike) -> tuple[RPCIN, TrainConfig, int]:
    """The model of a run directory at its last checkpoint, in eval mode, with its config and step."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    ckpt = torch.load(run_dir / CHECKPOINT, weights_only=False, map_location="cpu")
    model = RPCIN(cfg.model)
    model.load_state_dict(ckpt["model"])
    if cfg.device.startswith("cuda") and torch.cuda.is_available():
        model = model.to(cfg.device)
    model.eval()
    return model, cfg, ckpt["step"]


__all__ = ["Trainer", "TrainResult", "TrainingError", "load_trained_model", "normalise_boxes", "flip_windows",
           "prediction_loss", "time_weights", "lr_at", "tau_at", "count_parameters"]
