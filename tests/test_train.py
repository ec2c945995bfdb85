"""Trainer, evaluator and run bookkeeping: metric by hand, flips, schedules, learning, resume equivalence, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import pytest
import torch

import agents_free_training.trainer as train_mod
from agents_free_training.batches import EvalWindows
from agents_free_training.errors import StudyError
from agents_free_training.evaluate import box_errors, evaluate_run, summarise
from agents_free_training.objective import lr_at, prediction_loss, tau_at, time_weights
from agents_free_training.run_config import from_dict, resolve_config, to_dict
from agents_free_training.run_dir import build_model, load_trained_model
from agents_free_training.trainer import Trainer
from agents_free_training.windows import flip_windows, normalise_boxes, to_model_frames
from cli_kill import kill_simb_at_rename
from interrupts import interrupt_at_call
from kernels import preset
from kernels.videos import render_videos


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data"))


def same_value(a, b) -> bool:
    """Exact equality of state-dict entries: tensors, or the plain dicts of tensors a module's extra state is."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    return a == b


class ConstantPredictions(torch.nn.Module):
    """A stand-in model for the evaluator: every box predicted at `value`, optionally NaN in the first window."""

    def __init__(self, value: float, nan_first_window: bool = False):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.value, self.nan_first_window = value, nan_first_window

    def reseed_random_input(self, seed):
        pass

    def forward(self, frames, boxes, steps):
        out = torch.full((frames.shape[0], steps, boxes.shape[2], 4), self.value)
        if self.nan_first_window:
            out[0] = float("nan")  # one window diverges
        return out


def tiny(data_root, **kw):
    return resolve_config({"protocol": "tiny", "data_root": data_root, "threads": 1, **kw})


# --------------------------------------------------------------------------------------------------
def test_normalised_boxes_by_hand():
    boxes = torch.tensor([[10.0, 20.0, 14.0, 24.0]])
    cx, cy, w, h = normalise_boxes(boxes, 64, 128)[0].tolist()
    assert cx == pytest.approx(12 / 128) and cy == pytest.approx(22 / 64)
    assert w == pytest.approx(5 / 128) and h == pytest.approx(5 / 64)


def test_metric_against_a_hand_computed_example():
    # One window, one ball, 40 steps: centre off by (0.01, 0.02) for steps 1..20 and by (0.03, 0) for 21..40.
    target = torch.zeros(1, 40, 1, 4)
    pred = torch.zeros(1, 40, 1, 4)
    pred[0, :20, 0, 0], pred[0, :20, 0, 1] = 0.01, 0.02
    pred[0, 20:, 0, 0] = 0.03
    pred[0, :, 0, 2] = 0.1  # w off by 0.1 everywhere
    r = summarise(*box_errors(pred, target))
    assert r["P1"] == pytest.approx(1000 * (0.01**2 + 0.02**2))  # 0.5
    assert r["P2"] == pytest.approx(1000 * 0.03**2)  # 0.9
    assert r["S1"] == pytest.approx(1000 * 0.01) and r["S2"] == pytest.approx(10.0)
    # Averaging is over windows, steps and balls alike.
    two = summarise(*box_errors(torch.cat([pred, torch.zeros_like(pred)]), torch.cat([target, target])))
    assert two["P1"] == pytest.approx(r["P1"] / 2)


def test_loss_weights_and_schedules(data_root):
    w = time_weights(0.5, 4)
    assert torch.allclose(w, torch.tensor([8, 4, 2, 1]) / 15.0)
    pred, target = torch.zeros(2, 4, 3, 4), torch.zeros(2, 4, 3, 4)
    pred[:, 1, :, 0] = 0.1  # only step 1 is off, on cx, for every ball
    assert prediction_loss(pred, target, w).item() == pytest.approx(0.01 * 4 / 15)
    cfg = resolve_config({"protocol": "paper"})
    assert tau_at(cfg, 0) == pytest.approx(0.01 ** (1 / 20)) and tau_at(cfg, cfg.steps - 1) == pytest.approx(1.0)
    assert lr_at(cfg, 0) == 0 and lr_at(cfg, 100) == pytest.approx(5e-4)
    assert lr_at(cfg, 200) == pytest.approx(0.5e-3 * (1 + math.cos(math.pi * 200 / 100_000)))
    assert lr_at(cfg, 50_000) == pytest.approx(0.5e-3)


