"""Tests of the position-information probe: its two reference maps, its pieces and a smoke run on RPCIN."""

from __future__ import annotations

import torch

from agents_free_training.model import RPCIN
from agents_free_training.model_config import ModelConfig
from agents_free_training.probe import (
    format_probe_table,
    pooled_box_features,
    probe_from_feature_fn,
    probe_grid,
    probe_position,
    random_ball_boxes,
    ridge_heldout_r2,
)


def constant_maps(batch: int, generator: torch.Generator) -> torch.Tensor:
    return torch.full((batch, 8, 16, 16), 0.3)


def ramp_maps(batch: int, generator: torch.Generator) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    return torch.stack([xs, ys])[None].expand(batch, 2, 16, 16)  # channel 0 = x, channel 1 = y


def test_constant_map_carries_no_position() -> None:
    result = probe_from_feature_fn(constant_maps, 64, 64, num_boxes=2048)
    assert abs(result["r2"]) < 0.05
    assert abs(result["r2_cx"]) < 0.05 and abs(result["r2_cy"]) < 0.05
    assert result["spatial_std"] == 0.0


def test_coordinate_ramp_carries_position() -> None:
    result = probe_from_feature_fn(ramp_maps, 64, 64, num_boxes=2048)
    assert result["r2"] > 0.95
    assert result["spatial_std"] > 0.99  # all of the ramp's variance is across space
    assert result["feature_dim"] == 2 * 3 * 3
    assert result["num_train"] == result["num_test"] == 1024


def test_constant_map_with_rounding_noise_still_carries_no_position() -> None:
    # float32 rounding-level wiggles must not be standardised into a spurious signal
    def nearly_constant(batch: int, generator: torch.Generator) -> torch.Tensor:
        return 0.3 + 1e-9 * torch.randn(batch, 8, 16, 16, generator=generator)

    assert abs(probe_from_feature_fn(nearly_constant, 64, 64, num_boxes=2048)["r2"]) < 0.05


def test_ridge_recovers_a_linear_map_and_scores_noise_near_zero() -> None:
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(400, 5, generator=generator)
    y = x @ torch.randn(5, 2, generator=generator) + 3.0
    assert (ridge_heldout_r2(x[:200], y[:200], x[200:], y[200:]) > 0.999).all()
    noise = torch.randn(400, 2, generator=generator)
    assert (ridge_heldout_r2(x[:200], noise[:200], x[200:], noise[200:]).abs() < 0.1).all()


def test_random_boxes_are_ball_sized_and_inside_the_ball_area() -> None:
    boxes = random_ball_boxes(5000, 96, 192, torch.Generator().manual_seed(1))
    assert torch.allclose(boxes[:, 2] - boxes[:, 0], torch.full((5000,), 4.0))
    assert torch.allclose(boxes[:, 3] - boxes[:, 1], torch.full((5000,), 4.0))
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    assert cx.min() >= 2 and cx.max() <= 192 - 3 and cy.min() >= 2 and cy.max() <= 96 - 3
    assert cx.max() - cx.min() > 180 and cy.max() - cy.min() > 85  # covers the canvas


def test_pooling_matches_the_model_roi_align() -> None:
    model = RPCIN(ModelConfig())
    maps = torch.randn(2, 64, 16, 16)
    boxes = torch.stack([random_ball_boxes(5, 64, 64, torch.Generator().manual_seed(s)) for s in range(2)])
    expected = model.pool(maps, boxes).flatten(2).flatten(0, 1)  # [2*5, 64*9]
    assert torch.equal(pooled_box_features(maps, boxes, model.config.spatial_scale), expected)


def test_probe_position_smoke_on_tiny_configs() -> None:
    tiny = dict(num_boxes=256, batch=8, boxes_per_image=16)
    config = ModelConfig(hourglass_input="zeros", padding_mode="zeros")
    model = RPCIN(config)
    model.train()
    result = probe_position(config, model=model, **tiny)
    assert model.training  # the caller's mode is restored
    assert result["hourglass_input"] == "zeros" and result["source"] == "features"
    assert result["frames"].startswith("unused")
    assert -1.0 < result["r2"] <= 1.0 and 0.0 <= result["spatial_std"] <= 1.0

    visual = probe_position(ModelConfig(image_height=96, image_width=192), source="hourglass_output", **tiny)
    assert visual["frames"] == "uniform noise" and visual["feature_dim"] == 64 * 9

    calls = []

    def frames_fn(batch: int, generator: torch.Generator) -> torch.Tensor:
        calls.append(batch)
        return torch.rand(batch, 3, 64, 64, generator=generator)

    supplied = probe_position(ModelConfig(), frames_fn=frames_fn, **tiny)
    assert supplied["frames"] == "frames_fn" and sum(calls) == 16


def test_probe_is_reproducible_and_separates_padding_from_constant_maps() -> None:
    tiny = dict(num_boxes=512, batch=16, boxes_per_image=16, source="hourglass_output")
    config = ModelConfig(hourglass_input="zeros", hourglass_bias=False)
    # zero input, no bias: every hourglass conv maps 0 to 0, so the map is constant (all zero)
    flat = probe_position(config, **tiny)
    assert abs(flat["r2"]) < 0.05 and flat["spatial_std"] == 0.0
    # with bias, zero padding at the borders makes the map vary, and boxes can tell where they are
    first = probe_position(ModelConfig(hourglass_input="zeros"), seed=3, **tiny)
    again = probe_position(ModelConfig(hourglass_input="zeros"), seed=3, **tiny)
    assert first == again
    assert first["r2"] > 0.5 and first["spatial_std"] > 0.5


def test_probe_grid_and_table() -> None:
    rows = probe_grid(
        ModelConfig(), ["zeros", "random"], ["zeros", "circular"], [True, False], num_boxes=128, batch=8
    )
    assert len(rows) == 8
    assert [(r["hourglass_input"], r["padding_mode"], r["hourglass_bias"]) for r in rows][:2] == [
        ("zeros", "zeros", True),
        ("zeros", "zeros", False),
    ]
    table = format_probe_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + len(rows)
    assert "R2(cx)" in lines[0] and "spatial_std" in lines[0]
    assert lines[2].split()[:4] == ["zeros", "zeros", "1", "yes"]
