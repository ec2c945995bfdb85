"""Slow, obviously-correct NumPy references of the billiard kernels (init draws, frame step, rendering), for the tests."""

from __future__ import annotations

import numpy as np

from kernels.scene_config import SceneConfig

U32 = np.uint32


def hash_u32(x):
    """lowbias32 on uint32 arrays (wrapping multiplication)."""
    x = np.asarray(x, dtype=np.uint64) & 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x846CA68B) & 0xFFFFFFFF
    x ^= x >> 16
    return x


def scene_key(seed: int, stream: int, index, episode):
    index = np.asarray(index, dtype=np.int64).astype(np.uint64)
    episode = np.asarray(episode, dtype=np.int64).astype(np.uint64) & 0xFFFFFFFF
    h = hash_u32(episode ^ 0x68E31DA4)
    h = hash_u32((index >> 32) ^ h)
    h = hash_u32((index & 0xFFFFFFFF) ^ h)
    h = hash_u32(np.uint64(stream) ^ h)
    return hash_u32(np.uint64(seed) ^ h)


def uniform01(key, counter):
    counter = np.asarray(counter, dtype=np.uint64)
    return hash_u32(key ^ hash_u32(counter ^ 0x35297A4D)).astype(np.float64) * 2.0**-32


def uniform_int(key, counter, lo, hi):
    n = hi - lo + 1
    return lo + np.minimum((uniform01(key, counter) * n).astype(np.int64), n - 1)


def init_scene(cfg: SceneConfig, seed: int, stream: int, index: int, episode: int = 0) -> dict:
    """One scene's initial state, drawn one value at a time."""
    key = scene_key(seed, stream, index, episode)
    lo, hi = cfg.border_range
    top, left, bottom, right = (int(uniform_int(key, c, lo, hi)) for c in range(4))
    c = int(uniform_int(key, 4, *cfg.bar_center_range)) if cfg.has_bar else -1
    N, r = cfg.num_balls, cfg.radius
    bl, br = c - cfg.bar_half, c + cfg.bar_half
    span_x = (cfg.width - left - right - 1) - 2 * r
    span_y = (cfg.height - top - bottom - 1) - 2 * r
    pos = np.zeros((N, 2))
    for attempt in range(cfg.init_max_tries):
        ok = True
        for i in range(N):
            ctr = 8 + 2 * (attempt * N + i)
            pos[i] = (left + r + uniform01(key, ctr) * span_x, top + r + uniform01(key, ctr + 1) * span_y)
            x = pos[i, 0]
            if cfg.has_bar and ((x - r < bl <= x + r) or (x - r <= br < x + r)):
                ok = False
        if ok:
            ok = all(((pos[i] - pos[j]) ** 2).sum() >= 4 * r * r for i in range(N) for j in range(i))
        if ok:
            break
    else:
        raise RuntimeError("no valid initial state")
    vel = np.zeros((N, 2))
    struck = int(uniform_int(key, 5, 0, N - 1))
    speed = cfg.speeds[int(uniform_int(key, 6, 0, len(cfg.speeds) - 1))]
    theta = int(uniform_int(key, 7, 0, cfg.num_angles - 1)) * 2.0 * np.pi / cfg.num_angles
    vel[struck] = np.array([np.cos(theta), np.sin(theta)]) * (speed / (1.0 + cfg.speed_eps))
    return dict(position=pos, velocity=vel, borders=np.array([top, left, bottom, right]), bar_center=c)


