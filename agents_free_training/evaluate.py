"""The P1/P2 (and S1/S2) evaluator of the RPCIN reference, batched and deterministic, plus the constant baseline."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import torch
from torch import Tensor

from envs.atomic_files import atomic_write_text
from envs.dir_lock import DirLock
from envs.progress import progress_bar

from .batches import EvalWindows, TrainBatches
from .contacts import ball_classes, p1_by_class
from .errors import StudyError
from .norms import recompute_batchnorm_statistics
from .run_config import TrainConfig, autocast, config_json
from .run_logger import check_logger, log_evaluation
from .run_dir import METRICS, RESULTS, dataset_provenance, load_trained_model_and_checkpoint, read_json
from .seeds import random_input_seed
from .windows import split_window

P1_STEPS = 20
"""P1 averages steps 1..20, P2 steps 21..40 (rpcin-reference.md)."""

FAILS_FRACTION = 0.9
"""A cell fails to encode position when its P1 is above this fraction of the constant predictor's P1."""

OVERFLOW_FACTOR = 1000.0
"""P1 above this multiple of the constant predictor's means predicted centres many image widths away: a numerical
blow-up (such as eval-mode normalisation of a constant map), not a prediction."""

VERDICTS = {
    "learns": "P1 at or below 90 % of the constant predictor's: the model encodes position",
    "fails": "P1 above 90 % of the constant predictor's: predictions no better than the mean centre",
    "eval overflow": "non-finite predictions in eval mode, or P1 over 1000 times the constant predictor's "
                     "(normalisation amplifying a constant map's gap to its running mean); the training loss stayed "
                     "finite (a non-finite loss stops a run), though gradients may not have: the report counts "
                     "the steps whose non-finite gradients were zeroed",
}
"""What each verdict of a cell means (the evaluator gives one, the report prints it)."""


def recalibrate_batchnorm(model: torch.nn.Module, cfg: TrainConfig, num_batches: int) -> int:
    """Precise BatchNorm statistics from `num_batches` training batches (steps 0.. of the run's data order, flips
    included); returns how many BatchNorm layers were recomputed (0 when num_batches is 0 or with GroupNorm)."""
    if num_batches == 0:
        return 0
    device = next(model.parameters()).device

    def windows():
        model.reseed_random_input(random_input_seed(cfg.seed, "eval"))
        batches = TrainBatches(dataclasses.replace(cfg, steps=num_batches, data_workers=0), progress=False)
        try:
            for _, (pixels, boxes) in batches.iterate(0):
                yield split_window(pixels.to(device), boxes.to(device), cfg.t_ref)
        finally:
            batches.close()

    def encode(window) -> None:
        with autocast(cfg):
            model.encode(window.frames, window.ref_boxes)  # the backbone is where every BatchNorm is

    return recompute_batchnorm_statistics(model, windows(), encode)


def box_errors(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Per window, step and ball: centre error (cx, cy) and size error (w, h), squared and summed.

    pred, target [B, T, N, 4] normalised (cx, cy, w, h) -> two [B, T, N] tensors.
    """
    d2 = (pred - target).pow(2)
    return d2[..., :2].sum(-1), d2[..., 2:].sum(-1)


def summarise(centre_err: Tensor, size_err: Tensor) -> dict[str, float]:
    """1000 x mean over windows, balls and steps 1..20 (P1, S1) and 21..40 (P2, S2): inputs [W, T, N]."""
    k = P1_STEPS
    return {
        "P1": 1000 * centre_err[:, :k].mean().item(),
        "P2": 1000 * centre_err[:, k : 2 * k].mean().item(),
        "S1": 1000 * size_err[:, :k].mean().item(),
        "S2": 1000 * size_err[:, k : 2 * k].mean().item(),
    }


@torch.no_grad()
def evaluate_model(model, cfg: TrainConfig, progress: bool = True) -> dict:
    """Every test window with eval_t_pred steps: P1, P2, S1, S2, and the same for predicting the mean centre."""
    torch.set_num_threads(cfg.threads)
    recalibrated = recalibrate_batchnorm(model, cfg, cfg.precise_bn_batches)
    model.eval()
    windows = EvalWindows(cfg, progress=progress)
    T = cfg.eval_t_pred
    centre, size, targets = [], [], []
    t0 = time.perf_counter()
    # `random` hourglass inputs: the same draws at every evaluation of the run (seeds.py: random_input_eval).
    model.reseed_random_input(random_input_seed(cfg.seed, "eval"))
    bar = progress_bar(total=len(windows), desc="eval", unit="window", disable=not progress)
    device = next(model.parameters()).device
    for pixels, boxes in windows.batches(cfg.eval_batch_size):
        window = split_window(pixels.to(device), boxes.to(device), cfg.t_ref)
        with autocast(cfg):  # the run's precision; errors are measured in float32
            pred = model(window.frames, window.ref_boxes, T).float()  # [B, T, N, 4]
        c, s = box_errors(pred, window.targets)
        centre.append(c.cpu())
        size.append(s.cpu())
        targets.append(window.targets.cpu())
        bar.update(len(pixels))
    bar.close()
    centre_err, size_err = torch.cat(centre), torch.cat(size)  # [W, T, N]
    target = torch.cat(targets)  # [W, T, N, 4]
    results = summarise(centre_err, size_err)
    # The constant predictor: every ball, every step at the test set's mean box.
    mean_box = target.mean((0, 1, 2))  # [4]
    cc, cs = box_errors(mean_box.expand_as(target), target)
    const = summarise(cc, cs)
    results.update({f"{k}_constant": v for k, v in const.items()})
    # Where context can matter: P1 of the balls that touch a wall or the bar in steps 1..20, apart from the rest.
    velocity = windows.velocities()  # [W, L, N, 2]
    if velocity is not None:
        results["P1_by_ball"] = p1_by_class(centre_err, cc, ball_classes(velocity, cfg.t_ref, P1_STEPS), P1_STEPS)
    # Non-finite predictions (e.g. BatchNorm's eval mode on an exactly constant hourglass map, which amplifies the
    # gap between the map and the running mean by gamma / sqrt(eps) per layer) count as a failure, not as NaN < x.
    finite = torch.isfinite(centre_err).all(-1).all(-1)  # [W]
    results["nonfinite_windows"] = int((~finite).sum())
    results["eval_overflow"] = bool(results["nonfinite_windows"] > 0
                                    or results["P1"] > OVERFLOW_FACTOR * results["P1_constant"])
    results["fails_to_encode_position"] = bool(
        results["eval_overflow"] or not results["P1"] <= FAILS_FRACTION * results["P1_constant"]
    )
    results["verdict"] = ("eval overflow" if results["eval_overflow"] else
                          "fails" if results["fails_to_encode_position"] else "learns")
    results["precision"] = cfg.precision
    results["precise_bn_batches"] = cfg.precise_bn_batches
    results["precise_bn_layers"] = recalibrated
    results["windows"] = int(centre_err.shape[0])
    results["eval_t_pred"] = T
    results["eval_time_s"] = round(time.perf_counter() - t0, 3)
    results["test_dataset"] = dataset_provenance(windows.root)
    return results


def evaluate_run(run_dir: str | os.PathLike, progress: bool = True, overrides: dict | None = None,
                 logger: str = "none") -> dict:
    """Evaluate a run's last checkpoint and write results.json beside it; with a logger (csv, tensorboard, wandb,
    mlflow) also log the numbers there, as eval/<name> at the checkpoint's step (run_logger.log_evaluation)."""
    check_logger(logger)
    run_dir = Path(run_dir)
    if not run_dir.is_dir():  # the lock needs the folder; what is wrong with it is the loader's to say
        return _evaluate_run(run_dir, progress, overrides, logger)
    # Under the run's lock: a run being trained (its checkpoint about to move on) or evaluated by another process
    # is refused in one line, not evaluated half-way or written over.
    with DirLock(run_dir, "evaluating the run"):
        return _evaluate_run(run_dir, progress, overrides, logger)


