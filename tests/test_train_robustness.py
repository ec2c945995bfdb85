"""The study layer under hostile use: data workers, kills, shared run directories, damaged files, bad flags."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import agents_free_training.trainer as train_mod
from agents_free_training.cli import build_parser, main
from test_train import ConstantPredictions
from agents_free_training.errors import StudyError
from agents_free_training.run_config import resolve_config
from agents_free_training.trainer import Trainer
from envs.dir_lock import DirLock
from envs.datasets.write import generate_dataset
from kernels.scene_config import PRESETS
from kernels.simb_errors import SimbError
from interrupts import interrupt_at_call


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data"))


def tiny(data_root, **kw):
    return resolve_config({"protocol": "tiny", "data_root": data_root, "threads": 1, **kw})


def final_parameters(run_dir) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["model"]


def metric_steps(run_dir) -> list[int]:
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def kill_at_call(monkeypatch, n: int):
    """Make the trainer's n-th train_step call raise KeyboardInterrupt (a kill mid-run); returns the real one."""
    return interrupt_at_call(monkeypatch, n, "train_step")


def run_cli(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


# --------------------------------------------------------------------------------------------------
def test_any_number_of_data_workers_trains_the_same_parameters(tmp_path, data_root):
    """Any number of data workers gives the same steps and parameters: were each worker to make every step, N
    workers would feed N copies of each batch (N Adam updates a step)."""
    runs = {}
    for workers in (0, 1, 2, 3):
        cfg = tiny(data_root, steps=7, log_every=1, checkpoint_every=7, data_workers=workers)
        Trainer(cfg, tmp_path / f"w{workers}", progress=False).run()
        assert metric_steps(tmp_path / f"w{workers}") == list(range(1, 8)), workers
        runs[workers] = final_parameters(tmp_path / f"w{workers}")
    for workers in (1, 2, 3):
        for k, v in runs[0].items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, runs[workers][k]), (workers, k)


def test_a_kill_before_the_first_checkpoint_leaves_no_duplicate_log_lines(tmp_path, data_root, monkeypatch):
    cfg = tiny(data_root, steps=8, log_every=1, checkpoint_every=100)
    real = kill_at_call(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "run", progress=False).run()
    assert metric_steps(tmp_path / "run") == [1, 2, 3, 4] and not (tmp_path / "run" / "checkpoint.pt").exists()
    monkeypatch.setattr(train_mod, "train_step", real)
    Trainer(cfg, tmp_path / "run", progress=False).run()
    assert metric_steps(tmp_path / "run") == list(range(1, 9))


def test_a_second_trainer_on_a_run_directory_is_refused(tmp_path, data_root):
    cfg = tiny(data_root, steps=2)
    (tmp_path / "run").mkdir()
    with DirLock(tmp_path / "run", "training"):
        with pytest.raises(SimbError, match=r"in use by another simb process \(pid \d+ on .*, training since"):
            Trainer(cfg, tmp_path / "run", progress=False).run()
    assert not (tmp_path / "run" / "config.json").exists()
    Trainer(cfg, tmp_path / "run", progress=False).run()  # free again once the holder is gone


def test_a_refused_run_leaves_no_files(tmp_path, data_root, capsys):
    code, _, err = run_cli(capsys, "train", "--protocol", "tiny", "--device", "cuda", "--run-dir", tmp_path / "r",
                           "--data-root", data_root, "--quiet")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert code == 2 and err == "simb train: error: --device 'cuda': no CUDA device on this machine; use cpu\n"
    assert not (tmp_path / "r").exists()


def test_another_config_in_a_run_directory_exits_2_and_names_the_difference(tmp_path, data_root, capsys):
    args = ["train", "--protocol", "tiny", "--data-root", data_root, "--run-dir", tmp_path / "r", "--quiet", "--no-eval",
            "--threads", "1"]
    assert run_cli(capsys, *args, "--steps", "2")[0] == 0
    code, _, err = run_cli(capsys, *args, "--steps", "3")
    assert code == 2 and "holds a run with another configuration (steps: 2 -> 3)" in err and err.count("\n") == 1


