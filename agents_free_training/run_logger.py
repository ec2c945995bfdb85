"""Mirror a run's metrics log into a TorchRL logger (csv, tensorboard, wandb, mlflow), with its hyper-parameters."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

from envs.atomic_files import atomic_write_text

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


def make_logger(kind: str, run_dir: Path, hparams: dict, resume_step: int = 0) -> Logger | None:
    """A TorchRL logger writing under run_dir/logs (experiment = the run's name), hparams logged once; None for none.

    resume_step: the step the run goes on from; rows a csv logger wrote after it (by a run killed before its next
    checkpoint) are dropped first, so that its files hold each step once, as metrics.jsonl does."""
    check_logger(kind)
    if kind == "none":
        return None
    if kind == "csv":
        drop_csv_rows_after(run_dir / "logs" / run_dir.name / "scalars", resume_step)
    logger = get_logger(kind, logger_name=str(run_dir / "logs"), experiment_name=run_dir.name)
    logger.log_hparams(flatten(hparams))
    return logger


def drop_csv_rows_after(scalars_dir: Path, step: int) -> None:
    """Keep only the `step,value` rows up to `step` in each csv file of a csv logger (a row cut by a kill, and what
    follows it, goes too)."""
    for path in sorted(scalars_dir.glob("*.csv")) if scalars_dir.is_dir() else []:
        keep = []
        for line in path.read_text().splitlines():
            try:
                if int(line.split(",")[0]) > step or len(line.split(",")) != 2:
                    break
                float(line.split(",")[1])
            except ValueError:
                break
            keep.append(line)
        atomic_write_text(path, "".join(ln + "\n" for ln in keep))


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
