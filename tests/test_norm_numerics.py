"""Tests of `norm_numerics`: exact BatchNorm/GroupNorm agree with PyTorch's on real maps, keep constant maps exactly
constant (so a constant hourglass input gives a dead backbone whatever the padding), and share PyTorch's state dict."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from agents_free_training.model import RPCIN
from agents_free_training.norms import ExactBatchNorm2d, ExactGroupNorm, shifted_moments
from agents_free_training.model_config import PADDING_MODES, ModelConfig


def build(**knobs: object) -> RPCIN:
    torch.manual_seed(0)
    return RPCIN(ModelConfig(**knobs))  # type: ignore[arg-type]


def visual_frames(count: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(count, 3, 64, 64, generator=torch.Generator().manual_seed(seed))  # [count, 3, H, W]


def relative_gap(a: torch.Tensor, b: torch.Tensor, reference: torch.Tensor) -> float:
    return ((a.double() - b.double()).abs().max() / reference.abs().max()).item()


def backbone_parameters_before_the_last_norm(model: RPCIN) -> dict[str, nn.Parameter]:
    """Every backbone parameter whose output passes through a norm and ReLU (all but head_out, the last conv)."""
    return {n: p for n, p in model.backbone.named_parameters() if not n.startswith("head_out")}


# ---------------------------------------------------------------- agreement on real maps


@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("norm", ["batch", "group"])
def test_exact_agrees_with_native_and_with_float64_on_visual_input(norm: str, mode: str) -> None:
    native = build(norm=norm)
    exact = build(norm=norm, norm_numerics="exact")
    exact.load_state_dict(native.state_dict())
    frames = visual_frames(8)
    if mode == "eval":  # running statistics from two training batches, identical in both models
        for model in (native, exact):
            with torch.no_grad():
                model.train().features(visual_frames(8, seed=2))
                model.features(visual_frames(8, seed=3))
        exact.load_state_dict(native.state_dict())
    reference = copy.deepcopy(native).double()
    for model in (native, exact, reference):
        model.train(mode == "train")
    with torch.no_grad():
        truth = reference.features(frames.double())
        native_out, exact_out = native.features(frames), exact.features(frames)
    gap_exact = relative_gap(exact_out, truth, truth)
    gap_native = relative_gap(native_out, truth, truth)
    print(f"{norm} {mode}: exact-float64 {gap_exact:.1e}, native-float64 {gap_native:.1e}, "
          f"exact-native {relative_gap(exact_out, native_out, truth):.1e}")
    assert gap_exact < 3e-5
    if norm == "batch" and mode == "train":
        # PyTorch's channels_last BatchNorm itself sits ~1e-4 from float64 here (measured 5e-5 to 1.7e-4 over
        # seeds and batches), ten times exact's gap, so native-exact can only be as close as native's own error.
        assert relative_gap(exact_out, native_out, truth) < 5e-4
    else:
        assert relative_gap(exact_out, native_out, truth) < 2e-5


@pytest.mark.parametrize("layer", ["batch", "group"])
def test_exact_layer_gradients_match_native(layer: str) -> None:
    generator = torch.Generator().manual_seed(4)
    x = (3 + 2 * torch.randn(6, 16, 8, 8, generator=generator)).contiguous(memory_format=torch.channels_last)
    upstream = torch.randn(6, 16, 8, 8, generator=generator)
    if layer == "batch":
        native, exact = nn.BatchNorm2d(16), ExactBatchNorm2d(16)
    else:
        native, exact = nn.GroupNorm(8, 16), ExactGroupNorm(8, 16)
    with torch.no_grad():
        native.weight.copy_(torch.rand(16, generator=generator) + 0.5)
        native.bias.copy_(torch.randn(16, generator=generator))
    exact.load_state_dict(native.state_dict())
    grads = {}
    for name, module in (("native", native), ("exact", exact)):
        leaf = x.clone().requires_grad_()
        out = module(leaf)
        assert out.is_contiguous(memory_format=torch.channels_last)  # layout kept for the next conv
        grads[name] = [out.detach(), *torch.autograd.grad((out * upstream).sum(), [leaf, module.weight, module.bias])]
    for a, b in zip(grads["native"], grads["exact"]):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-5 * a.abs().max().item())


@pytest.mark.parametrize("momentum", [0.1, None])
def test_exact_batch_norm_running_statistics_follow_pytorch(momentum: float | None) -> None:
    native, exact = nn.BatchNorm2d(8, momentum=momentum), ExactBatchNorm2d(8, momentum=momentum)
    generator = torch.Generator().manual_seed(5)
    for _ in range(4):
        x = 2 + torch.randn(5, 8, 6, 6, generator=generator)
        native(x), exact(x)
    assert exact.num_batches_tracked.item() == native.num_batches_tracked.item() == 4
    assert torch.allclose(exact.running_mean, native.running_mean, rtol=1e-6, atol=1e-6)
    assert torch.allclose(exact.running_var, native.running_var, rtol=1e-5)  # unbiased, like PyTorch's


# ---------------------------------------------------------------- constant maps


def test_shifted_moments_of_a_constant_are_exactly_zero() -> None:
    for value in (0.0, 1.0, 0.1, -3.7e5, 1e-30):
        x = torch.full((4, 7, 5, 3), value).contiguous(memory_format=torch.channels_last)
        centred, mean, var = shifted_moments(x, (0, 2, 3))
        assert torch.equal(centred, torch.zeros_like(x)) and torch.equal(var, torch.zeros_like(var))
        assert torch.equal(mean, torch.full_like(mean, value))


def test_exact_norms_map_a_constant_to_exactly_beta_in_train_and_eval() -> None:
    x = torch.full((4, 16, 6, 6), 0.3).contiguous(memory_format=torch.channels_last)
    beta = torch.linspace(-1, 1, 16)
    for module in (ExactBatchNorm2d(16), ExactGroupNorm(8, 16)):
        with torch.no_grad():
            module.bias.copy_(beta)
        assert torch.equal(module(x), beta.view(1, 16, 1, 1).expand_as(x))
    bn = ExactBatchNorm2d(16).eval()
    bn.running_mean.fill_(0.3)  # eval subtracts the running mean first: no rounding gap to amplify
    assert torch.equal(bn(x), torch.zeros_like(x))


def constant_input_gradients(model: RPCIN) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One training forward/backward: the hourglass output and features maps, and the hourglass output's gradient
    (parameter gradients stay on the model)."""
    generator = torch.Generator().manual_seed(6)
    frames = torch.rand(2, 4, 3, 64, 64, generator=generator)
    centres = 4 + 56 * torch.rand(2, 4, 3, 2, generator=generator)
    boxes = torch.cat([centres - 2, centres + 2], dim=-1)  # [B, T, N, 4]
    maps: dict[str, torch.Tensor] = {}

    def keep_output(module: nn.Module, args: object, output: torch.Tensor) -> None:
        output.retain_grad()
        maps["hourglass_output"] = output

    model.backbone.hourglass.register_forward_hook(keep_output)
    model.backbone.head_out.register_forward_hook(lambda m, a, o: maps.__setitem__("features", o))
    model.train()
    model(frames, boxes, 3).square().sum().backward()
    return maps, maps["hourglass_output"].grad