@pytest.mark.parametrize("name", ["simb", "simb-split"])
def test_flips_move_frames_and_boxes_together(name):
    cfg = preset(name)
    v = render_videos(cfg, 0, "train", 0, 6, 5)
    pixels, boxes = v["pixels"], v["boxes"]
    fx = torch.tensor([True, False, True, False, True, False])
    fy = torch.tensor([False, True, True, False, False, True])
    fp, fb = flip_windows(pixels, boxes, fx, fy)
    H, W = cfg.height, cfg.width
    for b in range(6):
        img = pixels[b]
        if fx[b]:
            img = img.flip(2)
        if fy[b]:
            img = img.flip(1)
        assert torch.equal(fp[b], img)
        # The flipped boxes sit where the flipped image's balls are: intensity centroid of each ball's colour.
        for t in range(5):
            for i in range(3):
                x1, y1, x2, y2 = fb[b, t, i].tolist()
                cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
                ch = fp[b, t, :, :, i].float() * (fp[b, t].float().std(-1) > 1)  # the ball's channel, not grey
                if ch.sum() < 255:
                    continue  # ball mostly hidden under the border or bar
                ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
                mx, my = (ch * xs).sum() / ch.sum(), (ch * ys).sum() / ch.sum()
                assert abs(mx - cx) < 0.6 and abs(my - cy) < 0.6
    assert torch.allclose(fb[..., 2:] - fb[..., :2], boxes[..., 2:] - boxes[..., :2], atol=1e-4)


# --------------------------------------------------------------------------------------------------
def test_tiny_training_run_lowers_the_loss(tmp_path, data_root):
    cfg = tiny(data_root, steps=40, tau_start=1.0, batch_size=8)
    pixels, boxes = next(EvalWindows(cfg, progress=False).batches(16))
    frames = to_model_frames(pixels[:, : cfg.t_ref])
    target = normalise_boxes(boxes[:, cfg.t_ref : cfg.t_ref + 10], 64, 64)
    weights = time_weights(1.0, 10)

    def held_out_loss(model):
        model.eval()
        with torch.no_grad():
            return prediction_loss(model(frames, boxes[:, : cfg.t_ref], 10), target, weights).item()

    before = held_out_loss(build_model(cfg))
    Trainer(cfg, tmp_path / "run", progress=False).run()
    after = held_out_loss(load_trained_model(tmp_path / "run")[0])
    assert after < 0.5 * before, (before, after)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == list(range(5, 41, 5))
    assert {"loss", "lr", "samples_per_s", "data_wait_fraction"} <= set(lines[0])
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["git_commit"] and meta["config"]["steps"] == 40