def test_damaged_run_files_give_one_line_errors(tmp_path, data_root, capsys):
    run = tmp_path / "r"
    args = ["train", "--protocol", "tiny", "--data-root", data_root, "--run-dir", run, "--quiet", "--no-eval",
            "--threads", "1", "--steps", "2"]
    assert run_cli(capsys, *args)[0] == 0
    good = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(good[: len(good) // 2])  # truncated, as a full disk would leave it
    for cmd in (args, ["eval", run, "--quiet"]):
        code, _, err = run_cli(capsys, *cmd)
        assert code == 2 and "damaged checkpoint" in err and err.count("\n") == 1, err
    (run / "checkpoint.pt").write_bytes(good)
    code, out, _ = run_cli(capsys, "eval", run, "--quiet")  # whole again: P1 and its split by ball class
    assert code == 0 and "\n  P1 by ball (steps 1-20; ratio to the constant predictor" in out and "; rest " in out, out
    code, _, err = run_cli(capsys, "eval", run, "--eval-window-stride", "0", "--quiet")
    assert code == 2 and err == "simb eval: error: --eval-window-stride 0: must be an integer >= 1\n"
    meta = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({"config": {k: v for k, v in meta["config"].items() if k != "model"}}))
    code, _, err = run_cli(capsys, "eval", run, "--quiet")
    assert code == 2 and "needs a dict of TrainConfig fields with a 'model' dict" in err and err.count("\n") == 1
    (run / "config.json").write_text("garbage")
    code, _, err = run_cli(capsys, *args)
    assert code == 2 and "not a readable run config" in err and "start over there with --force" in err
    assert run_cli(capsys, *args, "--force")[0] == 0  # force gets past a config it cannot read


def test_a_run_directory_that_is_a_file_is_refused(tmp_path, data_root, capsys):
    (tmp_path / "f").write_text("mine")
    code, _, err = run_cli(capsys, "train", "--protocol", "tiny", "--run-dir", tmp_path / "f", "--data-root", data_root)
    assert code == 2 and err == f"simb train: error: --run-dir {str(tmp_path / 'f')!r}: exists and is not a directory\n"
    assert (tmp_path / "f").read_text() == "mine"


# --------------------------------------------------------------------------------------------------
# The bad-input matrix: every flag of every study-layer command, out of range, of the wrong type, and missing.
COMMANDS = {
    "train": ["--protocol", "tiny", "--steps", "1", "--quiet", "--no-eval"],
    "study": ["--experiment", "E1", "--protocol", "tiny", "--steps", "1", "--quiet", "--cells", "simb-visual-zeros-p1-bias"],
    "probe": ["--num-boxes", "32", "--inputs", "zeros", "--padding-modes", "zeros", "--biases", "with"],
    "eval": [],
    "demo": ["--quiet", "--steps", "1"],
    "bench": ["generate", "--quick"],
}
OUT_OF_RANGE = {int: "-5", float: "-5.0", str: "bogus"}
OUT_OF_RANGE_FOR = {"norm_shift_init": "nan"}
"""Flags for which the kind's out-of-range value is allowed (any finite shift is): the value they refuse instead."""
SKIP = {"help", "quiet", "force", "no_eval", "report_only", "eval", "quick", "out", "run_dir", "runs", "run",
        "data_root", "train_data", "test_data"}
"""Flags without a value to get wrong (switches) or paths (their failures are the file tests above)."""


def flag_cases():
    _, commands = build_parser()
    for name, parser in commands.items():
        if name not in COMMANDS:
            continue  # generate, verify, show: their matrix is in test_generate_safety.py
        for action in parser._actions:  # argparse has no public accessor for a parser's actions
            longs = [s for s in action.option_strings if s.startswith("--")]
            if not longs or action.dest.split("__")[-1] in SKIP or action.nargs == 0:
                continue
            flag = longs[0]
            kind = action.type if action.type in (int, float) else str
            bad = OUT_OF_RANGE_FOR.get(action.dest.split("__")[-1], OUT_OF_RANGE[kind])
            yield pytest.param(name, flag, bad, id=f"{name}{flag}=range")
            if kind is not str:
                yield pytest.param(name, flag, "x1", id=f"{name}{flag}=type")
            yield pytest.param(name, flag, None, id=f"{name}{flag}=missing")


@pytest.mark.parametrize("command,flag,value", list(flag_cases()))
def test_bad_flag_values_get_one_line_and_exit_2(command, flag, value, tmp_path, data_root, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [command, *(["RUN"] if command == "eval" else []), *COMMANDS[command]]
    if command in ("train", "study", "demo") and flag != "--data-root":
        argv += ["--data-root", data_root] if command != "demo" else []
    argv += [flag] if value is None else [flag, value]
    code, out, err = run_cli(capsys, *argv)
    assert code == 2, (argv, out, err)
    assert err.count("\n") == 1 and err.startswith(f"simb {command}: error: "), err


def test_a_dataset_that_does_not_fit_the_run_is_refused(tmp_path, data_root, capsys):
    """A SimB-Border (or 96x96) test set under a SimB run is refused, not evaluated as if it fitted."""
    other = generate_dataset(tmp_path / "border", PRESETS["simb-border"], "simb-border", "test", 2, 40, 0,
                             progress=False)
    run = tmp_path / "r"
    args = ["train", "--protocol", "tiny", "--data-root", data_root, "--run-dir", run, "--quiet", "--no-eval",
            "--threads", "1", "--steps", "2"]
    assert run_cli(capsys, *args)[0] == 0
    meta = json.loads((run / "config.json").read_text())
    assert len(meta["generator_fingerprint"]) == 64 and meta["train_dataset"]["generator_fingerprint"]
    code, _, err = run_cli(capsys, "eval", run, "--test-data", other, "--quiet")
    assert code == 2 and "does not fit the run (preset: dataset has 'simb-border', expected 'simb'; height: dataset has 96, expected 64" in err, err
    assert err.count("\n") == 1


# --------------------------------------------------------------------------------------------------
# Issue 9: precise BatchNorm statistics, verdicts that name the mechanism, exact numerics through the probe
def test_precise_batchnorm_statistics_are_the_average_of_the_batches(tmp_path, data_root):
    from agents_free_training.evaluate import recalibrate_batchnorm
    from agents_free_training.run_dir import load_trained_model

    cfg = tiny(data_root, steps=2)
    Trainer(cfg, tmp_path / "r", progress=False).run()
    model, cfg, _ = load_trained_model(tmp_path / "r")
    layer = model.backbone.stem_norm
    before = layer.running_mean.double().clone()
    seen = []
    hook = layer.register_forward_hook(lambda m, inputs, out: seen.append(inputs[0].double().mean((0, 2, 3))))
    assert recalibrate_batchnorm(model, cfg, 3) > 0
    hook.remove()
    assert len(seen) == 3 and not model.training
    expected = torch.stack(seen).mean(0)  # the cumulative average of the three batch means
    # PyTorch's float32 batch means over 131k values per channel are ~1e-3 relative from float64 ones here.
    assert torch.allclose(layer.running_mean.double(), expected, rtol=3e-3, atol=3e-4)
    assert not torch.allclose(layer.running_mean.double(), before, rtol=3e-3, atol=3e-4)
    assert layer.momentum == torch.nn.BatchNorm2d(1).momentum  # the training momentum is put back


def test_eval_records_verdict_precise_bn_and_nonfinite_gradient_steps(tmp_path, data_root):
    from agents_free_training.evaluate import evaluate_run

    cfg = tiny(data_root, steps=3, log_every=1, model={"hourglass_input": "ones", "padding_mode": "replicate",
                                                       "norm_numerics": "exact"})
    Trainer(cfg, tmp_path / "r", progress=False).run()
    r = evaluate_run(tmp_path / "r", progress=False, overrides={"precise_bn_batches": 2})
    assert r["precise_bn_batches"] == 2 and r["precise_bn_layers"] > 0
    assert r["verdict"] in ("learns", "fails", "eval overflow") and isinstance(r["nonfinite_grad_steps"], int)
    # Exact numerics and precise statistics: the constant map's running mean is the map itself, so eval is finite.
    assert r["verdict"] != "eval overflow", r


@pytest.mark.parametrize("mode", ["zeros", "reflect", "replicate", "circular"])
def test_a_constant_input_under_exact_numerics_carries_no_position(mode, capsys):
    from agents_free_training.model_config import ModelConfig
    from agents_free_training.probe import probe_position

    # Calibrated statistics: a fresh model's running statistics (0 and 1) are not the map's, and eval mode with them
    # passes a constant map on un-normalised, where zero padding anywhere marks the border in exact arithmetic too.
    rows = {}
    for numerics in ("exact", "native"):
        config = ModelConfig(hourglass_input="ones", padding_mode=mode, norm_numerics=numerics)
        rows[numerics] = probe_position(config, num_boxes=512, seed=0, norm_statistics="calibrated")
    with capsys.disabled():  # the native value is whatever this CPU's rounding gives: reported, not asserted
        print(f"\nprobe R2 on features, ones input, {mode} padding, calibrated statistics: exact "
              f"{rows['exact']['r2']:.4f}, native {rows['native']['r2']:.4f}")
    assert abs(rows["exact"]["r2"]) < 0.02 and rows["exact"]["spatial_std"] == 0.0


# --------------------------------------------------------------------------------------------------
# Issue 14: re-runnable configs and provenance
def test_a_run_can_be_rerun_from_its_config_and_records_its_provenance(tmp_path, data_root, capsys):
    run = tmp_path / "r"
    args = ["--data-root", data_root, "--quiet", "--no-eval", "--threads", "1"]
    assert run_cli(capsys, "train", "--protocol", "tiny", "--steps", "2", "--run-dir", run, *args)[0] == 0
    meta = json.loads((run / "config.json").read_text())
    assert meta["argv"] and set(meta["packages"]) == {"torch", "torchvision", "warp-lang", "torchrl", "tensordict",
                                                      "numpy"}
    assert meta["machine"]["cores"] >= 1 and meta["machine"]["cpu"] and meta["resumes"] == []
    code, out, _ = run_cli(capsys, "train", "--config", run / "config.json", "--print-config")
    assert code == 0 and json.loads(out) == meta["config"]  # the same run, resolved again
    code, out, _ = run_cli(capsys, "train", "--config", run / "config.json", "--steps", "5", "--print-config")
    assert code == 0 and json.loads(out) == {**meta["config"], "steps": 5}  # flags still override
    assert not (tmp_path / "runs").exists()  # --print-config runs nothing
    (tmp_path / "bad.json").write_text('{"steps": 3}')
    code, _, err = run_cli(capsys, "train", "--config", tmp_path / "bad.json", "--print-config")
    assert code == 2 and "needs a dict of TrainConfig fields with a 'model' dict" in err


def test_a_csv_logger_mirrors_the_metrics_log_and_resumes_are_recorded(tmp_path, data_root, monkeypatch):
    cfg = tiny(data_root, steps=6, log_every=2, checkpoint_every=2)
    real = kill_at_call(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "r", progress=False, logger="csv").run()
    monkeypatch.setattr(train_mod, "train_step", real)
    Trainer(cfg, tmp_path / "r", progress=False, logger="csv").run()
    meta = json.loads((tmp_path / "r" / "config.json").read_text())
    assert [r["step"] for r in meta["resumes"]] == [4] and meta["resumes"][0]["git_commit"]
    loss_csv = tmp_path / "r" / "logs" / "r" / "scalars" / "loss.csv"
    logged = [int(line.split(",")[0]) for line in loss_csv.read_text().splitlines() if line]
    assert logged == [2, 4, 6] == metric_steps(tmp_path / "r")
    with pytest.raises(StudyError, match="logger='nope': not one of none, csv, tensorboard, wandb, mlflow"):
        Trainer(cfg, tmp_path / "r2", progress=False, logger="nope").run()
    assert not (tmp_path / "r2").exists()  # refused before anything was written


def test_a_csv_logger_gets_the_evaluation_too(tmp_path, data_root, capsys):
    from agents_free_training.run_logger import flatten

    run = tmp_path / "r"
    code, _, err = run_cli(capsys, "train", "--protocol", "tiny", "--steps", "2", "--data-root", data_root,
                           "--threads", "1", "--run-dir", run, "--logger", "csv", "--quiet")
    assert code == 0, err
    results = flatten(json.loads((run / "results.json").read_text())["eval"])
    scalars = run / "logs" / "r" / "scalars" / "eval"
    for name in ("P1", "P2", "S1", "S2", "P1_constant", "P1_by_ball.contact.share"):
        lines = (scalars / f"{name}.csv").read_text().splitlines()
        assert lines == [f"2,{float(results[name])}"], (name, lines)


def test_a_csv_logger_holds_each_step_once_after_a_kill_before_any_checkpoint(tmp_path, data_root, monkeypatch):
    """A run killed before its first checkpoint resumes from step 0, and its csv files hold each step once: the
    killed run's rows (and a row the kill cut) are not kept beside the resumed run's."""
    cfg = tiny(data_root, steps=6, log_every=1, checkpoint_every=100)
    real = kill_at_call(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "r", progress=False, logger="csv").run()
    scalars = tmp_path / "r" / "logs" / "r" / "scalars"
    with open(scalars / "loss.csv", "a") as f:
        f.write("5,0.12")  # a row cut by the kill
    monkeypatch.setattr(train_mod, "train_step", real)
    Trainer(cfg, tmp_path / "r", progress=False, logger="csv").run()
    metrics = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    for name in ("loss", "lr", "wall_time_s"):
        rows = [line.split(",") for line in (scalars / f"{name}.csv").read_text().splitlines()]
        assert [(int(s), float(v)) for s, v in rows] == [(m["step"], float(m[name])) for m in metrics], name
    assert [m["step"] for m in metrics] == [1, 2, 3, 4, 5, 6]


def test_absurdly_large_finite_predictions_are_an_eval_overflow(data_root):
    """Predictions that are finite but absurdly large (P1 ~1e33) are a blow-up, not a prediction: the verdict is
    'eval overflow', not an ordinary 'fails'."""
    from agents_free_training.evaluate import evaluate_model

    r = evaluate_model(ConstantPredictions(1e16), tiny(data_root), progress=False)
    assert r["nonfinite_windows"] == 0 and r["verdict"] == "eval overflow" and r["fails_to_encode_position"]


@pytest.mark.parametrize("module_name", ["envs.datasets.write", "agents_free_training.model", "agents_free_training.trainer"])
def test_the_public_docstring_examples_run(module_name):
    """generate_dataset, RPCIN and Trainer carry runnable examples; they must keep running."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module_name), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_a_run_started_before_a_field_existed_resumes(tmp_path, data_root):
    """Adding precise_bn_batches made every older run directory 'hold another configuration' and refuse to resume."""
    cfg = tiny(data_root, steps=4, checkpoint_every=2)
    real = train_mod.train_step
    Trainer(dataclasses.replace(cfg, steps=4), tmp_path / "r", progress=False).run()
    meta = json.loads((tmp_path / "r" / "config.json").read_text())
    for key in ("precise_bn_batches", "precision"):
        meta["config"].pop(key)  # as a run written before these fields existed
    meta["config"]["model"].pop("norm_numerics")
    (tmp_path / "r" / "config.json").write_text(json.dumps(meta))
    (tmp_path / "r" / "results.json").unlink(missing_ok=True)
    assert train_mod.train_step is real
    Trainer(cfg, tmp_path / "r", progress=False).run()  # accepted: the missing fields read at their defaults
    with pytest.raises(StudyError, match=r"another configuration \(steps: 4 -> 5\)"):
        Trainer(dataclasses.replace(cfg, steps=5), tmp_path / "r", progress=False).run()


def test_metrics_lines_after_the_log_file_is_replaced_land_in_the_new_file(tmp_path, data_root, monkeypatch):
    """A `git stash`/checkout of a committed run replaces metrics.jsonl by rename while it trains; the lines
    written after that must go to the file now under that name, not to the replaced one (they were lost)."""
    cfg = tiny(data_root, steps=4, log_every=1, checkpoint_every=100)
    run = tmp_path / "r"
    real, calls = train_mod.train_step, {"n": 0}

    def replaces_the_log(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:  # after steps 1 and 2 are logged: swap the file for a copy, as git does
            log = run / "metrics.jsonl"
            (run / "copy").write_text(log.read_text())
            (run / "copy").replace(log)
        return real(*a, **kw)

    monkeypatch.setattr(train_mod, "train_step", replaces_the_log)
    Trainer(cfg, run, progress=False).run()
    assert metric_steps(run) == [1, 2, 3, 4]


def test_checkouts_of_other_generator_code_keep_their_own_cached_datasets(tmp_path, monkeypatch):
    """Two checkouts whose kernel code differs (a pinned one beside the working tree) share a data root. Each gets a
    cached dataset of its own: the defect was one directory per (preset, split, videos, frames, seed), which each
    checkout found stale and remade (force) under the other's running trainings, and back again."""
    import agents_free_training.batches as batches
    import envs.datasets.format as dataset_format
    import envs.datasets.write as dataset_write
    from envs.datasets.format import read_meta

    from test_generate_safety import snapshot  # every file's bytes and mtime, chunk records included

    cfg = tiny(str(tmp_path / "data"))
    ours = batches.ensure_dataset(cfg, "test", progress=False)
    before = snapshot(ours)
    other = "e" * 64  # the other checkout's kernels
    for module in (batches, dataset_format, dataset_write):
        monkeypatch.setattr(module, "generator_fingerprint", lambda: other, raising=False)
    theirs = batches.ensure_dataset(cfg, "test", progress=False)
    assert theirs != ours and theirs.parent == ours.parent, (theirs, ours)
    assert read_meta(theirs)["generator_fingerprint"] == other
    assert snapshot(ours) == before  # not remade, not touched
    monkeypatch.undo()
    assert batches.ensure_dataset(cfg, "test", progress=False) == ours and snapshot(ours) == before


def test_a_committed_run_without_its_checkpoint_says_how_to_get_one(tmp_path, capsys):
    """The runs under results/ keep no checkpoint: predict and eval said only 'no checkpoint there' (or 'not a
    training run directory') of a finished run, with no way on; the hint's command must take the run's config."""
    import shutil
    from pathlib import Path
    committed = Path(__file__).resolve().parents[1] / "results" / "curve" / "default" / "runs"
    run = tmp_path / "run"
    shutil.copytree(next(d for d in sorted(committed.iterdir()) if (d / "results.json").exists()), run)
    assert not (run / "checkpoint.pt").exists()
    hint = f"train it again with `simb train --config {run / 'config.json'} --run-dir DIR` and give DIR"
    for argv in (["predict", str(run), "--data", str(tmp_path), "--out", str(tmp_path / "p.npz")], ["eval", str(run)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert hint in err and "a finished run kept without its checkpoint.pt" in err and len(err.splitlines()) == 1, err
    assert main(["train", "--config", str(run / "config.json"), "--run-dir", str(tmp_path / "again"),
                 "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["seed"] == json.loads((run / "config.json").read_text())["config"]["seed"]
    (run / "results.json").unlink()  # not finished and no checkpoint: not a run to predict from
    assert main(["eval", str(run)]) == 2
    assert "no checkpoint.pt there (not a training run directory)" in capsys.readouterr().err
