"""The exact 8-bit table of the ball profile (profile_level) against exp, and the render paths that use it."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
import torch
import warp as wp

import reference as ref
from kernels import BilliardSim, SceneConfig, preset, split_stream
from kernels.warp_kernels import profile_table as K
from kernels.simulator import init_warp


@wp.kernel
def _levels(
    q: wp.array(dtype=wp.float64),
    lut_scale: wp.float64,
    lut: wp.array(dtype=wp.vec2d),
    q_visible: wp.float64,
    by_table: wp.array(dtype=wp.int32),
    by_exp: wp.array(dtype=wp.int32),
    seen_by_table: wp.array(dtype=wp.int32),
    seen_by_exp: wp.array(dtype=wp.int32),
):
    """Level and visibility of each q by the table and by the exp path's own arithmetic (Warp's exp)."""
    k = wp.tid()
    x = q[k]
    by_table[k] = K.profile_level(x, lut_scale, lut)
    x2 = x * x
    g = wp.exp(-(x2 * x2))
    by_exp[k] = wp.int32(wp.floor(wp.min(g, wp.float64(1.0)) * wp.float64(255.0) + wp.float64(0.5)))
    seen_by_table[k] = wp.where(x < q_visible, 1, 0)
    seen_by_exp[k] = wp.where(g < wp.float64(1.0) / wp.float64(510.0), 0, 1)


def _run_levels(q: np.ndarray):
    init_warp()
    t = K.profile_tables()
    n = len(q)
    outs = [wp.zeros(n, dtype=wp.int32) for _ in range(4)]
    lut = wp.array(t["cells"], dtype=wp.vec2d)
    wp.launch(_levels, dim=n, inputs=[wp.array(q, dtype=wp.float64), t["scale"], lut, t["q_visible"]], outputs=outs)
    return [o.numpy() for o in outs]


def _ulp_neighbours(points, spread: int) -> np.ndarray:
    """Every float64 within `spread` ulps of each point."""
    bits = np.array([struct.unpack("<q", struct.pack("<d", p))[0] for p in points], dtype=np.int64)
    near = (bits[:, None] + np.arange(-spread, spread + 1)[None]).ravel()
    return near.view(np.float64)


def test_table_equals_numpy_round_on_random_q():
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.uniform(0.0, 2.56, 3_000_000), rng.uniform(0.0, 4.0, 500_000), [0.0, 1.0, 2.56, 4.0]])
    by_table, _, seen_by_table, _ = _run_levels(q)
    expect = np.round(255.0 * np.exp(-(q**4))).astype(np.int64)  # numpy's exp and round-half-even
    np.testing.assert_array_equal(by_table, expect)
    np.testing.assert_array_equal(seen_by_table, (np.exp(-(q**4)) >= 1.0 / 510.0).astype(np.int32))


def test_table_equals_exp_path_at_every_threshold():
    """Bit for bit against the kernel's own exp arithmetic, within 200 ulps of every threshold and on a dense grid."""
    t = K.profile_tables()
    thresholds = [c[0] for c in t["cells"] if math.isfinite(c[0])] + [t["q_visible"], t["q_zero"]]
    assert len(thresholds) == 255 + 2
    q = np.concatenate([_ulp_neighbours(thresholds, 200), np.linspace(0.0, 3.0, 1_000_001)])
    by_table, by_exp, seen_by_table, seen_by_exp = _run_levels(q)
    np.testing.assert_array_equal(by_table, by_exp)
    np.testing.assert_array_equal(seen_by_table, seen_by_exp)
    # Every level 0..255 occurs, and the host reference agrees.
    assert set(by_exp.tolist()) == set(range(256))
    # The host reference the table was built from (math.exp) is the same function as Warp's CPU exp.
    near = q[: len(q) - 1_000_001]
    for k in range(0, len(near), 97):
        assert K.profile_level_exact(float(near[k])) == by_exp[k]
    # One threshold per cell at most; the last cell is level 0 throughout.
    assert t["cells"][-1] == (math.inf, 0.0)


