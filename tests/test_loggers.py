"""Every logger `--logger` takes holds each step once, with metrics.jsonl's values, after a kill and resume, and
an evaluation's numbers once however often the run is evaluated; each is read back with its own reader (csv files,
TensorBoard's EventAccumulator, MLflow's client). A logger whose package is not installed is skipped here and
refused in one line (tests/test_train_robustness.py)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

import agents_free_training.trainer as train_mod
from agents_free_training.evaluate import evaluate_run
from agents_free_training.run_config import resolve_config
from agents_free_training.run_logger import MLFLOW_ID_FILE, WANDB_ID_FILE, flatten
from agents_free_training.trainer import Trainer
from interrupts import interrupt_at_call

TRAINING_SCALARS = ("loss", "lr", "tau", "samples_per_s", "wall_time_s")
EVAL_SCALARS = ("eval/P1", "eval/P2", "eval/S1", "eval/P1_constant", "eval/P1_by_ball.contact.share")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data"))


def installed(kind: str):
    """A parameter for `kind`, skipped where its package is missing."""
    missing = kind != "csv" and importlib.util.find_spec(kind) is None
    return pytest.param(kind, marks=pytest.mark.skipif(missing, reason=f"{kind} is not installed"))


def read_csv(run: Path, tag: str) -> list[tuple[int, float]]:
    path = run / "logs" / run.name / "scalars" / f"{tag}.csv"
    return [(int(s), float(v)) for s, v in (line.split(",") for line in path.read_text().splitlines())]


def read_tensorboard(run: Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = run / "logs" / run.name / ("eval" if tag.startswith("eval/") else "")
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def read_mlflow(run: Path, tag: str) -> list[tuple[int, float]]:
    from mlflow.tracking import MlflowClient

    logs = run / "logs"
    client = MlflowClient(tracking_uri=logs.resolve().as_uri())
    experiment = client.get_experiment_by_name(run.name)
    runs = client.search_runs([experiment.experiment_id])
    assert [r.info.run_id for r in runs] == [(logs / MLFLOW_ID_FILE).read_text().strip()]  # one run, resumed
    return [(m.step, m.value) for m in client.get_metric_history(runs[0].info.run_id, tag)]


READERS = {"csv": read_csv, "tensorboard": read_tensorboard, "mlflow": read_mlflow}


def same(logged: list[tuple[int, float]], expected: list[tuple[int, float]], kind: str) -> bool:
    """Equal points; TensorBoard keeps float32."""
    rel = 1e-6 if kind == "tensorboard" else 0.0
    return [s for s, _ in logged] == [s for s, _ in expected] and all(
        math.isclose(a, b, rel_tol=rel) for (_, a), (_, b) in zip(logged, expected))


@pytest.mark.parametrize("kind", [installed(k) for k in READERS])
def test_a_killed_and_resumed_run_and_two_evaluations_leave_each_point_once(kind, tmp_path, data_root, monkeypatch):
    """Killed after 4 logged steps with no checkpoint, the run resumes from step 0: the logger must not hold steps
    1-4 twice (the killed run's, then the resumed run's), and an evaluation, then another, must leave one eval/P1
    at the checkpoint's step and the training curve whole (opening the logger for the evaluation emptied the csv
    files of the training scalars)."""
    monkeypatch.chdir(tmp_path)  # mlflow and wandb may write beside the working directory
    cfg = resolve_config({"protocol": "tiny", "data_root": data_root, "threads": 1, "steps": 6, "log_every": 1,
                          "checkpoint_every": 100})
    run = tmp_path / "r"
    real = interrupt_at_call(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, run, progress=False, logger=kind).run()
    monkeypatch.setattr(train_mod, "train_step", real)
    Trainer(cfg, run, progress=False, logger=kind).run()
    evaluate_run(run, progress=False, logger=kind)
    results = evaluate_run(run, progress=False, logger=kind)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [1, 2, 3, 4, 5, 6]
    for tag in TRAINING_SCALARS:
        logged = READERS[kind](run, tag)
        assert same(logged, [(m["step"], float(m[tag])) for m in metrics], kind), (tag, logged)
    flat = flatten(results)
    for tag in EVAL_SCALARS:
        logged = READERS[kind](run, tag)
        assert same(logged, [(6, float(flat[tag.removeprefix("eval/")]))], kind), (tag, logged)


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="wandb is not installed")
def test_wandb_logs_every_process_of_a_run_to_one_run(tmp_path, data_root, monkeypatch):
    """W&B cannot take back the points a killed process sent (run_logger.WANDB_LIMITS), but a resume and an
    evaluation go on in the run's one W&B run, not one run each."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = resolve_config({"protocol": "tiny", "data_root": data_root, "threads": 1, "steps": 4, "log_every": 1,
                          "checkpoint_every": 2})
    run = tmp_path / "r"
    real = interrupt_at_call(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, run, progress=False, logger="wandb").run()
    monkeypatch.setattr(train_mod, "train_step", real)
    Trainer(cfg, run, progress=False, logger="wandb").run()
    evaluate_run(run, progress=False, logger="wandb")
    run_id = (run / "logs" / WANDB_ID_FILE).read_text().strip()
    offline = sorted(p.name for p in (run / "logs").rglob("offline-run-*") if p.is_dir())
    assert len(offline) == 3 and all(name.endswith(f"-{run_id}") for name in offline), offline
