"""Mirror a run's metrics log into a TorchRL logger (csv, tensorboard, wandb, mlflow), with its hyper-parameters."""

from __future__ import annotations

import importlib.util
import os
import uuid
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
    """Training's TorchRL logger, writing under run_dir/logs (experiment = the run's name), hparams logged; None for
    none.

    resume_step: the step the run goes on from. What a run killed before its next checkpoint logged after that step
    is forgotten first (csv rows, mlflow metric points; tensorboard purges those events as it reads), so that after
    any kill and resume the logger holds each step once, with the values metrics.jsonl has."""
    return _open(kind, Path(run_dir), hparams, resume_step + 1, evaluation=False)


def _open(kind: str, run_dir: Path, hparams: dict, first_new: int, evaluation: bool) -> Logger | None:
    """The run's logger for training scalars or for eval/* ones, with the steps from first_new on forgotten in that
    part (the other part is left alone: a re-evaluation replaces the evaluation, not the training curve)."""
    check_logger(kind)
    if kind == "none":
        return None
    logs, name = run_dir / "logs", run_dir.name
    if kind == "csv":
        scalars = logs / name / "scalars"
        drop_csv_rows_from(scalars / "eval" if evaluation else scalars, first_new)
        logger = get_logger(kind, logger_name=str(logs), experiment_name=name)
    elif kind == "tensorboard":  # the evaluation in a folder (a TensorBoard run) of its own: a purge is by step
        logger = _tensorboard_logger(f"{name}/eval" if evaluation else name, logs, purge_step=first_new)
    elif kind == "mlflow":
        logger = _mlflow_logger(name, logs)
        drop_mlflow_points_from(logger.metrics_dir / "eval" if evaluation else logger.metrics_dir, first_new)
    else:  # wandb: one run for the run's every process, resumed by its id (see WANDB_LIMITS)
        logger = get_logger(kind, logger_name=str(logs), experiment_name=name,
                            wandb_kwargs={"id": _stored_id(logs / WANDB_ID_FILE, lambda: uuid.uuid4().hex[:16])})
    logger.log_hparams(flatten(hparams))
    return logger


WANDB_ID_FILE = "wandb_run_id"
"""Under RUN/logs: the W&B run id every process of the run (a resume, an evaluation) logs to."""
MLFLOW_ID_FILE = "mlflow_run_id"
"""Under RUN/logs: the MLflow run id every process of the run logs to."""
WANDB_LIMITS = ("offline, W&B keeps every point it was sent and a run cannot be rewound (W&B's resume_from rewind "
                "needs its server): the points a run killed before its next checkpoint logged after it stay in the "
                "offline run's records, and the resumed process logs those steps again")
"""What the wandb logger cannot do that the others do (README, Logging)."""


def _stored_id(path: Path, make) -> str:
    """The id kept in `path`, made (and kept) on the first call."""
    if path.exists() and path.read_text().strip():
        return path.read_text().strip()
    path.parent.mkdir(parents=True, exist_ok=True)
    value = make()
    atomic_write_text(path, value + "\n")
    return value


def _tensorboard_logger(name: str, logs: Path, purge_step: int) -> Logger:
    """TorchRL's TensorboardLogger whose SummaryWriter has a purge_step: TensorBoard then drops the events of
    earlier writers at that step and after (a killed run's steps past its checkpoint)."""
    from torchrl.record.loggers.tensorboard import TensorboardLogger

    class Resumed(TensorboardLogger):
        def _create_experiment(self):
            from torch.utils.tensorboard import SummaryWriter

            return SummaryWriter(log_dir=str(Path(self.log_dir) / self.exp_name), purge_step=purge_step)

    return Resumed(exp_name=name, log_dir=str(logs))


def _mlflow_logger(name: str, logs: Path) -> Logger:
    """TorchRL's MLFlowLogger on a file store under logs, logging to one MLflow run for the whole simb run (TorchRL
    starts a new one per process), with hparams as MLflow params (TorchRL's needs omegaconf)."""
    import mlflow
    from torchrl.record.loggers.mlflow import MLFlowLogger

    # MLflow 3 refuses a file store unless asked: it is what lies in the run's folder and what a resume can trim.
    os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")

    class OneRun(MLFlowLogger):
        def _create_experiment(self):
            if mlflow.active_run() is not None:  # this process's earlier logger (training, before its evaluation)
                mlflow.end_run()
            stored = logs / MLFLOW_ID_FILE
            experiment = mlflow.get_experiment_by_name(self._mlflow_kwargs["name"])
            if experiment is None or not stored.exists():
                run = super()._create_experiment()  # makes the experiment where needed, and a new run
                atomic_write_text(stored, run.info.run_id + "\n")
                return run
            self.id = experiment.experiment_id
            return mlflow.start_run(run_id=stored.read_text().strip())

        def log_hparams(self, cfg: dict) -> None:
            mlflow.log_params(cfg)

        @property
        def metrics_dir(self) -> Path:
            return logs / str(self.id) / self.experiment.info.run_id / "metrics"

    return OneRun(exp_name=name, tracking_uri=logs.resolve().as_uri())


def _keep_rows(path: Path, step_of, first_dropped: int) -> None:
    """Keep the lines of `path` before the first whose step (step_of(line), None for a cut or damaged line) is
    first_dropped or later: such a line, and what follows it, goes."""
    keep = []
    for line in path.read_text().splitlines():
        step = step_of(line)
        if step is None or step >= first_dropped:
            break
        keep.append(line)
    atomic_write_text(path, "".join(ln + "\n" for ln in keep))


def _step_of(parts: list[str], count: int, step_at: int, value_at: int) -> int | None:
    """The step of a logged point split into `count` parts, None for a cut or damaged line."""
    if len(parts) != count:
        return None
    try:
        float(parts[value_at])
        return int(parts[step_at])
    except ValueError:
        return None


def _csv_step(line: str) -> int | None:
    """`step,value` (a csv logger's row) -> step."""
    return _step_of(line.split(","), 2, 0, 1)


def _mlflow_step(line: str) -> int | None:
    """`timestamp value step` (an MLflow file store's metric line) -> step."""
    return _step_of(line.split(), 3, 2, 1)


def drop_csv_rows_from(scalars_dir: Path, first_dropped: int) -> None:
    """Keep only the `step,value` rows before step first_dropped in each csv file of a csv logger's folder (not its
    subfolders; a row cut by a kill, and what follows it, goes too)."""
    for path in sorted(scalars_dir.glob("*.csv")) if scalars_dir.is_dir() else []:
        _keep_rows(path, _csv_step, first_dropped)


def drop_mlflow_points_from(metrics_dir: Path, first_dropped: int) -> None:
    """Keep only the points before step first_dropped in each metric file of an MLflow file-store run's folder (not
    its subfolders: eval/<name> lies in eval/)."""
    for path in sorted(p for p in metrics_dir.iterdir() if p.is_file()) if metrics_dir.is_dir() else []:
        _keep_rows(path, _mlflow_step, first_dropped)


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
    eval/<name> (eval/P1_by_ball.<class>.P1 for the split) at the checkpoint's step, in the run's logger. An earlier
    evaluation's numbers at that step (or later) are replaced, the training scalars left as they are."""
    step = int(results["step"])
    logger = _open(kind, Path(run_dir), hparams, step, evaluation=True)
    if logger is None:
        return
    scalars = {f"eval/{k}": v for k, v in flatten(results).items() if k != "step"}
    log_record(logger, {**scalars, "step": step})
    logger.close()