def _touching_scenes(cfg: SceneConfig, scenes: int, seed: int) -> BilliardSim:
    """Scenes whose balls start in touching or overlapping pairs (centres 1.6 r to 2.4 r apart), all moving."""
    rng = np.random.default_rng(seed)
    N, r = cfg.num_balls, cfg.radius
    pos = np.zeros((scenes, N, 2))
    for s in range(scenes):
        for i in range(N):
            if i % 2 == 1:
                ang = rng.uniform(0, 2 * np.pi)
                pos[s, i] = pos[s, i - 1] + rng.uniform(1.6, 2.4) * r * np.array([np.cos(ang), np.sin(ang)])
            else:
                pos[s, i] = rng.uniform(3 * r, [cfg.width - 3 * r, cfg.height - 3 * r])
    pos[..., 0] = np.clip(pos[..., 0], r, cfg.width - 1 - r)
    pos[..., 1] = np.clip(pos[..., 1], r, cfg.height - 1 - r)
    vel = rng.normal(0, 1.0, (scenes, N, 2))
    sim = BilliardSim(cfg, scenes, frames=6, outputs=("pixels", "pixels_float", "ball_mask"))
    sim.set_state(torch.from_numpy(pos), torch.from_numpy(vel))
    return sim


@pytest.mark.parametrize("cfg", [
    preset("simb"),
    SceneConfig(height=32, width=40, num_balls=6, radius=2.5),
    SceneConfig(height=32, width=32, num_balls=4, radius=1.7, colors=((1, 0, 0), (1, 1, 0), (1, 0.5, 0), (0, 0, 0))),
], ids=["simb", "six", "mixed_colours"])
def test_touching_balls_match_reference(cfg):
    S = 96
    sim = _touching_scenes(cfg, S, seed=1)
    pos0 = sim.state_position.numpy().copy()
    pos, vel = [pos0], sim.state_velocity.numpy().copy()
    p = pos0
    for _ in range(sim.frames - 1):
        p, vel = ref.step_frame(cfg, p, vel, sim.borders.numpy(), sim.bar_center.numpy())
        pos.append(p)
    fb = sim.run()
    pixels = fb.pixels.numpy().astype(int)
    mask0 = np.zeros((cfg.height, cfg.width), np.uint8)
    mismatched = 0
    overlapping = 0
    for s in range(S):
        for t in range(sim.frames):
            expect = ref.to_u8(ref.render(cfg, pos[t][s], mask0)).astype(int)
            diff = np.abs(pixels[s, t] - expect)
            assert diff.max() <= 1, (s, t)
            mismatched += int((diff > 0).sum())
            d = np.linalg.norm(pos[t][s][:, None] - pos[t][s][None], axis=-1) + np.eye(cfg.num_balls) * 1e9
            overlapping += int(d.min() < 3.2 * cfg.radius)
    assert overlapping > S  # the discs of some pairs meet in most frames
    assert mismatched <= 1e-5 * pixels.size


def test_table_path_is_bit_identical_to_exp_path():
    """The same scenes with unit colours (table) and with a 1e-300 nudge in a zero channel (exp path for every pixel
    of those balls: the nudged channel still rounds to 0) give the same bytes in every output."""
    base = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 1.0, 0.0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    nudged = tuple(
        tuple(1e-300 if k == list(col).index(0.0) else ch for k, ch in enumerate(col)) if 0.0 in col else col
        for col in base
    )
    assert sum(a != b for a, b in zip(base, nudged)) == 5  # all but white, which has no zero channel
    for cfg in (SceneConfig(height=40, width=40, num_balls=6, radius=2.0, colors=base),
                SceneConfig(height=48, width=48, num_balls=6, radius=2.7, colors=base),
                preset("simb-split").replace(num_balls=6, colors=base)):
        outs = []
        for colors in (base, nudged):
            c = cfg.replace(colors=colors)
            sim = BilliardSim(c, 256, frames=8, outputs=("pixels", "pixels_float", "ball_mask"))
            sim.reset(5, split_stream("train"), torch.arange(256))
            v = torch.from_numpy(np.random.default_rng(2).normal(0, 2.0, (256, c.num_balls, 2)))
            sim.set_state(sim.state_position.clone(), v, sim.borders.clone(), sim.bar_center.clone())
            fb = sim.run()
            outs.append((fb.pixels.clone(), fb.pixels_float.clone(), fb.ball_mask.clone()))
        for a, b in zip(*outs):
            assert torch.equal(a, b)
        assert (outs[0][2] > 0).any()