def test_resume_reaches_the_same_parameters(tmp_path, data_root, monkeypatch):
    # `random` input draws from torch's RNG every step: resume must restore that stream too.
    cfg = tiny(data_root, steps=12, checkpoint_every=4, model={"hourglass_input": "random"})
    Trainer(cfg, tmp_path / "full", progress=False).run()

    real = interrupt_at_call(monkeypatch, 7, "prediction_loss")
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "part", progress=False).run()
    assert torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)["step"] == 4
    monkeypatch.setattr(train_mod, "prediction_loss", real)
    Trainer(cfg, tmp_path / "part", progress=False).run()
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert same_value(a["model"][k], b["model"][k]), k
    steps = [json.loads(x)["step"] for x in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # the log reads as one run


def test_the_schedule_is_a_torch_scheduler_saved_with_the_checkpoint(tmp_path, data_root, monkeypatch):
    # A checkpoint written before the schedule was an lr_scheduler has no "scheduler" entry: it resumes on schedule.
    cfg = tiny(data_root, steps=6, checkpoint_every=3, warmup_steps=2, log_every=1)
    Trainer(cfg, tmp_path / "full", progress=False).run()
    full = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    assert full["scheduler"]["last_epoch"] == 6 and full["optimizer"]["param_groups"][0]["lr"] == lr_at(cfg, 6)
    lrs = [json.loads(x)["lr"] for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert lrs == [lr_at(cfg, s) for s in range(6)]
    real = interrupt_at_call(monkeypatch, 5, "prediction_loss")  # dies in step 4
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "old", progress=False).run()
    monkeypatch.setattr(train_mod, "prediction_loss", real)
    old = torch.load(tmp_path / "old" / "checkpoint.pt", weights_only=True)
    assert old["step"] == 3
    del old["scheduler"]
    old["optimizer"]["param_groups"][0]["lr"] = lr_at(cfg, 2)  # what the hand-set schedule left in the optimiser
    torch.save(old, tmp_path / "old" / "checkpoint.pt")
    Trainer(cfg, tmp_path / "old", progress=False).run()
    resumed = torch.load(tmp_path / "old" / "checkpoint.pt", weights_only=True)
    for k in full["model"]:
        assert same_value(full["model"][k], resumed["model"][k]), k


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, data_root, monkeypatch):
    cfg = tiny(data_root, steps=12, checkpoint_every=4)
    real = train_mod.prediction_loss
    calls = {"n": 0}

    def nan_at_step_6(*a):
        calls["n"] += 1
        out = real(*a)
        return out * float("nan") if calls["n"] == 6 else out

    monkeypatch.setattr(train_mod, "prediction_loss", nan_at_step_6)
    with pytest.raises(StudyError, match="step=5: non-finite loss .*: stopped; the last good checkpoint \\(step 4\\)"):
        Trainer(cfg, tmp_path / "run", progress=False).run()
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 4 and all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_other_config_in_a_run_dir_is_refused(tmp_path, data_root):
    Trainer(tiny(data_root, steps=2), tmp_path / "run", progress=False).run()
    with pytest.raises(StudyError, match="another configuration .*steps"):
        Trainer(tiny(data_root, steps=3), tmp_path / "run", progress=False).run()


def test_evaluation_is_deterministic_and_complete(tmp_path, data_root):
    cfg = tiny(data_root, steps=4)
    Trainer(cfg, tmp_path / "run", progress=False).run()
    a = evaluate_run(tmp_path / "run", progress=False)
    b = evaluate_run(tmp_path / "run", progress=False)
    for k in ("P1", "P2", "S1", "S2", "P1_constant"):
        assert a[k] == b[k]
    # 4 test videos of 40 frames, windows of 4 + 24 frames: 13 starts each, every 8th -> 2 per video.
    assert a["windows"] == 4 * 2 and a["eval_t_pred"] == 24
    # P1 by ball class: the shares cover every (window, ball) pair and weight the classes back to P1 and its constant.
    by_ball = a["P1_by_ball"]
    assert set(by_ball) == {"contact", "free", "rest"} and sum(c["share"] for c in by_ball.values()) == pytest.approx(1)
    for key in ("P1", "P1_constant"):
        assert sum(c["share"] * c[key] for c in by_ball.values() if c[key] is not None) == pytest.approx(a[key], rel=1e-5)


@pytest.mark.parametrize("overrides,match", [
    ({"protocol": "gpu"}, "protocol='gpu': not one of paper, cpu, cpu-sweep, tiny"),
    ({"steps": 0}, "steps=0: must be an integer >= 1"),
    ({"source": "web"}, "source='web': not one of dataset, env"),
    ({"model": {"padding_mode": "mirror"}}, "padding_mode='mirror': must be one of zeros, reflect"),
    ({"frames": 30}, "frames=30: too short"),
    ({"weight_decay": -1.0}, "weight_decay=-1.0: must be a finite number >= 0"),
    ({"data_seed": -1}, r"data_seed=-1: must be an integer in \[0, 2\*\*32\)"),
    ({"eval_window_stride": 0}, "eval_window_stride=0: must be an integer >= 1"),
    ({"stepz": 3}, r"unknown field\(s\) \['stepz'\]"),
    ({"model": {"normm": "batch"}}, r"unknown field\(s\) \['normm'\]"),
])
def test_bad_configs_are_refused(overrides, match):
    with pytest.raises(StudyError, match=match):
        resolve_config(overrides)


