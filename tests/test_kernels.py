"""The Warp kernels against the NumPy reference, the golden scenes, and physical invariants over many random scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reference as ref
from kernels import BilliardSim, SimbError, SceneConfig, preset, split_stream

PRESET_NAMES = ["simb", "simb-border", "simb-split"]
VISIBLE_REACH = np.log(510.0) ** (1 / 8)


def make_sim(cfg, scenes, seed=0, split="train", frames=1, outputs=("pixels",), start=0, episode=0):
    sim = BilliardSim(cfg, scenes, frames=frames, outputs=outputs)
    sim.reset(seed, split_stream(split), torch.arange(start, start + scenes), episode)
    assert len(sim.failed_scenes()) == 0
    return sim


def state_trajectory(sim, frames):
    """Float64 state at the start of each frame: [S, T, N, 2] positions and velocities."""
    pos, vel = [sim.state_position.clone()], [sim.state_velocity.clone()]
    for _ in range(frames - 1):
        sim.step()
        pos.append(sim.state_position.clone())
        vel.append(sim.state_velocity.clone())
    return torch.stack(pos, 1).numpy(), torch.stack(vel, 1).numpy()


# --------------------------------------------------------------------------------------------------
# Against the NumPy reference
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_init_matches_reference(name):
    cfg = preset(name)
    seed, S = 11, 200
    sim = make_sim(cfg, S, seed=seed, split="test", episode=3)
    for k in range(S):
        r = ref.init_scene(cfg, seed, split_stream("test"), k, episode=3)
        np.testing.assert_array_equal(sim.borders[k].numpy(), r["borders"])
        assert int(sim.bar_center[k]) == r["bar_center"]
        np.testing.assert_allclose(sim.state_position[k].numpy(), r["position"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(sim.state_velocity[k].numpy(), r["velocity"], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(sim.env_mask[k].numpy(), ref.env_mask(cfg, r["borders"], r["bar_center"]))


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_step_matches_reference_over_100_frames(name):
    cfg = preset(name)
    S, T = 200, 100
    sim = make_sim(cfg, S, seed=5)
    borders, bar = sim.borders.numpy().copy(), sim.bar_center.numpy().copy()
    pos, vel = sim.state_position.numpy().copy(), sim.state_velocity.numpy().copy()
    fb = sim.run(frames=1)  # frame 0 recorded in float32
    worst = np.abs(fb.position[:, 0].numpy() - pos).max()
    for _ in range(T - 1):
        sim.step()
        pos, vel = ref.step_frame(cfg, pos, vel, borders, bar)
        worst = max(worst, np.abs(sim.state_position.numpy() - pos).max(), np.abs(sim.state_velocity.numpy() - vel).max())
    assert worst < 1e-4, worst


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_render_matches_reference(name):
    cfg = preset(name)
    S, T = 24, 12
    sim = make_sim(cfg, S, seed=2, frames=T, outputs=("pixels", "pixels_float", "ball_mask"))
    pos_traj, _ = state_trajectory(make_sim(cfg, S, seed=2), T)
    fb = sim.run()
    pixels = fb.pixels.numpy().astype(int)
    mismatched = 0
    for s in range(S):
        mask = ref.env_mask(cfg, sim.borders[s].numpy(), int(sim.bar_center[s]))
        for t in range(T):
            expect = ref.to_u8(ref.render(cfg, pos_traj[s, t], mask)).astype(int)
            diff = np.abs(pixels[s, t] - expect)
            assert diff.max() <= 1
            mismatched += int((diff > 0).sum())
    assert mismatched <= 1e-5 * pixels.size
    # The float frames are the uint8 frames / 255, channels first.
    np.testing.assert_array_equal(fb.pixels_float.numpy(), (fb.pixels.permute(0, 1, 4, 2, 3).float() / 255).numpy())


def test_bigger_and_other_configs_run():
    cfg = SceneConfig(height=48, width=80, num_balls=7, radius=3.0, masses=(1, 2, 3, 1, 2, 3, 1))
    sim = make_sim(cfg, 32, frames=30, outputs=("pixels", "ball_mask"))
    borders, bar = sim.borders.numpy().copy(), sim.bar_center.numpy().copy()
    pos, vel = sim.state_position.numpy().copy(), sim.state_velocity.numpy().copy()
    for _ in range(30):
        sim.step()
        pos, vel = ref.step_frame(cfg, pos, vel, borders, bar)
    assert np.abs(sim.state_position.numpy() - pos).max() < 1e-6


# --------------------------------------------------------------------------------------------------
# Golden scenes of the published generators
def _golden_run(cfg, P, V, borders=None, bar=None):
    sim = BilliardSim(cfg, P.shape[0], frames=20, outputs=("pixels",))
    to = torch.from_numpy
    sim.set_state(to(P[:, 0]), to(V[:, 0]), None if borders is None else to(borders), None if bar is None else to(bar))
    fb = sim.run()
    pixels = fb.pixels.clone()
    free_run = np.abs(fb.position.numpy() - P[:, :20]).max()
    # Free run over all frames (float64 state), and frame by frame from the stored state.
    sim.set_state(to(P[:, 0]), to(V[:, 0]), None if borders is None else to(borders), None if bar is None else to(bar))
    pos, _ = state_trajectory(sim, P.shape[1])
    per_frame = 0.0
    for t in range(1, P.shape[1]):
        sim.set_state(to(P[:, t - 1]), to(V[:, t - 1]))
        sim.step()
        per_frame = max(per_frame, np.abs(sim.state_position.numpy() - P[:, t]).max(),
                        np.abs(sim.state_velocity.numpy() - V[:, t]).max())
    return pixels, np.abs(pos - P).max(), per_frame, free_run


def test_golden_simb(golden_dir):
    g = np.load(golden_dir / "simb_published.npz")
    pixels, free_err, step_err, f32_err = _golden_run(preset("simb"), g["position"], g["velocity"])
    assert free_err < 1e-8 and step_err < 1e-10 and f32_err < 1e-4
    np.testing.assert_array_equal(pixels[:5].numpy(), g["pixels"])


def test_golden_simb_split(golden_dir):
    g = np.load(golden_dir / "simb_split_published.npz")
    cfg = preset("simb-split-published")
    pixels, free_err, step_err, f32_err = _golden_run(cfg, g["position"], g["velocity"], g["borders"], g["bar_center"])
    assert free_err < 1e-8 and step_err < 1e-10 and f32_err < 1e-4
    np.testing.assert_array_equal(pixels[:5].numpy(), g["pixels"])


@pytest.mark.parametrize("file,name", [("simb_published.npz", "simb"), ("simb_split_published.npz", "simb-split-published")])
def test_golden_initial_states_obey_our_sampling_rules(golden_dir, file, name):
    """Our reading of the published initial-state rules admits every golden scene."""
    g = np.load(golden_dir / file)
    cfg = preset(name)
    P, V = g["position"][:, 0], g["velocity"][:, 0]
    r = cfg.radius
    borders = g["borders"] if "borders" in g else np.zeros((len(P), 4), int)
    speeds = np.linalg.norm(V, axis=-1)  # [S, N]
    assert ((speeds > 0).sum(1) == 1).all()
    moving = speeds.max(1)
    allowed = np.array(cfg.speeds) / (1 + cfg.speed_eps)
    assert np.abs(moving[:, None] - allowed[None]).min(1).max() < 1e-9
    angle = np.degrees(np.arctan2(V[..., 1], V[..., 0]))[speeds > 0] % 360
    assert np.abs(angle / 30 - np.round(angle / 30)).max() < 1e-6
    for s in range(len(P)):
        t, l, b, rt = borders[s]
        x, y = P[s, :, 0] - l, P[s, :, 1] - t
        assert (x >= r).all() and (x <= cfg.width - l - rt - 1 - r).all()
        assert (y >= r).all() and (y <= cfg.height - t - b - 1 - r).all()
        d = np.linalg.norm(P[s, :, None] - P[s, None], axis=-1) + np.eye(3) * 99
        assert d.min() >= 2 * r
        if cfg.has_bar:
            c = g["bar_center"][s]
            assert cfg.bar_center_range[0] <= c <= cfg.bar_center_range[1]
            xa = P[s, :, 0]
            assert not ((xa - r < c - 2) & (c - 2 <= xa + r)).any()
            assert not ((xa - r <= c + 2) & (c + 2 < xa + r)).any()


# --------------------------------------------------------------------------------------------------
# Invariants over thousands of random scenes
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_energy_momentum_containment(name):
    cfg = preset(name)
    S, T = 2000, 100
    sim = make_sim(cfg, S, seed=123)
    pos, vel = state_trajectory(sim, T)  # [S, T, N, 2]
    borders, bar = sim.borders.numpy(), sim.bar_center.numpy()
    ke = (vel**2).sum((-1, -2))  # [S, T]
    np.testing.assert_allclose(ke, ke[:, :1].repeat(T, 1), rtol=1e-12, atol=1e-12)

    # Momentum is kept in every frame in which no ball came near a wall or the bar (ball pairs swap components).
    r, reach = cfg.radius, cfg.radius + 2 * cfg.dt * max(cfg.speeds)
    x0, y0 = borders[:, 1, None, None], borders[:, 0, None, None]
    x1 = cfg.width - borders[:, 3, None, None] - 1
    y1 = cfg.height - borders[:, 2, None, None] - 1
    x, y = pos[..., 0], pos[..., 1]
    near = (x - x0 < reach) | (x1 - x < reach) | (y - y0 < reach) | (y1 - y < reach)  # [S, T, N]
    if cfg.has_bar:
        for edge in (bar - cfg.bar_half, bar + cfg.bar_half):
            near |= np.abs(x - edge[:, None, None]) < reach
    quiet = ~(near[:, :-1] | near[:, 1:]).any(-1)  # [S, T-1]: neither end of the frame near a wall
    mom = vel.sum(-2)  # [S, T, 2]
    dmom = np.abs(mom[:, 1:] - mom[:, :-1]).max(-1)
    assert quiet.sum() > S * (T - 1) // 4  # the check has teeth: most frames are wall-free
    assert dmom[quiet].max() < 1e-9

    # No ball further past a wall line than the published scheme allows: one substep, plus one more in the rare case
    # where a ball-pair exchange right after a wall flip turns it back into the wall for one substep.
    step = cfg.dt * np.linalg.norm(vel, axis=-1).max()
    pen = np.maximum.reduce([x0 + r - x, x - (x1 - r), y0 + r - y, y - (y1 - r)])
    assert pen.max() <= 2 * step + 1e-9
    frac_one_substep = (pen <= cfg.dt * np.abs(vel).max(-1).max() + 1e-9).mean()
    assert frac_one_substep > 0.999
    if cfg.has_bar:
        # No tunnelling through the bar: every ball stays on the side of the bar it started on.
        side = np.sign(x - bar[:, None, None])
        assert (side == side[:, :1]).all()


def test_momentum_and_energy_with_unequal_masses():
    cfg = SceneConfig(height=200, width=200, num_balls=6, radius=4.0, masses=(1.0, 2.0, 0.5, 3.0, 1.5, 1.0))
    sim = make_sim(cfg, 500, seed=9)
    m = np.asarray(cfg.masses)
    # All balls moving, so that collisions happen: a random velocity each, seeded.
    v0 = torch.from_numpy(np.random.default_rng(0).normal(0, 2.0, (500, 6, 2)))
    sim.set_state(sim.state_position.clone(), v0)
    pos, vel = state_trajectory(sim, 60)
    ke = (m[None, None, :, None] * vel**2).sum((-1, -2))
    np.testing.assert_allclose(ke, ke[:, :1].repeat(60, 1), rtol=1e-11)
    x, y = pos[..., 0], pos[..., 1]
    reach = cfg.radius + 2 * cfg.dt * np.abs(vel).max()
    near = (x < reach) | (x > 199 - reach) | (y < reach) | (y > 199 - reach)
    quiet = ~(near[:, :-1] | near[:, 1:]).any(-1)
    mom = (m[None, None, :, None] * vel).sum(-2)
    dmom = np.abs(mom[:, 1:] - mom[:, :-1]).max(-1)
    collided = np.abs(vel[:, 1:] - vel[:, :-1]).max((-1, -2)) > 1e-6
    assert (quiet & collided).sum() > 50  # real collisions among the frames checked
    assert dmom[quiet].max() < 1e-9


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_boxes_masks_and_pixels_agree(name):
    cfg = preset(name)
    S, T = 64, 40
    sim = make_sim(cfg, S, seed=4, frames=T, outputs=("pixels", "ball_mask"))
    fb = sim.run()
    boxes, mask, pixels = fb.boxes.numpy(), fb.ball_mask.numpy(), fb.pixels.numpy()
    env = sim.env_mask.numpy()
    pos = fb.position.numpy()
    np.testing.assert_allclose(boxes[..., :2], pos - cfg.radius, atol=1e-5)
    np.testing.assert_allclose(boxes[..., 2:], pos + cfg.radius, atol=1e-5)
    cols = np.arange(cfg.width) + 0.5
    rows = np.arange(cfg.height) + 0.5
    colors = np.array(cfg.color_array())
    for s in range(S):
        np.testing.assert_array_equal(env[s], ref.env_mask(cfg, sim.borders[s].numpy(), int(sim.bar_center[s])))
        assert (pixels[s][:, env[s] != 0] == 128).all()
        assert (mask[s][:, env[s] != 0] == 0).all()
        for t in range(T):
            for i in range(cfg.num_balls):
                rr, cc = np.nonzero(mask[s, t] == i + 1)
                if len(rr) == 0:
                    continue
                x1, y1, x2, y2 = boxes[s, t, i]
                cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
                # A ball is visible (>= 1/510) out to (ln 510)^(1/8) r from its centre: the box's inscribed disc
                # grown by 26 %; its own centre pixel is lit.
                assert (np.hypot(cols[cc] - cx, rows[rr] - cy) <= VISIBLE_REACH * cfg.radius + 1e-4).all()
                assert np.hypot(cols[cc] - cx, rows[rr] - cy).min() <= np.sqrt(0.5) + 1e-4
                # The owning ball's colour channel is lit wherever the mask names it.
                ch = int(np.argmax(colors[i]))
                assert (pixels[s, t, rr, cc, ch] > 0).all()
        # Every lit pixel on the free table belongs to some ball.
        lit = pixels[s].max(-1) > 0
        assert ((mask[s] > 0) == (lit & (env[s] == 0)[None])).all()


# --------------------------------------------------------------------------------------------------
# Determinism and seeds
@pytest.mark.parametrize("name", ["simb", "simb-split"])
def test_same_bytes_whatever_the_batch(name):
    cfg = preset(name)
    T = 8

    def frames(start, count):
        sim = make_sim(cfg, count, seed=77, start=start, frames=T, outputs=("pixels", "ball_mask"))
        fb = sim.run()
        return fb.pixels.clone(), fb.boxes.clone(), fb.ball_mask.clone()

    big = frames(0, 256)
    chunks = [frames(k, min(7, 256 - k)) for k in range(0, 256, 7)]
    for a, b in zip(big, [torch.cat(x) for x in zip(*chunks)]):
        assert torch.equal(a, b)
    for k in (0, 1, 100, 255):
        one = frames(k, 1)
        for a, b in zip(big, one):
            assert torch.equal(a[k : k + 1], b)


def test_splits_seeds_and_episodes_give_distinct_scenes():
    cfg = preset("simb")
    base = make_sim(cfg, 64, seed=0, split="train").state_position.clone()
    for other in (make_sim(cfg, 64, seed=0, split="test"), make_sim(cfg, 64, seed=1), make_sim(cfg, 64, episode=1)):
        d = (base[:, None] - other.state_position[None]).abs().amax((-1, -2))  # [64, 64]
        assert d.min() > 1e-3  # no scene of one appears in the other


def test_partial_reset_touches_only_masked_scenes():
    cfg = preset("simb-split")
    sim = make_sim(cfg, 16)
    for _ in range(3):
        sim.step()
    before = (sim.state_position.clone(), sim.borders.clone(), sim.env_mask.clone())
    mask = torch.zeros(16, dtype=torch.bool)
    mask[[2, 5, 11]] = True
    episode = torch.ones(16, dtype=torch.int32)
    sim.reset(0, 0, torch.arange(16), episode, mask=mask)
    fresh = make_sim(cfg, 16, episode=1)
    for b in range(16):
        if mask[b]:
            assert torch.equal(sim.state_position[b], fresh.state_position[b])
            assert torch.equal(sim.env_mask[b], fresh.env_mask[b])
        else:
            assert torch.equal(sim.state_position[b], before[0][b])
            assert torch.equal(sim.env_mask[b], before[2][b])


# --------------------------------------------------------------------------------------------------
# Bad configurations
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(radius=40.0), "radius=40.0: too large"),
        (dict(num_balls=0), "num_balls=0"),
        (dict(num_balls=64, radius=5.0), "cannot fit"),
        (dict(height=96, width=192, border_range=(0, 15), bar_center_range=(5, 100)), "bar outside the table"),
        (dict(height=96, width=192, border_range=(0, 15), bar_center_range=(100, 190)), "bar outside the table"),
        (dict(border_range=(5, 2)), "border_range"),
        (dict(masses=(1.0, 2.0)), "masses"),
        (dict(speeds=()), "speeds"),
    ],
)
def test_bad_configs_name_the_value(kwargs, match):
    with pytest.raises(SimbError, match=match):
        SceneConfig(**kwargs)


def test_bad_preset_and_split():
    with pytest.raises(SimbError, match="preset='nope': unknown; choose one of simb"):
        preset("nope")
    with pytest.raises(SimbError, match="split='dev'"):
        split_stream("dev")
    with pytest.raises(SimbError, match="num_scenes=0"):
        BilliardSim(preset("simb"), 0)


def test_unplaceable_scene_is_reported():
    """A config that passes the packing bound but that rejection sampling cannot place fails loudly, not silently."""
    from kernels.videos import render_videos

    cfg = SceneConfig(num_balls=30, radius=4.0, init_max_tries=50)
    sim = BilliardSim(cfg, 4)
    sim.reset(0, 0, torch.arange(4))
    assert len(sim.failed_scenes()) == 4
    with pytest.raises(SimbError, match="could not place 30 balls of radius 4"):
        render_videos(cfg, 0, "train", 0, 4, 2)