def _evaluate_run(run_dir: Path, progress: bool, overrides: dict | None, logger: str) -> dict:
    model, cfg, ckpt = load_trained_model_and_checkpoint(run_dir)
    step = int(ckpt["step"])
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)  # validated like every TrainConfig
    nonfinite = nonfinite_grad_steps(run_dir)  # a damaged log is refused before the evaluation, not after it
    # The run's directory name, not its path: results stay true when the directory moves.
    results = {"run": run_dir.name, "step": step, "protocol": cfg.protocol, "seed": cfg.seed,
               **evaluate_model(model, cfg, progress=progress),
               "nonfinite_grad_steps": nonfinite,
               # Training's own clock (summed over resumes, as the checkpoint keeps it); eval_time_s is evaluation's.
               "train_wall_time_s": round(float(ckpt.get("train_time_s", float("nan"))), 3)}
    old = read_json(run_dir / RESULTS, "results file") if (run_dir / RESULTS).exists() else {}
    old.update({"eval": results})
    atomic_write_text(run_dir / RESULTS, json.dumps(old, indent=1))
    log_evaluation(logger, run_dir, results, json.loads(config_json(cfg)))
    return results


def nonfinite_grad_steps(run_dir: Path) -> int:
    """Training steps of a run whose non-finite gradient entries were zeroed (from its metrics log)."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return 0
    total = 0
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise StudyError(f"{str(path)!r}: not a readable metrics log ({type(e).__name__}: {e})") from None
    for n, line in enumerate(lines, 1):
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        count = rec.get("nonfinite_grad_steps", 0) if isinstance(rec, dict) else None
        if not isinstance(count, int) or isinstance(count, bool):
            raise StudyError(f"{str(path)!r}: line {n} is not a metrics record (a JSON object with an integer "
                             f"nonfinite_grad_steps, where given): restore the log, or remove that line (a kill "
                             f"mid-write cuts the last one)")
        total += count
    return total


def one_line(results: dict) -> str:
    flag = {"learns": "  learns position", "fails": "  FAILS to encode position",
            "eval overflow": (f"  EVAL OVERFLOW: non-finite predictions in {results['nonfinite_windows']} of "
                              f"{results['windows']} windows or P1 over {OVERFLOW_FACTOR:g}x the constant "
                              f"predictor's (eval-mode normalisation; counts as failing)")}[results["verdict"]]
    if results.get("nonfinite_grad_steps"):
        flag += f"; {results['nonfinite_grad_steps']} training steps had non-finite gradients (zeroed)"
    return (f"P1 {results['P1']:.2f}  P2 {results['P2']:.2f}  S1 {results['S1']:.3f}  S2 {results['S2']:.3f}  "
            f"(constant predictor P1 {results['P1_constant']:.2f}, P2 {results['P2_constant']:.2f}; "
            f"{results['windows']} windows){flag}")