def step_frame(cfg: SceneConfig, pos, vel, borders, bar_center, events: dict | None = None):
    """One frame for S scenes at once: pos, vel [S, N, 2] float64; borders [S, 4]; bar_center [S].

    events, if given, receives "wall" and "pair" [S, N] bool: the wall or bar rule, or a pair exchange, changed the
    ball's velocity in this frame."""
    pos, vel = pos.copy(), vel.copy()
    S, N, _ = pos.shape
    wall_hit, pair_hit = np.zeros((S, N), dtype=bool), np.zeros((S, N), dtype=bool)
    r, dt = cfg.radius, cfg.dt
    m = np.asarray(cfg.mass_array(), dtype=np.float64)
    origin = np.stack([borders[:, 1], borders[:, 0]], axis=1).astype(np.float64)  # [S, 2] (x0, y0)
    length = np.stack([cfg.width - borders[:, 1] - borders[:, 3], cfg.height - borders[:, 0] - borders[:, 2]], 1)
    bl = (bar_center - cfg.bar_half).astype(np.float64)[:, None]
    br = (bar_center + cfg.bar_half).astype(np.float64)[:, None]
    collided = np.zeros((S, N, N), dtype=bool)
    for _ in range(cfg.substeps):
        pos = pos + dt * vel
        q = pos - origin[:, None, :]
        lo = q - r < 0
        hi = q + r > length[:, None, :] - 1
        before = vel
        vel = np.where(lo, np.abs(vel), vel)
        vel = np.where(hi, -np.abs(vel), vel)
        if cfg.has_bar:
            x = pos[..., 0]
            vel[..., 0] = np.where((x - r < bl) & (bl < x + r), -np.abs(vel[..., 0]), vel[..., 0])
            vel[..., 0] = np.where((x - r < br) & (br < x + r), np.abs(vel[..., 0]), vel[..., 0])
        wall_hit |= (vel != before).any(-1)
        for i in range(N):
            for j in range(i):
                d = pos[:, i] - pos[:, j]  # [S, 2]
                d2 = (d * d).sum(-1)
                hit = (~collided[:, i, j]) & (d2 < 4 * r * r)
                if not hit.any():
                    continue
                w = d[hit] / np.sqrt(d2[hit])[:, None]
                vi = (vel[hit, i] * w).sum(-1)
                vj = (vel[hit, j] * w).sum(-1)
                vi_new = ((m[i] - m[j]) * vi + 2 * m[j] * vj) / (m[i] + m[j])
                vj_new = ((m[j] - m[i]) * vj + 2 * m[i] * vi) / (m[i] + m[j])
                vel[hit, i] += (vi_new - vi)[:, None] * w
                vel[hit, j] += (vj_new - vj)[:, None] * w
                collided[hit, i, j] = True
                pair_hit[hit, i] = pair_hit[hit, j] = True
    if events is not None:
        events.update(wall=wall_hit, pair=pair_hit)
    return pos, vel


def env_mask(cfg: SceneConfig, borders, bar_center):
    """[H, W] uint8 of one scene: 0 free, 1 border, 2 bar."""
    H, W = cfg.height, cfg.width
    t, l, b, r = (int(v) for v in borders)
    mask = np.zeros((H, W), np.uint8)
    mask[:t] = 1
    mask[H - b :] = 1
    mask[:, :l] = 1
    mask[:, W - r :] = 1
    if cfg.has_bar:
        mask[:, bar_center - cfg.bar_half : bar_center + cfg.bar_half + 1] = 2
    return mask


def render(cfg: SceneConfig, pos, mask):
    """One frame: float image [H, W, 3] in [0, 1] (every pixel, every ball), grey where mask != 0."""
    H, W = cfg.height, cfg.width
    ys, xs = np.mgrid[0:H, 0:W]
    img = np.zeros((H, W, 3))
    for i, colour in enumerate(cfg.color_array()):
        d2 = (xs + 0.5 - pos[i, 0]) ** 2 + (ys + 0.5 - pos[i, 1]) ** 2
        img += np.asarray(colour) * np.exp(-((d2 / cfg.radius**2) ** 4))[..., None]
    img = np.clip(img, 0, 1)
    img[mask != 0] = 0.5
    return img


def to_u8(img):
    return np.round(255 * img).astype(np.uint8)