def spatially_constant(x: torch.Tensor) -> bool:
    return bool((x == x[..., :1, :1]).all())


@pytest.mark.parametrize("scope", ["hourglass", "backbone"])
@pytest.mark.parametrize("padding", PADDING_MODES)
@pytest.mark.parametrize("kind", ["zeros", "ones"])
def test_exact_batch_norm_makes_a_constant_input_a_dead_backbone(kind: str, padding: str, scope: str) -> None:
    model = build(hourglass_input=kind, padding_mode=padding, padding_scope=scope, norm_numerics="exact")
    maps, hourglass_grad = constant_input_gradients(model)
    assert spatially_constant(maps["hourglass_output"]) and spatially_constant(maps["features"])
    assert torch.equal(hourglass_grad, torch.zeros_like(hourglass_grad))
    for name, parameter in backbone_parameters_before_the_last_norm(model).items():
        assert parameter.grad is None or not parameter.grad.any(), name  # exactly zero
    # Downstream of the backbone the network still trains (on identical pooled states).
    assert model.backbone.head_out.bias.grad.abs().sum() > 0


@pytest.mark.parametrize("padding", ["reflect", "replicate", "circular"])
@pytest.mark.parametrize("kind", ["zeros", "ones"])
def test_exact_group_norm_keeps_a_constant_input_constant_under_shift_invariant_padding(kind: str, padding: str) -> None:
    model = build(hourglass_input=kind, padding_mode=padding, padding_scope="backbone", norm="group",
                  norm_numerics="exact")
    maps, _ = constant_input_gradients(model)
    assert spatially_constant(maps["hourglass_output"]) and spatially_constant(maps["features"])


def test_exact_group_norm_with_zero_padding_varies_for_a_real_reason() -> None:
    # GroupNorm mixes channels: a group of channels holding different constants (conv biases) normalises to
    # non-zero values, which zero padding then marks at the border. That is arithmetic, not rounding.
    model = build(hourglass_input="zeros", norm="group", norm_numerics="exact")
    maps, _ = constant_input_gradients(model)
    assert not spatially_constant(maps["hourglass_output"])


# ---------------------------------------------------------------- state dicts and defaults


@pytest.mark.parametrize("norm", ["batch", "group"])
def test_native_and_exact_share_the_state_dict(norm: str) -> None:
    native, exact = build(norm=norm), build(norm=norm, norm_numerics="exact")
    assert {k: v.shape for k, v in native.state_dict().items()} == {k: v.shape for k, v in exact.state_dict().items()}
    if norm == "batch":
        keys = native.state_dict().keys()
        assert "backbone.stem_norm.running_mean" in keys and "backbone.stem_norm.num_batches_tracked" in keys
    with torch.no_grad():
        native.train().features(visual_frames(4))
    exact.load_state_dict(native.state_dict())  # strict, both ways
    native.load_state_dict(exact.state_dict())
    for key, value in native.state_dict().items():
        assert torch.equal(value, exact.state_dict()[key]), key


def test_native_is_the_default_and_uses_pytorch_modules() -> None:
    norms = [m for m in build().modules() if isinstance(m, (nn.BatchNorm2d, nn.GroupNorm))]
    assert len(norms) == 44 and all(type(m) is nn.BatchNorm2d for m in norms)
    exact = [m for m in build(norm_numerics="exact", norm="group").modules() if isinstance(m, nn.GroupNorm)]
    assert len(exact) == 44 and all(type(m) is ExactGroupNorm for m in exact)