def test_configs_validate_themselves_however_they_are_made(data_root):
    """dataclasses.replace and from_dict go through the same checks as resolve_config (they skipped them once)."""
    cfg = tiny(data_root)
    with pytest.raises(StudyError, match="eval_window_stride=0: must be an integer >= 1"):
        dataclasses.replace(cfg, eval_window_stride=0)
    d = to_dict(cfg)
    d["batch_size"] = -3
    with pytest.raises(StudyError, match="batch_size=-3: must be an integer >= 1"):
        from_dict(d)
    with pytest.raises(StudyError, match="needs a dict of TrainConfig fields"):
        from_dict({"steps": 3})


# --------------------------------------------------------------------------------------------------
def simb(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "agents_free_training.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_train_and_eval_as_subprocesses(tmp_path, data_root):
    run = tmp_path / "run"
    r = simb("train", "--protocol", "tiny", "--steps", "6", "--data-root", data_root, "--run-dir", run, "--quiet",
             "--hourglass-input", "ones", "--padding-mode", "replicate")
    assert r.returncode == 0, r.stderr
    assert "6 steps" in r.stdout and "P1 " in r.stdout
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert cfg["model"]["hourglass_input"] == "ones" and cfg["model"]["padding_mode"] == "replicate"
    r = simb("eval", run, "--quiet")
    assert r.returncode == 0 and "P1 " in r.stdout and "constant predictor" in r.stdout
    assert "eval" in json.loads((run / "results.json").read_text())
    r = simb("train", "--protocol", "tiny", "--padding-size", "0", "--run-dir", tmp_path / "bad")
    assert r.returncode == 2 and r.stderr == "simb train: error: --padding-size 0: must be an integer >= 1\n"


def test_killed_cli_run_resumes(tmp_path, data_root):
    args = ["train", "--protocol", "tiny", "--steps", "30", "--checkpoint-every", "3", "--data-root", data_root,
            "--quiet", "--no-eval", "--threads", "1"]
    assert simb(*args, "--run-dir", tmp_path / "full").returncode == 0
    part = tmp_path / "part"
    kill_simb_at_rename([*args, "--run-dir", part], r"checkpoint\.pt", 2)  # as it saves its step-6 checkpoint
    ckpt = part / "checkpoint.pt"
    assert torch.load(ckpt, weights_only=True)["step"] == 3
    assert len(list(part.glob("checkpoint.pt.*.tmp"))) == 1  # the step-6 checkpoint, written, not renamed
    assert simb(*args, "--run-dir", part).returncode == 0
    assert not list(part.glob("*.tmp"))  # the killed save's temporary file (a checkpoint's size) is gone
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(ckpt, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_non_finite_predictions_count_as_failing(data_root):
    from agents_free_training.evaluate import evaluate_model, one_line

    r = evaluate_model(ConstantPredictions(0.5, nan_first_window=True), tiny(data_root), progress=False)
    assert r["eval_overflow"] and r["nonfinite_windows"] == 1 and r["fails_to_encode_position"]
    assert r["verdict"] == "eval overflow" and "EVAL OVERFLOW" in one_line(r)


@pytest.mark.parametrize("protocol", ["paper", "cpu", "cpu-sweep", "tiny"])
def test_every_protocol_resolves_and_schedules(protocol):
    cfg = resolve_config({"protocol": protocol})
    assert cfg.protocol == protocol and 0 <= cfg.warmup_steps < cfg.steps
    assert lr_at(cfg, 0) == 0 and tau_at(cfg, cfg.steps - 1) == pytest.approx(1.0)
