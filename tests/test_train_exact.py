"""The training step's faster paths compute what the code before them did: the same losses, parameters and Adam
state after 20 tiny steps, bit for bit (against digests recorded from the earlier code, and path against path)."""

from __future__ import annotations

import hashlib
from functools import lru_cache

import pytest
import torch

from agents_free_training.objective import WarmupCosineLR
from agents_free_training.run_config import resolve_config
from agents_free_training.run_dir import build_model
from agents_free_training.trainer import make_optimizer, restore_training_state, train_step
from bit_reference import recorded_for_this_cpu, tensor_digest

STEPS = 20

BEFORE = {"AVX512": "72e59f0c3b11df65db769b7c1b316b46919e6aa1d25169e68dd2c82f58ba0eb5",
          "AVX2": "5f2ed1fc7733431db34c51bdf2b8fae357b379cb29c9662d9eac335c9bce6b73"}
"""digest(train_tiny()) of main at d3a7e28 (per-tensor Adam, out-of-place ReLUs in the rollout), torch 2.14.1, CPU:
`python tests/test_train_exact.py` (as 89b37fe wrote it) run there, twice: the same. Per torch CPU capability
(torch.backends.cpu.get_cpu_capability()): torch picks its kernels by instruction set, and the same code's floats
differ in their last bits between an AMD EPYC with AVX-512 and one with AVX2 only (tests/test_bit_reference.py)."""


def tiny_batch(cfg, batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 pixels [B, L, H, W, 3] and pixel boxes [B, L, N, 4] of random content."""
    g = torch.Generator().manual_seed(seed)
    frames = cfg.t_ref + cfg.t_pred
    pixels = torch.randint(0, 256, (batch, frames, 64, 64, 3), dtype=torch.uint8, generator=g)
    centres = torch.rand(batch, frames, cfg.model.num_balls, 2, generator=g) * 40 + 12  # [B, L, N, 2]
    return pixels, torch.cat([centres - 5, centres + 5], -1)


def train_tiny(**overrides) -> tuple[list[float], dict[str, torch.Tensor], dict]:
    """20 steps of the tiny protocol (batch 2, warm-up then cosine rates): losses, parameters, Adam's state."""
    cfg = resolve_config({"protocol": "tiny", "steps": STEPS, "warmup_steps": 3, "threads": 1, **overrides})
    torch.set_num_threads(1)
    model = build_model(cfg).train()
    opt = make_optimizer(model, cfg)
    schedule = WarmupCosineLR(opt, cfg)
    losses = []
    for step in range(STEPS):
        pixels, boxes = tiny_batch(cfg, 2, step % 4)
        losses.append(train_step(model, opt, cfg, step, pixels, boxes, schedule=schedule).loss)
    return losses, {k: v.clone() for k, v in model.state_dict().items()}, opt.state_dict()["state"]


@lru_cache(maxsize=None)
def trained_now() -> tuple[list[float], dict[str, torch.Tensor], dict]:
    return train_tiny()


def digest(run) -> str:
    losses, params, state = run
    return hashlib.sha256(f"{losses!r} {tensor_digest(params)} {tensor_digest(state)}".encode()).hexdigest()


@pytest.mark.skipif(torch.__version__.split("+")[0] != "2.14.1", reason="the recorded digest is of torch 2.14.1")
def test_twenty_tiny_steps_are_bit_identical_to_the_code_before():
    losses = trained_now()[0]
    assert losses[-1] != losses[0]  # it trained: the losses moved
    expected = recorded_for_this_cpu(BEFORE, "running this file as a script on the code of d3a7e28")
    assert digest(trained_now()) == expected


def test_multi_tensor_adam_is_bit_identical_to_the_per_tensor_loop():
    plain, multi = train_tiny(adam="loop"), trained_now()
    assert plain[0] == multi[0]
    assert [k for k in plain[1] if not torch.equal(plain[1][k], multi[1][k])] == []
    for i in plain[2]:
        for k in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(plain[2][i][k], multi[2][i][k]), (i, k)


def test_the_trainer_makes_the_multi_tensor_adam_by_default():
    cfg = resolve_config({"protocol": "tiny"})
    opt = make_optimizer(build_model(cfg), cfg)
    assert cfg.adam == "foreach" and all(g["foreach"] and not g["fused"] for g in opt.param_groups)


def test_fused_adam_differs_from_the_loop_by_float32_rounding_only():
    """The same 20 gradients (random, on the tiny model's parameters) through both kernels: parameters within
    1e-6 of each tensor's largest entry (measured 1.7e-7 on torch 2.14.1, CPU), not bit-identical.

    In training that rounding gap grows the way any reordered float sum's does: after 20 tiny steps the losses
    differ by up to 7.5e-2 relative from step 4 on, as they do by 1.6e-1 between 1 and 2 torch threads."""
    cfg = resolve_config({"protocol": "tiny", "threads": 1})
    model = build_model(cfg)
    runs = {}
    for adam in ("loop", "fused"):
        params = [p.detach().clone().requires_grad_() for p in model.parameters()]
        opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay,
                               **{"loop": {"foreach": False}, "fused": {"fused": True}}[adam])
        g = torch.Generator().manual_seed(0)
        for _ in range(STEPS):
            for p in params:
                # Laid out like the parameter, as autograd lays out gradients: torch 2.14.1's fused CPU kernel pairs
                # a channels_last weight with a contiguous gradient by memory, not by index (0.4 off when not).
                p.grad = torch.empty_like(p).copy_(torch.randn(p.shape, generator=g) * 1e-2)
            opt.step()
        runs[adam] = params
    assert cfg.adam != "fused"  # the config's kernel check: make_optimizer maps "fused" to torch's fused flag
    assert make_optimizer(model, resolve_config({"protocol": "tiny", "adam": "fused"})).param_groups[0]["fused"]
    gaps = [((a - b).abs().max() / a.abs().max()).item() for a, b in zip(runs["loop"], runs["fused"])]
    assert 0 < max(gaps) < 1e-6


def test_a_resumed_optimiser_keeps_the_configured_kernel():
    """A checkpoint written by the per-tensor loop (every run before cfg.adam) resumes with the config's kernel."""
    cfg = resolve_config({"protocol": "tiny"})
    model = build_model(cfg)
    old = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=False)
    ckpt = {"model": model.state_dict(), "optimizer": old.state_dict(), "step": 0}
    opt = make_optimizer(model, cfg)
    restore_training_state(model, opt, WarmupCosineLR(opt, cfg), ckpt)
    assert [(g["foreach"], bool(g["fused"])) for g in opt.param_groups] == [(True, False)]


if __name__ == "__main__":
    print(digest(trained_now()))
