"""The CPU's one-pass render (scratch image + streaming copy) against the parallel fill-then-render form, byte for byte."""

from __future__ import annotations

import pytest
import torch

from kernels import BilliardSim, SceneConfig, preset, split_stream

OUTPUTS = ("pixels", "pixels_float", "ball_mask")

CROWDED = SceneConfig(
    height=37, width=50, num_balls=7, radius=3.0, border_range=(0, 6), bar_center_range=(20, 30),
    colors=((1.0, 0.0, 0.0), (0.5, 0.7, 0.2), (0.0, 1.0, 1.0), (0.3, 0.3, 0.9)),
)
"""Overlapping balls, colours off {0, 1} (the exp path), odd sizes: frames of 37 * 50 * 3 bytes are not 16-aligned."""

CONFIGS = {"simb": preset("simb"), "simb-border": preset("simb-border"), "simb-split": preset("simb-split"),
           "crowded": CROWDED}


def run_both(cfg, scenes, frames, streaming, seed=3, slots=None):
    """The same scenes rendered by the one-pass and the parallel form: two FrameBuffers."""
    out = []
    for one_pass in (True, False):
        sim = BilliardSim(cfg, scenes, frames=frames, outputs=OUTPUTS, one_pass=one_pass)
        if one_pass:
            sim.streaming_stores = streaming
            if slots is not None:
                # A slot per scene, as on a device whose threads run at once: each thread must use its own.
                H, W = cfg.height, cfg.width
                sim._scratch_pixels = torch.zeros(slots, H, W, 3, dtype=torch.uint8)
                sim._scratch_float = torch.zeros(slots, 3, H, W, dtype=torch.float32)
                sim._scratch_mask = torch.zeros(slots, H, W, dtype=torch.uint8)
                sim._make_views()
        sim.reset(seed, split_stream("train"), torch.arange(scenes))
        assert len(sim.failed_scenes()) == 0
        out.append(sim.run())
    return out


def assert_same(a, b):
    for key in ("boxes", "position", "velocity", *OUTPUTS):
        x, y = getattr(a, key), getattr(b, key)
        assert torch.equal(x, y), f"{key}: {(x != y).sum().item()} of {x.numel()} values differ"


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("streaming", [True, False])
def test_one_pass_equals_fill_then_render(name, streaming):
    cfg = CONFIGS[name]
    a, b = run_both(cfg, scenes=96, frames=12, streaming=streaming)
    assert_same(a, b)
    # Not vacuous: balls were drawn, and backgrounds with borders are grey.
    assert int(a.pixels.max()) == 255 and int(a.ball_mask.max()) >= 1


def test_crowded_scenes_exercise_overlaps():
    """The crowded config really has pixels that two balls reach (the summed path), so the comparison covers it."""
    sim = BilliardSim(CROWDED, 96, frames=1, outputs=("pixels",))
    sim.reset(3, split_stream("train"), torch.arange(96))
    d = sim.state_position[:, :, None, :] - sim.state_position[:, None, :, :]  # [B, N, N, 2]
    close = (d.norm(dim=-1) < 2 * 1.6 * CROWDED.radius).sum() - 96 * CROWDED.num_balls
    assert int(close) > 0


@pytest.mark.parametrize("name", ["simb-split", "crowded"])
def test_one_slot_per_scene_gives_the_same_bytes(name):
    cfg = CONFIGS[name]
    a, b = run_both(cfg, scenes=40, frames=5, streaming=True, slots=40)
    assert_same(a, b)


def test_streaming_threshold_follows_buffer_size():
    cfg = preset("simb")
    assert not BilliardSim(cfg, 4, frames=1).streaming_stores  # an env's single frame: stays in cache
    big = BilliardSim(cfg, 64, frames=100)  # 79 MB of pixels: written past the caches
    assert big.streaming_stores and big.one_pass


def test_partial_reset_then_render_matches_parallel_form():
    """An env's pattern: frames=1, render after masked resets; unmasked scenes keep their backgrounds in both forms."""
    cfg = preset("simb-split")
    sims = [BilliardSim(cfg, 32, frames=1, outputs=OUTPUTS, one_pass=p) for p in (True, False)]
    mask = torch.arange(32) % 3 == 0
    for sim in sims:
        sim.reset(1, split_stream("train"), torch.arange(32))
        sim.render(0)
        sim.step()
        sim.reset(1, split_stream("train"), torch.arange(32), episode=torch.ones(32, dtype=torch.int32), mask=mask)
        sim.render(0)
    assert_same(sims[0].buffers, sims[1].buffers)


@pytest.mark.slow
def test_buffers_past_2_gib():
    """2048 x 100 SimB frames are 2.5 GB of pixels: past a 32-bit byte index, which the one-pass copy must not use."""
    cfg = preset("simb")
    B, T = 2048, 100
    sim = BilliardSim(cfg, B, frames=T, outputs=("pixels",))
    assert sim.buffers.pixels.numel() > 2**31
    sim.reset(0, split_stream("train"), torch.arange(B))
    start = (sim.state_position.clone(), sim.state_velocity.clone(), sim.borders.clone(), sim.bar_center.clone())
    sim.run()
    # The last scenes' frames, whose bytes lie past 2**31, against the parallel form from the same start.
    tail = slice(B - 8, B)
    check = BilliardSim(cfg, 8, frames=T, outputs=("pixels",), one_pass=False)
    check.set_state(start[0][tail], start[1][tail], start[2][tail], start[3][tail])
    check.run()
    assert torch.equal(sim.buffers.pixels[tail], check.buffers.pixels)
    assert torch.equal(sim.buffers.boxes[tail], check.buffers.boxes)
