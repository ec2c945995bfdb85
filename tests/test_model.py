"""Tests of the RPCIN model: shapes, parameter count, each study knob, the fused rollout and equivariance."""

from __future__ import annotations

import dataclasses
import io

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from agents_free_training.model import (
    RPCIN,
    HourglassModule,
    InteractionBlock,
    count_parameters,
    conv3x3_transforms,
    same_conv3_rank4,
    winograd_matrices,
)
from agents_free_training.errors import StudyError
from agents_free_training.model_config import HOURGLASS_INPUTS, PADDING_MODES, ModelConfig
from agents_free_training.seeds import random_input_seed

SIZES = [(64, 64), (96, 192)]
PUBLISHED_PARAMETERS = 1_208_996  # the default config at 64 x 64 (rpcin-reference.md)
PUBLISHED_PARTS = {
    "stem": 34_592,
    "hourglass module": 136_960,
    "head": 22_144,
    "object-state convs": 110_784,
    "interaction network": 885_760,
    "predictor and decoder": 18_756,
}


def make_inputs(batch: int, num_balls: int, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random frames [B, 4, 3, H, W] and 4-px ball boxes [B, 4, N, 4] inside the image."""
    generator = torch.Generator().manual_seed(seed)
    frames = torch.rand(batch, 4, 3, height, width, generator=generator)
    centres = torch.rand(batch, 4, num_balls, 2, generator=generator)
    centres = 2 + centres * torch.tensor([width - 5.0, height - 5.0])
    boxes = torch.cat([centres - 2, centres + 2], dim=-1)
    return frames, boxes


def build(seed: int = 0, **knobs: object) -> RPCIN:
    torch.manual_seed(seed)
    return RPCIN(ModelConfig(**knobs))  # type: ignore[arg-type]


def hourglass_convs(model: RPCIN) -> list[nn.Conv2d]:
    return [m for m in model.backbone.hourglass.modules() if isinstance(m, nn.Conv2d)]


def convs_outside_hourglass(model: RPCIN) -> list[nn.Conv2d]:
    inside = {id(m) for m in hourglass_convs(model)}
    return [m for m in model.modules() if isinstance(m, nn.Conv2d) and id(m) not in inside]


# ---------------------------------------------------------------- shapes and size


def test_parameter_count_matches_reference() -> None:
    model = build()
    backbone = model.backbone
    parts = {
        "stem": [backbone.stem_conv, backbone.stem_norm, backbone.stem_block1, backbone.stem_block2,
                 backbone.stem_block3],
        "hourglass module": [backbone.hourglass],
        "head": [backbone.head_block, backbone.head_conv, backbone.head_norm, backbone.head_out],
        "object-state convs": [model.object_state],
        "interaction network": [model.interactions],
        "predictor and decoder": [model.predictor, model.decoder],
    }
    counts = {name: sum(count_parameters(m) for m in modules) for name, modules in parts.items()}
    print(f"RPCIN default parameters: {count_parameters(model)} {counts}")
    assert counts == PUBLISHED_PARTS
    assert count_parameters(model) == sum(PUBLISHED_PARTS.values()) == PUBLISHED_PARAMETERS


def test_stem_is_the_published_one() -> None:
    backbone = build().backbone
    conv = backbone.stem_conv
    assert (conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding) == (
        3, 16, (7, 7), (2, 2), (3, 3)
    )
    shapes = []
    for name in ("stem_block1", "stem_block2", "stem_block3"):
        block = getattr(backbone, name)
        shortcut = None if block.shortcut is None else (block.shortcut.in_channels, block.shortcut.out_channels)
        shapes.append((block.conv1.in_channels, block.conv1.out_channels, block.conv3.out_channels, shortcut))
    # (in, planes, out, 1x1 shortcut): the second block's planes are the 32 channels the first one left.
    assert shapes == [(16, 16, 32, (16, 32)), (32, 32, 64, (32, 64)), (64, 32, 64, None)]


KNOB_SETTINGS = (
    [{"hourglass_input": v} for v in HOURGLASS_INPUTS]
    + [{"padding_mode": v} for v in PADDING_MODES]
    + [{"padding_size": p} for p in (2, 3, 4)]
    + [{"hourglass_bias": False}, {"norm": "group"}]
)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("knobs", KNOB_SETTINGS, ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()))
def test_output_shape_for_every_knob(knobs: dict, size: tuple[int, int]) -> None:
    height, width = size
    model = build(image_height=height, image_width=width, **knobs)
    frames, boxes = make_inputs(2, 3, height, width)
    pred = model(frames, boxes, 3)
    assert pred.shape == (2, 3, 3, 4)
    assert torch.isfinite(pred).all()
    assert model.features(frames[:, 0]).shape == (2, 64, height // 4, width // 4)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("num_balls", [1, 3, 6])
def test_output_shape_for_ball_counts(num_balls: int, size: tuple[int, int]) -> None:
    height, width = size
    model = build(image_height=height, image_width=width)
    frames, boxes = make_inputs(2, num_balls, height, width)
    pred = model(frames, boxes, 4)
    assert pred.shape == (2, 4, num_balls, 4)
    assert torch.isfinite(pred).all()


def test_forward_rejects_wrong_number_of_reference_frames() -> None:
    model = build()
    frames, boxes = make_inputs(1, 3, 64, 64)
    with pytest.raises(StudyError, match="4 reference frames"):
        model(frames[:, :3], boxes[:, :3], 2)


# ---------------------------------------------------------------- config validation


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("hourglass_input", "foo", "hourglass_input='foo': must be one of visual, zeros, ones, fixed_random, random"),
        ("padding_mode", "same", "padding_mode='same': must be one of zeros, reflect, replicate, circular"),
        ("norm", "layer", "norm='layer': must be one of batch, group"),
        ("norm_numerics", "fast", "norm_numerics='fast': must be one of native, exact"),
        ("random_share", "video", "random_share='video': must be one of frame, sample, batch"),
        ("random_dist", "gauss", "random_dist='gauss': must be one of normal, uniform"),
        ("padding_scope", "all", "padding_scope='all': must be one of hourglass, backbone"),
        ("padding_size", 0, "padding_size=0: must be an integer >= 1"),
        ("image_height", 100, "image_height=100: must be a positive multiple of 32"),
        ("image_width", 48, "image_width=48: must be a positive multiple of 32"),
        ("t_ref", 0, "t_ref=0: must be an integer >= 1"),
        ("hourglass_bias", 1, "hourglass_bias=1: must be True or False"),
        ("roi_size", 6, "roi_size=6: must be <= 5"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object, message: str) -> None:
    with pytest.raises(StudyError) as raised:
        ModelConfig(**{field: value})  # type: ignore[arg-type]
    text = str(raised.value)
    assert message in text
    assert "\n" not in text


def test_config_accepts_both_scene_sizes_and_derives_map_size() -> None:
    for height, width in SIZES:
        config = ModelConfig(image_height=height, image_width=width)
        assert (config.feature_height, config.feature_width) == (height // 4, width // 4)
        assert config.spatial_scale == 0.25
        assert config.size_multiple == 32


# ---------------------------------------------------------------- hourglass input knob


STEM_PARTS = ("stem_conv", "stem_norm", "stem_block1", "stem_block2", "stem_block3")


def stem_call_counter(model: RPCIN) -> dict[str, int]:
    calls = {name: 0 for name in STEM_PARTS}
    for name in STEM_PARTS:
        def hook(module: nn.Module, args: object, output: object, name: str = name) -> None:
            calls[name] += 1
        getattr(model.backbone, name).register_forward_hook(hook)
    return calls


@pytest.mark.parametrize("kind", ["zeros", "ones", "fixed_random", "random"])
def test_synthetic_inputs_never_run_the_stem(kind: str) -> None:
    model = build(hourglass_input=kind)
    calls = stem_call_counter(model)
    frames, boxes = make_inputs(2, 3, 64, 64)
    model(frames, boxes, 2).square().sum().backward()
    assert all(count == 0 for count in calls.values()), calls
    stem_params = [p for name in STEM_PARTS for p in getattr(model.backbone, name).parameters()]
    assert stem_params and all(p.grad is None for p in stem_params)
    # The hourglass itself does get gradient: the knob replaces only its input.
    assert all(p.grad is not None for p in model.backbone.hourglass.parameters())


def test_visual_input_runs_the_stem_once_per_forward() -> None:
    model = build()
    calls = stem_call_counter(model)
    frames, boxes = make_inputs(2, 3, 64, 64)
    model(frames, boxes, 2).square().sum().backward()
    assert all(count == 1 for count in calls.values()), calls
    assert all(p.grad is not None for p in model.backbone.stem_conv.parameters())


@pytest.mark.parametrize(("kind", "value"), [("zeros", 0.0), ("ones", 1.0)])
def test_constant_inputs_are_constant_maps_of_stem_shape(kind: str, value: float) -> None:
    model = build(hourglass_input=kind, image_height=96, image_width=192)
    frames, _ = make_inputs(2, 1, 96, 192)
    hg_in = model.feature_maps(frames[:, 0])["hourglass_input"]
    assert hg_in.shape == (2, 64, 24, 48)
    assert torch.equal(hg_in, torch.full_like(hg_in, value))


def test_fixed_random_is_fixed_saved_and_seeded() -> None:
    model = build(hourglass_input="fixed_random", seed=0)
    frames, boxes = make_inputs(3, 3, 64, 64)
    first = model.feature_maps(frames[:, 0])["hourglass_input"]
    second = model.feature_maps(frames[:, 1])["hourglass_input"]
    assert first.shape == (3, 64, 16, 16)
    assert torch.equal(first, second)  # same across forwards ...
    assert torch.equal(first[0], first[2])  # ... and across samples
    expected = torch.randn((64, 16, 16), generator=torch.Generator().manual_seed(0))
    assert torch.equal(first[0], expected)  # drawn from Generator().manual_seed(config.seed)

    state = model.state_dict()
    assert "backbone.fixed_input" in state
    buffer = io.BytesIO()
    torch.save(state, buffer)
    other_seed = RPCIN(ModelConfig(hourglass_input="fixed_random", seed=1))
    assert not torch.equal(other_seed.backbone.fixed_input, model.backbone.fixed_input)  # seeds differ
    buffer.seek(0)
    other_seed.load_state_dict(torch.load(buffer))
    assert torch.equal(other_seed.backbone.fixed_input, model.backbone.fixed_input)
    model.eval(), other_seed.eval()
    with torch.no_grad():
        assert torch.equal(model(frames, boxes, 2), other_seed(frames, boxes, 2))


def test_only_fixed_random_has_an_input_buffer() -> None:
    for kind in HOURGLASS_INPUTS:
        has_buffer = "backbone.fixed_input" in build(hourglass_input=kind).state_dict()
        assert has_buffer == (kind == "fixed_random")


def test_random_input_is_fresh_every_forward() -> None:
    model = build(hourglass_input="random")
    frames, _ = make_inputs(2, 1, 64, 64)
    first = model.feature_maps(frames[:, 0])["hourglass_input"]
    second = model.feature_maps(frames[:, 0])["hourglass_input"]
    assert first.shape == (2, 64, 16, 16)
    assert not torch.equal(first, second)
    assert not torch.equal(first[0], first[1])
    assert abs(first.mean().item()) < 0.05 and abs(first.std().item() - 1) < 0.05  # standard normal


def old_global_random_input(shape: tuple[int, ...]) -> torch.Tensor:
    """What the `random` input drew before the model owned a generator: torch's global RNG."""
    return torch.randn(shape).contiguous(memory_format=torch.channels_last)


def test_owned_generator_reproduces_the_global_rng_draws() -> None:
    model = build(hourglass_input="random").train()
    frames, boxes = make_inputs(2, 3, 64, 64)
    seed = 41
    model.reseed_random_input(seed)
    state_before = torch.get_rng_state()
    with torch.no_grad():
        owned = [model.features(frames.flatten(0, 1), frames_per_sample=4) for _ in range(2)]
    assert torch.equal(torch.get_rng_state(), state_before)  # the model leaves the global RNG alone

    torch.manual_seed(seed)
    with torch.no_grad():
        backbone = model.backbone
        old = [backbone.head(backbone.hourglass(old_global_random_input((8, 64, 16, 16)))) for _ in range(2)]
    assert torch.equal(owned[0], old[0]) and torch.equal(owned[1], old[1])


def test_random_input_is_seeded_from_the_run_seed() -> None:
    frames, _ = make_inputs(2, 1, 64, 64)
    torch.manual_seed(0)
    model = RPCIN(ModelConfig(hourglass_input="random", seed=5))
    drawn = model.feature_maps(frames[:, 0])["hourglass_input"]
    generator = torch.Generator().manual_seed(random_input_seed(5, "train"))
    assert torch.equal(drawn, torch.randn((2, 64, 16, 16), generator=generator))
    # The global seed (weights) does not decide the maps: only ModelConfig.seed does.
    torch.manual_seed(1234)
    again = RPCIN(ModelConfig(hourglass_input="random", seed=5)).feature_maps(frames[:, 0])["hourglass_input"]
    assert torch.equal(drawn, again)


def test_random_input_stream_is_saved_and_resumes_exactly() -> None:
    frames, _ = make_inputs(2, 1, 64, 64)
    model = build(hourglass_input="random")
    model.feature_maps(frames[:, 0])  # advance the stream past its seed
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    expected = model.feature_maps(frames[:, 0])["hourglass_input"]

    resumed = RPCIN(ModelConfig(hourglass_input="random", seed=7))
    buffer.seek(0)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert torch.equal(resumed.feature_maps(frames[:, 0])["hourglass_input"], expected)
    assert "backbone.random_maps._extra_state" in model.state_dict()
    assert all("random_maps" not in key for key in build().state_dict())  # only `random` input carries it


def test_reseed_restarts_the_stream_and_is_a_no_op_for_other_inputs() -> None:
    frames, _ = make_inputs(2, 1, 64, 64)
    model = build(hourglass_input="random")
    model.reseed_random_input(random_input_seed(0, "eval"))
    first = model.feature_maps(frames[:, 0])["hourglass_input"]
    model.reseed_random_input(random_input_seed(0, "eval"))
    assert torch.equal(model.feature_maps(frames[:, 0])["hourglass_input"], first)
    visual = build()
    visual.reseed_random_input(3)
    assert visual.backbone.random_maps is None


@pytest.mark.parametrize("dist", ["normal", "uniform"])
def test_random_share_decides_which_frames_share_a_map(dist: str) -> None:
    frames, boxes = make_inputs(3, 3, 64, 64)  # 3 samples x 4 reference frames
    maps = {}
    for share in ("frame", "sample", "batch"):
        model = build(hourglass_input="random", random_share=share, random_dist=dist)
        seen: list[torch.Tensor] = []
        model.backbone.hourglass.register_forward_hook(lambda m, a, o: seen.append(a[0]))
        model(frames, boxes, 2)
        maps[share] = seen[0].view(3, 4, 64, 16, 16)  # [B, T, C, h, w]
        assert seen[0].is_contiguous(memory_format=torch.channels_last)
    frame, sample, batch = maps["frame"], maps["sample"], maps["batch"]
    assert len({tuple(frame[b, t].flatten()[:4].tolist()) for b in range(3) for t in range(4)}) == 12
    assert all(torch.equal(sample[b, t], sample[b, 0]) for b in range(3) for t in range(4))
    assert not torch.equal(sample[0, 0], sample[1, 0])
    assert all(torch.equal(batch[b, t], batch[0, 0]) for b in range(3) for t in range(4))
    # Every share draws from the same stream, so the first map is the same draw.
    assert torch.equal(frame[0, 0], sample[0, 0]) and torch.equal(frame[0, 0], batch[0, 0])
    values = frame.flatten()
    if dist == "uniform":
        assert values.min() >= 0 and values.max() < 1 and abs(values.mean().item() - 0.5) < 0.02
    else:
        assert values.min() < 0 and abs(values.std().item() - 1) < 0.02


def test_sample_share_needs_whole_samples() -> None:
    model = build(hourglass_input="random", random_share="sample")
    frames, _ = make_inputs(2, 1, 64, 64)
    with pytest.raises(StudyError, match="frames_per_sample=4: must divide the 6 frames"):
        model.features(frames.flatten(0, 1)[:6], frames_per_sample=4)
    # Without frames_per_sample every frame is its own sample.
    maps = model.feature_maps(frames[:, 0])["hourglass_input"]
    assert not torch.equal(maps[0], maps[1])


def test_fixed_random_follows_random_dist() -> None:
    model = RPCIN(ModelConfig(hourglass_input="fixed_random", random_dist="uniform", seed=3))
    expected = torch.rand((64, 16, 16), generator=torch.Generator().manual_seed(3))
    assert torch.equal(model.backbone.fixed_input, expected)


# ---------------------------------------------------------------- padding knobs


@pytest.mark.parametrize("mode", PADDING_MODES)
def test_padding_mode_sets_exactly_the_hourglass_3x3_convs(mode: str) -> None:
    model = build(padding_mode=mode)
    hourglass_3x3 = [m for m in hourglass_convs(model) if m.kernel_size == (3, 3)]
    assert len(hourglass_3x3) == 10  # one per bottleneck, 10 blocks at depth 3
    assert all(m.padding_mode == mode and m.padding == (1, 1) for m in hourglass_3x3)
    assert all(m.padding_mode == "zeros" for m in convs_outside_hourglass(model))
    assert all(m.padding_mode == "zeros" for m in hourglass_convs(model) if m.kernel_size == (1, 1))


@pytest.mark.parametrize("mode", PADDING_MODES)
def test_backbone_padding_scope_sets_every_padded_backbone_conv(mode: str) -> None:
    model = build(padding_mode=mode, padding_scope="backbone")
    backbone_convs = [m for m in model.backbone.modules() if isinstance(m, nn.Conv2d)]
    padded = [m for m in backbone_convs if m.kernel_size != (1, 1)]
    # 10 hourglass blocks + 3 stem blocks + the head block, each with one 3x3 conv, and the 7x7 stem conv.
    assert len(padded) == 15 and model.backbone.stem_conv in padded
    assert all(m.padding_mode == mode for m in padded)
    assert all(m.padding == (0, 0) for m in backbone_convs if m.kernel_size == (1, 1))
    outside = [m for m in model.modules() if isinstance(m, nn.Conv2d) and m not in backbone_convs]
    assert outside and all(m.padding_mode == "zeros" for m in outside)  # object states and interactions
    frames, boxes = make_inputs(2, 3, 64, 64)
    assert model(frames, boxes, 2).shape == (2, 2, 3, 4)
    # Same weights as the hourglass-scope model: the scope changes padding only.
    assert build(padding_mode=mode).state_dict().keys() == model.state_dict().keys()


def published_hourglass(hourglass: HourglassModule, x: torch.Tensor) -> torch.Tensor:
    """The published recursion: no extra padding, upsampling by scale_factor=2."""

    def level(index: int, inp: torch.Tensor) -> torch.Tensor:
        upper = hourglass.upper[index](inp)
        lower = hourglass.lower_in[index](F.max_pool2d(inp, 2, stride=2))
        lower = level(index + 1, lower) if index + 1 < hourglass.depth else hourglass.innermost(lower)
        return upper + F.interpolate(hourglass.lower_out[index](lower), scale_factor=2)

    return level(0, x)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("mode", PADDING_MODES)
def test_padding_size_one_is_the_plain_network_bit_for_bit(mode: str, size: tuple[int, int]) -> None:
    model = build(padding_mode=mode, image_height=size[0], image_width=size[1]).eval()
    frames, _ = make_inputs(2, 1, *size)
    with torch.no_grad():
        hg_in = model.backbone.hourglass_input(frames[:, 0])
        assert torch.equal(model.backbone.hourglass(hg_in), published_hourglass(model.backbone.hourglass, hg_in))


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("mode", PADDING_MODES)
def test_padding_size_pads_the_hourglass_and_keeps_the_map(mode: str, size: tuple[int, int]) -> None:
    height, width = size
    plain = build(padding_mode=mode, image_height=height, image_width=width).eval()
    frames, _ = make_inputs(1, 1, height, width)
    with torch.no_grad():
        reference = plain.hourglass_output(frames[:, 0])
    for p in (1, 2, 3, 4):
        padded = RPCIN(ModelConfig(padding_mode=mode, padding_size=p, image_height=height, image_width=width))
        padded.load_state_dict(plain.state_dict())  # same weights: padding_size adds none
        padded.eval()
        seen: list[tuple[int, ...]] = []
        padded.backbone.hourglass.upper[0].register_forward_hook(lambda m, a, o: seen.append(tuple(a[0].shape)))
        with torch.no_grad():
            out = padded.hourglass_output(frames[:, 0])
            features = padded.features(frames[:, 0])
        assert seen[0] == (1, 64, height // 4 + 2 * (p - 1), width // 4 + 2 * (p - 1))
        assert out.shape == reference.shape == (1, 64, height // 4, width // 4)
        assert features.shape == (1, 64, height // 4, width // 4)
        if p == 1:
            assert torch.equal(out, reference)
        else:
            assert not torch.allclose(out, reference, atol=1e-4)


def test_extra_padding_uses_the_padding_mode() -> None:
    model = build(padding_mode="circular", padding_size=3)
    x = torch.arange(2 * 64 * 16 * 16, dtype=torch.float32).view(2, 64, 16, 16)
    seen: list[torch.Tensor] = []
    model.backbone.hourglass.upper[0].register_forward_hook(lambda m, a, o: seen.append(a[0]))
    with torch.no_grad():
        model.backbone.hourglass(x)
    assert torch.equal(seen[0], F.pad(x, (2, 2, 2, 2), mode="circular"))


# ---------------------------------------------------------------- bias and norm knobs


def test_hourglass_bias_false_removes_exactly_the_hourglass_conv_biases() -> None:
    with_bias, without_bias = build(), build(hourglass_bias=False)
    inside = hourglass_convs(without_bias)
    assert len(inside) == 30  # 10 bottlenecks x 3 convs, no projections (64 -> 64 everywhere)
    assert all(m.bias is None for m in inside)
    assert all(m.bias is not None for m in hourglass_convs(with_bias))
    assert all(m.bias is not None for m in convs_outside_hourglass(without_bias))
    removed = sum(m.out_channels for m in inside)
    assert count_parameters(with_bias) - count_parameters(without_bias) == removed
    # Norm layers keep their affine shift: only conv biases are the knob.
    assert all(m.bias is not None for m in without_bias.modules() if isinstance(m, nn.BatchNorm2d))


def test_group_norm_replaces_every_batch_norm_with_8_groups() -> None:
    batch_model, group_model = build(), build(norm="group")
    batch_norms = {n: m for n, m in batch_model.named_modules() if isinstance(m, nn.BatchNorm2d)}
    group_norms = {n: m for n, m in group_model.named_modules() if isinstance(m, nn.GroupNorm)}
    assert len(batch_norms) == 44
    assert set(batch_norms) == set(group_norms)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in group_model.modules())
    for name, gn in group_norms.items():
        assert gn.num_groups == 8 and gn.num_channels == batch_norms[name].num_features
    assert count_parameters(batch_model) == count_parameters(group_model)


@pytest.mark.parametrize(
    "knobs", [{"padding_mode": "reflect"}, {"padding_size": 3}, {"hourglass_input": "zeros"}, {"norm": "group"}]
)
def test_weight_preserving_knobs_keep_the_state_dict_layout(knobs: dict) -> None:
    default = build().state_dict()
    other = build(**knobs).state_dict()
    parameters = {k: v.shape for k, v in default.items() if "running" not in k and "num_batches" not in k}
    assert {k: v.shape for k, v in other.items() if k in parameters} == parameters


# ---------------------------------------------------------------- interaction network


def slow_block(block: InteractionBlock, states: torch.Tensor) -> torch.Tensor:
    """Explicit double loop over balls i and partners j != i."""
    batch, num_balls = states.shape[:2]
    out = torch.empty_like(states)
    for b in range(batch):
        for i in range(num_balls):
            s_i = states[b, i : i + 1]
            relation = torch.zeros_like(s_i)
            for j in range(num_balls):
                if j != i:
                    relation = relation + F.relu(block.relation(torch.cat([s_i, states[b, j : j + 1]], dim=1)))
            own = F.relu(block.self_dynamics(s_i))
            affected = F.relu(block.affector(own + relation))
            out[b, i] = F.relu(block.aggregator(torch.cat([affected, s_i], dim=1)))[0]
    return out


def slow_rollout(model: RPCIN, states: torch.Tensor, num_steps: int) -> torch.Tensor:
    window = list(states.unbind(1))
    predicted = []
    for _ in range(num_steps):
        outputs = torch.cat([slow_block(blk, s) for blk, s in zip(model.interactions, window)], dim=2)
        nxt = F.relu(model.predictor(outputs.flatten(0, 1))).view_as(window[0])
        predicted.append(nxt)
        window = window[1:] + [nxt]
    return torch.stack(predicted, dim=1)


@pytest.mark.parametrize("num_balls", [1, 2, 3, 5])
def test_batched_pair_relation_equals_double_loop(num_balls: int) -> None:
    torch.manual_seed(1)
    block = InteractionBlock(64)
    states = torch.randn(2, num_balls, 64, 3, 3).relu()
    with torch.no_grad():
        assert torch.allclose(block(states), slow_block(block, states), atol=1e-5, rtol=0)


@pytest.mark.parametrize("num_balls", [1, 3, 4])
def test_fused_rollout_equals_double_loop(num_balls: int) -> None:
    model = build(seed=2)
    states = torch.randn(2, 4, num_balls, 64, 3, 3, generator=torch.Generator().manual_seed(3)).relu()
    with torch.no_grad():
        fused = model.rollout(states, 5)
        slow = slow_rollout(model, states, 5)
        direct = model.rollout_reference(states, 5)
    assert fused.shape == (2, 5, num_balls, 64, 3, 3)
    assert (fused - slow).abs().max().item() < 1e-5
    assert (direct - slow).abs().max().item() < 1e-5


def test_fused_rollout_gradients_match_the_direct_convs() -> None:
    model = build(seed=4)
    states = torch.randn(2, 4, 3, 64, 3, 3, generator=torch.Generator().manual_seed(5)).relu()
    weights = torch.randn(2, 6, 3, 64, 3, 3, generator=torch.Generator().manual_seed(6))
    params = list(model.interactions.parameters()) + list(model.predictor.parameters())
    grads = {}
    for name, rollout in (("fused", model.rollout), ("direct", model.rollout_reference)):
        leaf = states.clone().requires_grad_()
        grads[name] = torch.autograd.grad((rollout(leaf, 6) * weights).sum(), params + [leaf])
    for fused, direct in zip(grads["fused"], grads["direct"]):
        scale = direct.abs().max().item() + 1e-12
        assert (fused - direct).abs().max().item() <= 1e-4 * scale


def padded_correlation(taps: torch.Tensor, signal: torch.Tensor) -> torch.Tensor:
    padded = F.pad(signal, (1, 1))
    return torch.stack([(taps * padded[j : j + 3]).sum() for j in range(len(signal))])


@pytest.mark.parametrize("algorithm", ["winograd-1", "winograd-2", "winograd-3", "winograd-4", "winograd-5", "rank4"])
def test_fast_1d_algorithms_compute_the_padded_correlation(algorithm: str) -> None:
    if algorithm == "rank4":
        size, (input_t, kernel_t, output_t) = 3, same_conv3_rank4()
        assert input_t.shape == (4, 3)  # four products, one fewer than Winograd F(3, 3)
    else:
        size = int(algorithm.split("-")[1])
        input_t, kernel_t, output_t = winograd_matrices(size)
        assert input_t.shape == (size + 2, size)
    generator = torch.Generator().manual_seed(size)
    for _ in range(5):
        taps = torch.randn(3, dtype=torch.float64, generator=generator)
        signal = torch.randn(size, dtype=torch.float64, generator=generator)
        fast = output_t @ ((kernel_t @ taps) * (input_t @ signal))
        assert torch.allclose(fast, padded_correlation(taps, signal), atol=1e-12)


@pytest.mark.parametrize("size", [2, 3, 4])
def test_fast_2d_transforms_match_conv2d(size: int) -> None:
    input_2d, kernel_2d, output_2d = conv3x3_transforms(size)
    frequencies = 16 if size == 3 else (size + 2) ** 2
    assert input_2d.shape == (frequencies, size * size) and output_2d.shape == (size * size, frequencies)
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(5, 8, size, size, dtype=torch.float64, generator=generator)
    w = torch.randn(6, 8, 3, 3, dtype=torch.float64, generator=generator)
    transformed = torch.einsum("fp,ncp->fnc", input_2d, x.flatten(2))  # [F, n, I]
    kernel = torch.einsum("ft,oit->fio", kernel_2d, w.flatten(2))  # [F, I, O]
    out = torch.einsum("pf,fno->nop", output_2d, torch.bmm(transformed, kernel)).view(5, 6, size, size)
    assert torch.allclose(out, F.conv2d(x, w, padding=1), atol=1e-10)


def test_fused_rollout_handles_other_state_sizes() -> None:
    model = build(seed=12, roi_size=2)
    states = torch.randn(1, 4, 3, 64, 2, 2, generator=torch.Generator().manual_seed(13)).relu()
    with torch.no_grad():
        assert (model.rollout(states, 3) - slow_rollout(model, states, 3)).abs().max().item() < 1e-5


# ---------------------------------------------------------------- equivariance


@pytest.mark.parametrize("num_balls", [3, 6])
def test_predictions_are_permutation_equivariant_over_balls(num_balls: int) -> None:
    model = build(seed=7).eval()
    frames, boxes = make_inputs(2, num_balls, 64, 64, seed=8)
    permutation = torch.randperm(num_balls, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        pred = model(frames, boxes, 6)
        permuted = model(frames, boxes[:, :, permutation], 6)
        states = model.encode(frames, boxes)  # [B, T, N, C, S, S]
        permuted_states = model.encode(frames, boxes[:, :, permutation])
    assert torch.allclose(permuted, pred[:, :, permutation], atol=1e-6, rtol=0)
    assert torch.allclose(permuted_states, states[:, :, permutation], atol=1e-6, rtol=0)
    # Not trivially satisfied: balls differ by far more than the tolerance, so a mix-up would show.
    assert (pred[:, :, 0] - pred[:, :, 1]).abs().max().item() > 2e-5
    assert (states[:, :, 0] - states[:, :, 1]).abs().max().item() > 1e-3


def test_prediction_depends_on_where_boxes_are() -> None:
    model = build(seed=10).eval()
    frames, boxes = make_inputs(1, 3, 64, 64, seed=11)
    with torch.no_grad():
        moved = boxes.clone()
        moved[..., [0, 2]] += 8.0
        assert not torch.allclose(model(frames, boxes, 2), model(frames, moved, 2), atol=1e-5)


def test_config_is_kept_and_copyable() -> None:
    config = ModelConfig(hourglass_input="random", padding_mode="reflect")
    model = RPCIN(config)
    assert model.config == config
    assert dataclasses.replace(config, seed=3).seed == 3
