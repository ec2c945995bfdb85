"""Mirror a run's metrics log into a TorchRL logger (csv, tensorboard, wandb, mlflow), with its hyper-parameters."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

from .cli_choices import LOGGERS
from .errors import StudyError


EXTRA_PACKAGE = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
"""The package each heavy backend needs (the `simb[<name>]` extra installs it)."""


def check_logger(kind: str) -> None:
    """StudyError unless `kind` names a logger whose backend is installed (checked before a run touches its files)."""
    if kind not in LOGGERS:
        raise StudyError(f"logger={kind!r}: not one of {', '.join(LOGGERS)}")
    package = EXTRA_PACKAGE.get(kind)
    if package and importlib.util.find_spec(package) is None:
        raise StudyError(f"logger={kind!r}: needs the {package} package (pip install -e .[{kind}])")


def make_logger(kind: str, run_dir: Path, hparams: dict) -> Logger | None:
    """A TorchRL logger writing under run_dir/logs (experiment = the run's name), hparams logged once; None for none."""
    check_logger(kind)
    if kind == "none":
        return None
    logger = get_logger(kind, logger_name=str(run_dir / "logs"), experiment_name=run_dir.name)
    logger.log_hparams(flatten(hparams))
    return logger


def flatten(d: dict, prefix: str = "") -> dict:
    """{"model": {"norm": "batch"}} -> {"model.norm": "batch"}: loggers take flat hyper-parameters."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


def log_record(logger: Logger | None, record: dict) -> None:
    """One metrics.jsonl line as scalars at its step."""
    if logger is None:
        return
    for name, value in record.items():
        if name != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
            logger.log_scalar(name, float(value), step=record["step"])


def log_evaluation(kind: str, run_dir: Path, results: dict, hparams: dict) -> None:
    """An evaluation's numbers (P1, P2, S1, S2, the constant predictor's, P1 by ball class, ...) as scalars named
    eval/<name> (eval/P1_by_ball.<class>.P1 for the split) at the checkpoint's step, in the run's logger."""
    logger = make_logger(kind, Path(run_dir), hparams)
    if logger is None:
        return
    scalars = {f"eval/{k}": v for k, v in flatten(results).items() if k != "step"}
    log_record(logger, {**scalars, "step": int(results["step"])})
