"""--precision: bf16 autocast training and evaluation with float32 master weights, its refusal where the CPU has no
bf16, resume equivalence in bf16, and the fused rollout's bf16 accuracy against the plain conv form."""

from __future__ import annotations

import copy
import json
import math

import pytest
import torch

import agents_free_training.trainer as train_mod
from agents_free_training.batches import TrainBatches
from agents_free_training.errors import StudyError
from agents_free_training.evaluate import evaluate_run
from agents_free_training.run_config import autocast, bf16_support, from_dict, resolve_config, to_dict
from agents_free_training.run_dir import build_model
from agents_free_training.trainer import Trainer, make_optimizer, train_step
from interrupts import interrupt_at_call

needs_bf16 = pytest.mark.skipif(not bf16_support()[0], reason=f"no bf16 on this CPU ({bf16_support()[1]})")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data"))


def tiny(data_root, **kw):
    return resolve_config({"protocol": "tiny", "data_root": data_root, "threads": 1, **kw})


def first_batch(cfg):
    batches = TrainBatches(cfg, progress=False)
    step, (pixels, boxes) = next(iter(batches.iterate(0)))
    batches.close()
    return step, pixels, boxes


# --------------------------------------------------------------------------------------------------
@needs_bf16
def test_bf16_first_step_loss_is_finite_and_close_to_fp32(data_root):
    cfg32 = tiny(data_root, data_workers=0)
    cfg16 = resolve_config({**{k: v for k, v in to_dict(cfg32).items() if k != "model"}, "precision": "bf16",
                            "model": to_dict(cfg32)["model"]})
    step, pixels, boxes = first_batch(cfg32)
    model32 = build_model(cfg32).train()
    model16 = copy.deepcopy(model32)
    r32 = train_step(model32, make_optimizer(model32, cfg32), cfg32, step, pixels, boxes)
    r16 = train_step(model16, make_optimizer(model16, cfg16), cfg16, step, pixels, boxes)
    assert r16.stepped and math.isfinite(r16.loss)
    # Same weights, same batch: bf16 rounding of activations moves the loss by well under 1 % (measured ~0.1 %).
    assert r16.loss == pytest.approx(r32.loss, rel=0.02), (r32.loss, r16.loss)
    assert all(p.dtype == torch.float32 for p in model16.parameters())


@needs_bf16
def test_bf16_run_keeps_float32_weights_and_evaluates_in_bf16(tmp_path, data_root):
    cfg = tiny(data_root, precision="bf16", steps=10, checkpoint_every=5)
    Trainer(cfg, tmp_path / "run", progress=False).run()
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lines and all(math.isfinite(r["loss"]) for r in lines)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    floats = {k: v.dtype for k, v in ckpt["model"].items() if isinstance(v, torch.Tensor) and v.is_floating_point()}
    assert floats and set(floats.values()) == {torch.float32}, floats
    adam = [t.dtype for s in ckpt["optimizer"]["state"].values() for k, t in s.items() if k != "step"]
    assert adam and set(adam) == {torch.float32}
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["precision"] == "bf16"
    results = evaluate_run(tmp_path / "run", progress=False)
    assert results["precision"] == "bf16" and math.isfinite(results["P1"])


@needs_bf16
def test_resumed_bf16_run_equals_an_uninterrupted_one(tmp_path, data_root, monkeypatch):
    cfg = tiny(data_root, precision="bf16", steps=12, checkpoint_every=4, model={"hourglass_input": "random"})
    Trainer(cfg, tmp_path / "full", progress=False).run()
    real = interrupt_at_call(monkeypatch, 7, "prediction_loss")
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "part", progress=False).run()
    monkeypatch.setattr(train_mod, "prediction_loss", real)
    Trainer(cfg, tmp_path / "part", progress=False).run()
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    for k, v in a["model"].items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, b["model"][k]), k


def test_bf16_is_refused_on_a_cpu_without_it(monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    with pytest.raises(StudyError, match=r"^precision='bf16': this CPU has no bf16 support \(neither AVX512-BF16 "
                                         r"nor AMX-BF16 found\)") as e:
        resolve_config({"protocol": "tiny", "precision": "bf16"})
    assert "\n" not in str(e.value)
    # auto falls back to fp32 there, and records it.
    assert resolve_config({"protocol": "tiny", "precision": "auto"}).precision == "fp32"


def test_auto_records_the_precision_used_and_old_configs_read_as_fp32():
    cfg = resolve_config({"protocol": "tiny", "precision": "auto"})
    assert cfg.precision == ("bf16" if bf16_support()[0] else "fp32")
    old = to_dict(resolve_config({"protocol": "tiny"}))
    del old["precision"]  # a config.json written before the field existed
    assert from_dict(old).precision == "fp32"
    with pytest.raises(StudyError, match=r"^precision='fp16': not one of fp32, bf16, auto$"):
        resolve_config({"protocol": "tiny", "precision": "fp16"})


@needs_bf16
def test_fused_rollout_in_bf16_is_as_accurate_as_the_plain_convs():
    """Relative error of 20 rollout steps against the float32 plain conv form (cpu-sweep model, untrained weights,
    states from random frames). Measured here: fused float32 2.6e-7; under bf16 autocast fused 2.4e-3 and the plain
    convs 2.3-2.4e-3 at every step. The fused form therefore runs under autocast like the rest of the model."""
    torch.manual_seed(0)
    cfg = resolve_config({"protocol": "cpu-sweep"})
    model = build_model(cfg).eval()
    frames = torch.rand(4, cfg.t_ref, 3, 64, 64)
    corner = torch.rand(4, cfg.t_ref, 3, 2) * 40
    boxes = torch.cat([corner, corner + 12], -1)

    def rel_error(x: torch.Tensor, ref: torch.Tensor) -> float:
        return ((x.float() - ref).flatten(-3).norm(dim=-1) / ref.flatten(-3).norm(dim=-1)).max().item()

    with torch.no_grad():
        states = model.encode(frames, boxes)
        ref = model.rollout_reference(states, 20)
        fused32 = rel_error(model.rollout(states, 20), ref)
        with autocast(resolve_config({"protocol": "cpu-sweep", "precision": "bf16"})):
            fused16 = rel_error(model.rollout(states, 20), ref)
            plain16 = rel_error(model.rollout_reference(states, 20), ref)
    assert fused32 < 1e-5
    assert fused16 < 1e-2 and fused16 < 1.5 * plain16, (fused16, plain16)


def test_a_bf16_runs_config_reads_on_a_cpu_without_bf16_and_is_refused_only_for_training(monkeypatch, tmp_path):
    """Reading a committed bf16 run's config checked this machine's bf16 support, so on a CPU without it every tool
    that reads results/E1/precision (its folder's checks, a report) failed with "this CPU has no bf16 support"."""
    from agents_free_training.trainer import Trainer
    stored = to_dict(resolve_config({"protocol": "tiny", "data_root": str(tmp_path / "data")}))
    stored["precision"] = "bf16"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    cfg = from_dict(stored)
    assert cfg.precision == "bf16"
    with pytest.raises(StudyError, match=r"^precision='bf16': this CPU has no bf16 support"):
        Trainer(cfg, tmp_path / "run", progress=False).run()
    assert not (tmp_path / "run").exists() and not (tmp_path / "data").exists()  # refused before anything is written
