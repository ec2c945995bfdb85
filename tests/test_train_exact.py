"""The training step's faster paths compute what the plain ones do: the same losses and parameters after 20 tiny
steps, bit for bit (each test names the path it replaces and runs both)."""

from __future__ import annotations

import torch

from agents_free_training.objective import WarmupCosineLR
from agents_free_training.run_config import resolve_config
from agents_free_training.run_dir import build_model
from agents_free_training.trainer import make_optimizer, train_step

STEPS = 20


def tiny_batch(cfg, batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 pixels [B, L, H, W, 3] and pixel boxes [B, L, N, 4] of random content."""
    g = torch.Generator().manual_seed(seed)
    frames = cfg.t_ref + cfg.t_pred
    pixels = torch.randint(0, 256, (batch, frames, 64, 64, 3), dtype=torch.uint8, generator=g)
    centres = torch.rand(batch, frames, cfg.model.num_balls, 2, generator=g) * 40 + 12  # [B, L, N, 2]
    return pixels, torch.cat([centres - 5, centres + 5], -1)


def train_tiny(foreach: bool) -> tuple[list[float], dict[str, torch.Tensor], dict]:
    """20 steps of the tiny protocol (batch 2, warm-up then cosine rates): losses, parameters, Adam's state."""
    cfg = resolve_config({"protocol": "tiny", "steps": STEPS, "warmup_steps": 3, "threads": 1})
    torch.set_num_threads(1)
    model = build_model(cfg).train()
    opt = make_optimizer(model, cfg, foreach=foreach)
    schedule = WarmupCosineLR(opt, cfg)
    losses = []
    for step in range(STEPS):
        pixels, boxes = tiny_batch(cfg, 2, step % 4)
        losses.append(train_step(model, opt, cfg, step, pixels, boxes, schedule=schedule).loss)
    return losses, {k: v.clone() for k, v in model.state_dict().items()}, opt.state_dict()["state"]


def assert_bit_identical(a, b) -> None:
    losses_a, params_a, state_a = a
    losses_b, params_b, state_b = b
    assert losses_a == losses_b
    assert params_a.keys() == params_b.keys()
    differing = [k for k in params_a if not torch.equal(params_a[k], params_b[k])]
    assert differing == []
    for i in state_a:
        for k in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(state_a[i][k], state_b[i][k]), (i, k)


def test_multi_tensor_adam_is_bit_identical_to_the_per_tensor_loop():
    plain, multi = train_tiny(foreach=False), train_tiny(foreach=True)
    assert plain[0][-1] != plain[0][0]  # it trained: the losses moved
    assert_bit_identical(plain, multi)


def test_the_trainer_makes_the_multi_tensor_adam():
    cfg = resolve_config({"protocol": "tiny"})
    opt = make_optimizer(build_model(cfg), cfg)
    assert all(g["foreach"] for g in opt.param_groups)
