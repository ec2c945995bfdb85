"""Tests of `norm_shift_init`: the norms' initial shift breaks the constant-input fixed point on purpose, so that under
exact numerics only the padding decides whether a constant hourglass input becomes a spatial pattern."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from agents_free_training.errors import StudyError
from agents_free_training.model import RPCIN
from agents_free_training.model_config import ModelConfig
from agents_free_training.run_config import resolve_config
from agents_free_training.run_dir import legacy_cell_name, run_name
from test_norm_numerics import (backbone_parameters_before_the_last_norm, build, constant_input_gradients,
                                spatially_constant)

SHIFT = 1e-2
SHIFT_INVARIANT_PADDINGS = ("reflect", "replicate", "circular")


def test_the_shift_sets_every_backbone_norm_and_only_those() -> None:
    model = build(norm_shift_init=SHIFT)
    norms = [m for m in model.backbone.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(norms) == 44
    assert all(torch.equal(m.bias, torch.full_like(m.bias, SHIFT)) for m in norms)
    assert all(torch.equal(m.weight, torch.ones_like(m.weight)) for m in norms)
    group = build(norm="group", norm_shift_init=-0.5)
    group_norms = [m for m in group.backbone.modules() if isinstance(m, nn.GroupNorm)]
    assert len(group_norms) == 44 and all(bool((m.bias == -0.5).all()) for m in group_norms)


def test_zero_shift_is_the_published_initialisation_bit_for_bit() -> None:
    default, explicit = build(), build(norm_shift_init=0.0)
    for key, value in default.state_dict().items():
        assert torch.equal(value, explicit.state_dict()[key]), key
    shifted = build(norm_shift_init=SHIFT)
    # Only the norms' shifts differ: the shift draws nothing from the random stream the other weights come from.
    differing = {k for k, v in default.state_dict().items() if not torch.equal(v, shifted.state_dict()[k])}
    assert differing and all(k.startswith("backbone.") and k.endswith(".bias") for k in differing)
    assert len(differing) == 44


@pytest.mark.parametrize("kind", ["zeros", "ones"])
@pytest.mark.parametrize("padding", SHIFT_INVARIANT_PADDINGS)
def test_a_shifted_constant_input_stays_exactly_constant_under_shift_invariant_padding(kind: str, padding: str) -> None:
    model = build(hourglass_input=kind, padding_mode=padding, norm_numerics="exact", norm_shift_init=SHIFT)
    maps, _ = constant_input_gradients(model)
    assert spatially_constant(maps["hourglass_output"])


@pytest.mark.parametrize("kind", ["zeros", "ones"])
def test_a_shifted_constant_input_varies_under_zero_padding_and_the_backbone_gets_finite_gradients(kind: str) -> None:
    model = build(hourglass_input=kind, padding_mode="zeros", norm_numerics="exact", norm_shift_init=SHIFT)
    maps, hourglass_grad = constant_input_gradients(model)
    out = maps["hourglass_output"]  # [B*, C, H/4, W/4]
    assert not spatially_constant(out)
    assert out.std(dim=(2, 3)).max() > 0  # the border, not rounding: a visible pattern
    assert hourglass_grad.any()
    grads = [p.grad for p in backbone_parameters_before_the_last_norm(model).values() if p.grad is not None]
    hourglass_grads = [p.grad for n, p in model.backbone.named_parameters()
                       if n.startswith("hourglass.") and p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    assert any(bool(g.any()) for g in hourglass_grads)


def test_without_the_shift_zero_padding_leaves_the_constant_input_dead() -> None:
    # The contrast the knob exists for: at shift 0 the same cell is exactly constant with zero gradient.
    model = build(hourglass_input="ones", padding_mode="zeros", norm_numerics="exact")
    maps, hourglass_grad = constant_input_gradients(model)
    assert spatially_constant(maps["hourglass_output"]) and not hourglass_grad.any()


@pytest.mark.parametrize("kind", ["zeros", "ones"])
@pytest.mark.parametrize("padding", SHIFT_INVARIANT_PADDINGS)
def test_at_backbone_scope_the_pooled_features_stay_exactly_constant(kind: str, padding: str) -> None:
    model = build(hourglass_input=kind, padding_mode=padding, padding_scope="backbone", norm_numerics="exact",
                  norm_shift_init=SHIFT)
    maps, _ = constant_input_gradients(model)
    assert spatially_constant(maps["features"])


def test_at_hourglass_scope_the_heads_zero_padding_still_makes_features_vary() -> None:
    model = build(hourglass_input="ones", padding_mode="reflect", norm_numerics="exact", norm_shift_init=SHIFT)
    maps, _ = constant_input_gradients(model)
    assert spatially_constant(maps["hourglass_output"]) and not spatially_constant(maps["features"])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "0.01", True, None])
def test_a_shift_that_is_not_a_finite_number_is_refused_in_one_line(bad: object) -> None:
    with pytest.raises(StudyError, match=r"^norm_shift_init=.*: must be a finite number") as caught:
        ModelConfig(norm_shift_init=bad)  # type: ignore[arg-type]
    assert "\n" not in str(caught.value)


def test_the_run_name_carries_a_non_zero_shift_only() -> None:
    plain = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones"}})
    shifted = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones", "norm_shift_init": 0.01}})
    assert "shift" not in run_name(plain)
    assert run_name(shifted) == run_name(plain).replace("-batch-", "-batch-shift-0.01-")
    # Runs first named with the bare value are still found, so a resumed study does not train them again.
    exact = resolve_config({"protocol": "tiny", "model": {"hourglass_input": "ones", "norm_shift_init": 0.01,
                                                          "norm_numerics": "exact"}})
    assert legacy_cell_name(exact).endswith("-batch-exact-shift0.01-tiny")


def test_a_config_without_the_field_loads_at_the_published_initialisation() -> None:
    from agents_free_training.run_config import from_dict, to_dict
    d = to_dict(resolve_config({"protocol": "tiny"}))
    del d["model"]["norm_shift_init"]
    assert from_dict(d).model.norm_shift_init == 0.0
    assert isinstance(RPCIN(from_dict(d).model), RPCIN)
