"""Warp kernels of the billiard scenes: one kernel per phase (init, step, render), shared maths in @wp.func.

Every constant (canvas size, radius, dt, seed ...) is a typed kernel argument, so the same compiled module serves
every preset, on "cpu" and on "cuda". Positions and velocities are simulated in float64 so that a scene reproduces
the published generators' float64 trajectories (shared/golden) to ~1e-9 px; outputs are float32 / uint8.
"""

from __future__ import annotations

import functools
import math
import struct

import warp as wp

# No start-up banner; no adjoint code (nothing here is differentiated), which also halves compile time.
wp.config.log_level = wp.LOG_WARNING
wp.set_module_options({"enable_backward": False})

# Constants of the counter-based hash (lowbias32, C. Wellons) and the salts that separate its uses.
_M1 = wp.constant(wp.uint32(0x7FEB352D))
# Literals above 2**31 are emitted as int32 by Warp's code generator (with a compiler warning): build them from halves.
_M2_LOW = wp.constant(wp.uint32(0x046CA68B))  # 0x846CA68B without its top bit
_SALT_EPISODE = wp.constant(wp.uint32(0x68E31DA4))
_SALT_COUNTER = wp.constant(wp.uint32(0x35297A4D))
_INV_2_32 = wp.constant(wp.float64(2.3283064365386963e-10))  # 2**-32

# Counters of the draws made from a scene key (positions use POSITION_COUNTER_BASE + 2 * (attempt * N + i) + axis).
CTR_BORDER = wp.constant(0)  # 4 draws: top, left, bottom, right
CTR_BAR = wp.constant(4)
CTR_STRUCK = wp.constant(5)
CTR_SPEED = wp.constant(6)
CTR_ANGLE = wp.constant(7)
CTR_POSITION = wp.constant(8)

PI = wp.constant(wp.float64(3.141592653589793))


@wp.func
def hash_u32(x: wp.uint32) -> wp.uint32:
    """A bijective 32-bit integer hash with good avalanche: the core of all randomness here."""
    x = x ^ (x >> wp.uint32(16))
    x = x * _M1
    x = x ^ (x >> wp.uint32(15))
    x = x * (_M2_LOW | (wp.uint32(1) << wp.uint32(31)))
    x = x ^ (x >> wp.uint32(16))
    return x


@wp.func
def scene_key(seed: wp.uint32, stream: wp.uint32, index: wp.int64, episode: wp.int32) -> wp.uint32:
    """The key of one scene: a pure function of (dataset seed, split stream, scene index, episode)."""
    lo = wp.uint32(index & wp.int64(0xFFFFFFFF))
    hi = wp.uint32(index >> wp.int64(32))
    h = hash_u32(wp.uint32(episode) ^ _SALT_EPISODE)
    h = hash_u32(hi ^ h)
    h = hash_u32(lo ^ h)
    h = hash_u32(stream ^ h)
    return hash_u32(seed ^ h)


@wp.func
def uniform01(key: wp.uint32, counter: wp.int32) -> wp.float64:
    """The counter-th uniform draw in [0, 1) of a scene (32-bit resolution)."""
    h = hash_u32(key ^ hash_u32(wp.uint32(counter) ^ _SALT_COUNTER))
    return wp.float64(h) * _INV_2_32


@wp.func
def uniform_int(key: wp.uint32, counter: wp.int32, lo: wp.int32, hi: wp.int32) -> wp.int32:
    """An integer uniform in the inclusive range [lo, hi]."""
    n = hi - lo + 1
    k = wp.int32(uniform01(key, counter) * wp.float64(n))
    return lo + wp.min(k, n - 1)


@wp.func
def intensity(px: wp.float64, py: wp.float64, c: wp.vec2d, inv_r2: wp.float64) -> wp.float64:
    """The published ball profile exp(-((d^2 / r^2)^4)) at a pixel centre."""
    dx = px - c[0]
    dy = py - c[1]
    q = (dx * dx + dy * dy) * inv_r2
    q2 = q * q
    return wp.exp(-(q2 * q2))


@wp.kernel
def init_scenes(
    seed: wp.uint32,
    stream: wp.uint32,
    scene_index: wp.array(dtype=wp.int64),
    episode: wp.array(dtype=wp.int32),
    reset_mask: wp.array(dtype=wp.uint8),
    height: wp.int32,
    width: wp.int32,
    num_balls: wp.int32,
    radius: wp.float64,
    border_lo: wp.int32,
    border_hi: wp.int32,
    has_bar: wp.int32,
    bar_lo: wp.int32,
    bar_hi: wp.int32,
    bar_half: wp.int32,
    speeds: wp.array(dtype=wp.float64),
    num_angles: wp.int32,
    speed_eps: wp.float64,
    max_tries: wp.int32,
    position: wp.array2d(dtype=wp.vec2d),
    velocity: wp.array2d(dtype=wp.vec2d),
    borders: wp.array2d(dtype=wp.int32),
    bar_center: wp.array(dtype=wp.int32),
    env_mask: wp.array3d(dtype=wp.uint8),
    tries_used: wp.array(dtype=wp.int32),
):
    """Phase 1: draw the initial state of every scene whose reset_mask is set (one thread a scene)."""
    b = wp.tid()
    if reset_mask[b] == wp.uint8(0):
        return
    key = scene_key(seed, stream, scene_index[b], episode[b])

    top = uniform_int(key, CTR_BORDER + 0, border_lo, border_hi)
    left = uniform_int(key, CTR_BORDER + 1, border_lo, border_hi)
    bottom = uniform_int(key, CTR_BORDER + 2, border_lo, border_hi)
    right = uniform_int(key, CTR_BORDER + 3, border_lo, border_hi)
    borders[b, 0] = top
    borders[b, 1] = left
    borders[b, 2] = bottom
    borders[b, 3] = right
    c = wp.int32(-1)
    if has_bar != 0:
        c = uniform_int(key, CTR_BAR, bar_lo, bar_hi)
    bar_center[b] = c
    bar_l = wp.float64(c - bar_half)
    bar_r = wp.float64(c + bar_half)

    # Static environment mask: border over everything, bar columns across the full height.
    for row in range(height):
        for col in range(width):
            m = wp.uint8(0)
            if row < top or row >= height - bottom or col < left or col >= width - right:
                m = wp.uint8(1)
            if has_bar != 0 and col >= c - bar_half and col <= c + bar_half:
                m = wp.uint8(2)
            env_mask[b, row, col] = m

    # Centres uniform over the valid interior, redrawn together until they are 2r apart and clear of the bar:
    # the same distribution as the published "uniform over the canvas, reject" loop, with fewer wasted draws.
    ox = wp.float64(left)
    oy = wp.float64(top)
    span_x = wp.float64(width - left - right - 1) - wp.float64(2.0) * radius
    span_y = wp.float64(height - top - bottom - 1) - wp.float64(2.0) * radius
    min_d2 = wp.float64(4.0) * radius * radius
    tries = wp.int32(-1)
    for attempt in range(max_tries):
        ok = wp.int32(1)
        for i in range(num_balls):
            ctr = CTR_POSITION + 2 * (attempt * num_balls + i)
            x = ox + radius + uniform01(key, ctr) * span_x
            y = oy + radius + uniform01(key, ctr + 1) * span_y
            position[b, i] = wp.vec2d(x, y)
            if has_bar != 0:
                if (x - radius < bar_l and bar_l <= x + radius) or (x - radius <= bar_r and bar_r < x + radius):
                    ok = 0
        if ok != 0:
            for i in range(num_balls):
                for j in range(i):
                    d = position[b, i] - position[b, j]
                    if wp.dot(d, d) < min_d2:
                        ok = 0
        if ok != 0:
            tries = attempt + 1
            break
    tries_used[b] = tries

    struck = uniform_int(key, CTR_STRUCK, 0, num_balls - 1)
    speed = speeds[uniform_int(key, CTR_SPEED, 0, speeds.shape[0] - 1)]
    k = uniform_int(key, CTR_ANGLE, 0, num_angles - 1)
    theta = wp.float64(k) * wp.float64(2.0) * PI / wp.float64(num_angles)
    for i in range(num_balls):
        velocity[b, i] = wp.vec2d(wp.float64(0.0), wp.float64(0.0))
    velocity[b, struck] = wp.vec2d(wp.cos(theta), wp.sin(theta)) * (speed / (wp.float64(1.0) + speed_eps))


@wp.func
def reflect_axis(p: wp.float64, v: wp.float64, origin: wp.float64, length: wp.float64, radius: wp.float64) -> wp.float64:
    """The wall rule on one axis: velocity points back in once the ball crosses a wall line; position untouched."""
    q = p - origin
    if q - radius < wp.float64(0.0):
        return wp.abs(v)
    if q + radius > length - wp.float64(1.0):
        return -wp.abs(v)
    return v


@wp.kernel
def step_frame(
    height: wp.int32,
    width: wp.int32,
    num_balls: wp.int32,
    radius: wp.float64,
    substeps: wp.int32,
    dt: wp.float64,
    masses: wp.array(dtype=wp.float64),
    borders: wp.array2d(dtype=wp.int32),
    bar_center: wp.array(dtype=wp.int32),
    has_bar: wp.int32,
    bar_half: wp.int32,
    use_impulse: wp.int32,
    impulse: wp.array2d(dtype=wp.vec2d),
    collided: wp.array3d(dtype=wp.uint8),
    position: wp.array2d(dtype=wp.vec2d),
    velocity: wp.array2d(dtype=wp.vec2d),
):
    """Phase 2: advance every scene by one frame of `substeps` substeps (one thread a scene).

    Order within a substep, as published: move; walls (then bar); ball pairs (i, j < i), each pair at most once a frame.
    """
    b = wp.tid()
    top = wp.float64(borders[b, 0])
    left = wp.float64(borders[b, 1])
    inner_h = wp.float64(height - borders[b, 0] - borders[b, 2])
    inner_w = wp.float64(width - borders[b, 1] - borders[b, 3])
    bar_l = wp.float64(bar_center[b] - bar_half)
    bar_r = wp.float64(bar_center[b] + bar_half)
    min_d2 = wp.float64(4.0) * radius * radius

    for i in range(num_balls):
        if use_impulse != 0:
            velocity[b, i] = velocity[b, i] + impulse[b, i]
        for j in range(num_balls):
            collided[b, i, j] = wp.uint8(0)

    for s in range(substeps):
        for i in range(num_balls):
            p = position[b, i] + dt * velocity[b, i]
            v = velocity[b, i]
            vx = reflect_axis(p[0], v[0], left, inner_w, radius)
            vy = reflect_axis(p[1], v[1], top, inner_h, radius)
            if has_bar != 0:
                if p[0] - radius < bar_l and bar_l < p[0] + radius:
                    vx = -wp.abs(vx)
                if p[0] - radius < bar_r and bar_r < p[0] + radius:
                    vx = wp.abs(vx)
            position[b, i] = p
            velocity[b, i] = wp.vec2d(vx, vy)
        for i in range(num_balls):
            for j in range(i):
                if collided[b, i, j] == wp.uint8(0):
                    d = position[b, i] - position[b, j]
                    d2 = wp.dot(d, d)
                    if d2 < min_d2:
                        w = d / wp.sqrt(d2)
                        vi = wp.dot(velocity[b, i], w)
                        vj = wp.dot(velocity[b, j], w)
                        mi = masses[i]
                        mj = masses[j]
                        # 1-D elastic law along the line of centres; for equal masses it swaps vi and vj exactly.
                        vi_new = ((mi - mj) * vi + wp.float64(2.0) * mj * vj) / (mi + mj)
                        vj_new = ((mj - mi) * vj + wp.float64(2.0) * mi * vi) / (mi + mj)
                        velocity[b, i] = velocity[b, i] + (vi_new - vi) * w
                        velocity[b, j] = velocity[b, j] + (vj_new - vj) * w
                        collided[b, i, j] = wp.uint8(1)


# --------------------------------------------------------------------------------------------------
# Exact 8-bit lookup of the ball profile
#
# A pixel reached by one ball only, whose colour channels are each exactly 0 or 1, stores in every lit channel
#     level(q) = floor(255 * exp(-(q^2)^2) + 0.5),   q = d^2 / r^2  (the float64 arithmetic of the exp path)
# and the ball is "seen" there (mask) while exp(-(q^2)^2) >= 1/510. Both are monotone step functions of the float64 q,
# so they are decided by comparing q with thresholds: the smallest q at which the level drops below v (v = 1..255) and
# the smallest q at which the term drops below 1/510. The thresholds are found on the host by bisection over the
# float64 numbers with the same libm exp (math.exp; Warp's CPU exp is the same function), and tabulated on a grid of
# cells of width 1/LUT_CELLS_PER_UNIT (a power of two, so q * scale is exact) holding at most one threshold each.
# On CUDA the table still gives the libm result (so lone-ball pixels come out the same on every device); only pixels
# left on the exp path use the device's exp, as before.

LUT_CELLS_PER_UNIT = 512
"""Cells per unit of q; the steepest part of the profile drops one level per ~1/388 in q, so one threshold a cell."""

VISIBLE_TERM = 1.0 / 510.0
"""A ball is seen at a pixel (ball mask) while its own term is at least this: half an 8-bit step."""


def _profile(q: float) -> float:
    q2 = q * q
    return math.exp(-(q2 * q2))


def profile_level_exact(q: float) -> int:
    """The 8-bit level of the exp path at q (host reference of profile_level)."""
    return math.floor(_profile(q) * 255.0 + 0.5)


def _first_true(pred, lo: float, hi: float) -> float:
    """The smallest float64 in (lo, hi] where the monotone predicate holds (pred(lo) false, pred(hi) true)."""
    a = struct.unpack("<q", struct.pack("<d", lo))[0]
    b = struct.unpack("<q", struct.pack("<d", hi))[0]
    assert not pred(lo) and pred(hi)
    while b - a > 1:
        m = (a + b) // 2
        if pred(struct.unpack("<d", struct.pack("<q", m))[0]):
            b = m
        else:
            a = m
    return struct.unpack("<d", struct.pack("<q", b))[0]


@functools.lru_cache(maxsize=None)
def profile_tables(cells_per_unit: int = LUT_CELLS_PER_UNIT) -> dict:
    """Host tables of profile_level.

    `cells`: per cell c (q in [c, c + 1) / cells_per_unit) a pair (threshold, level): the level at the cell's start,
    which holds for q below the threshold, one less from the threshold on (+inf where the level does not change in
    the cell; the last cell lies wholly past the last threshold, at level 0). `q_visible`: the smallest q whose term is
    below VISIBLE_TERM; `q_zero`: the smallest q at level 0. Python floats (float64).
    """
    drops = [_first_true(lambda q, v=v: profile_level_exact(q) < v, 0.0, 4.0) for v in range(1, 256)]
    q_visible = _first_true(lambda q: _profile(q) < VISIBLE_TERM, 0.0, 4.0)
    if len(set(drops)) != len(drops):
        raise ValueError("profile_tables: the level drops by more than one at a single q")
    scale = float(cells_per_unit)
    n = int(drops[0] * scale) + 2
    cells = [[math.inf, float(profile_level_exact(c / scale))] for c in range(n)]
    for t in drops:
        c = int(t * scale)
        if t == c / scale:
            continue  # the drop happens at the cell's start: already in its level
        if cells[c][0] != math.inf:
            raise ValueError(f"profile_tables: two level thresholds in cell {c}; use more cells per unit")
        cells[c][0] = t
        if profile_level_exact(t) != cells[c][1] - 1:
            raise ValueError(f"profile_tables: level of cell {c} does not drop by one at its threshold")
    return {"scale": scale, "cells": [tuple(x) for x in cells], "q_visible": q_visible, "q_zero": drops[0]}


@wp.func
def profile_level(q: wp.float64, lut_scale: wp.float64, lut: wp.array(dtype=wp.vec2d)) -> wp.int32:
    """floor(255 * exp(-(q^2)^2) + 0.5) for q >= 0, bit for bit as the exp path computes it, by table lookup."""
    cell = lut[wp.int32(wp.min(q * lut_scale, wp.float64(lut.shape[0] - 1)))]
    level = wp.int32(cell[1])
    # A select, not a branch: which side of the threshold q falls on is unpredictable.
    return wp.where(q < cell[0], level, level - 1)


@wp.func
def is_unit_channel(x: wp.float64) -> wp.bool:
    return x == wp.float64(0.0) or x == wp.float64(1.0)


@wp.func
def store_pixel(
    f: wp.int32,
    row: wp.int32,
    col: wp.int32,
    r8: wp.int32,
    g8: wp.int32,
    b8: wp.int32,
    owner: wp.int32,
    write_u8: wp.int32,
    write_float: wp.int32,
    write_mask: wp.int32,
    pixels_u8: wp.array3d(dtype=wp.vec3ub),
    pixels_float: wp.array4d(dtype=wp.float32),
    ball_mask: wp.array3d(dtype=wp.uint8),
):
    """Write one lit pixel to every enabled output."""
    if write_u8 != 0:
        pixels_u8[f, row, col] = wp.vec3ub(wp.uint8(r8), wp.uint8(g8), wp.uint8(b8))
    if write_float != 0:
        # Quantised like the stored frames, so a model sees the same input from a dataset or a live env.
        pixels_float[f, 0, row, col] = wp.float32(wp.float64(r8) / wp.float64(255.0))
        pixels_float[f, 1, row, col] = wp.float32(wp.float64(g8) / wp.float64(255.0))
        pixels_float[f, 2, row, col] = wp.float32(wp.float64(b8) / wp.float64(255.0))
    if write_mask != 0:
        ball_mask[f, row, col] = wp.uint8(owner)


@wp.func
def record_ball(
    b: wp.int32,
    i: wp.int32,
    f: wp.int32,
    radius: wp.float64,
    position: wp.array2d(dtype=wp.vec2d),
    velocity: wp.array2d(dtype=wp.vec2d),
    boxes: wp.array2d(dtype=wp.vec4f),
    position_out: wp.array2d(dtype=wp.vec2f),
    velocity_out: wp.array2d(dtype=wp.vec2f),
):
    """Record ball i of scene b as frame f: its box (x1, y1, x2, y2), position and velocity in float32."""
    c = position[b, i]
    v = velocity[b, i]
    rf = wp.float32(radius)
    cf = wp.vec2f(wp.float32(c[0]), wp.float32(c[1]))
    boxes[f, i] = wp.vec4f(cf[0] - rf, cf[1] - rf, cf[0] + rf, cf[1] + rf)
    position_out[f, i] = cf
    velocity_out[f, i] = wp.vec2f(wp.float32(v[0]), wp.float32(v[1]))


@wp.func
def draw_ball(
    b: wp.int32,
    i: wp.int32,
    f: wp.int32,
    height: wp.int32,
    width: wp.int32,
    num_balls: wp.int32,
    radius: wp.float64,
    colors: wp.array(dtype=wp.vec3d),
    position: wp.array2d(dtype=wp.vec2d),
    env_mask: wp.array3d(dtype=wp.uint8),
    has_env: wp.int32,
    write_u8: wp.int32,
    write_float: wp.int32,
    write_mask: wp.int32,
    lut_scale: wp.float64,
    lut: wp.array(dtype=wp.vec2d),
    q_visible: wp.float64,
    q_zero: wp.float64,
    pixels_u8: wp.array3d(dtype=wp.vec3ub),
    pixels_float: wp.array4d(dtype=wp.float32),
    ball_mask: wp.array3d(dtype=wp.uint8),
):
    """Write the lit pixels of ball i of scene b into image f of the buffers, which hold the background already.

    Only pixels whose centres lie within 1.6 r of the ball are visited (beyond that the profile is below 1e-18); a
    pixel that other balls reach too gets the sum of all of them, so pixels shared by two balls get the same value
    whichever ball writes them (last).

    A pixel that only its own ball reaches, when that ball's colour channels are 0 or 1, takes its level from the
    exact table of profile_level (lut and lut_scale, from profile_tables) instead of exp; q_visible and q_zero are
    the q where the ball stops being seen and where its level reaches 0. Other pixels are summed with exp.
    """
    c = position[b, i]
    reach = wp.float64(1.6) * radius
    reach2 = reach * reach
    inv_r2 = wp.float64(1.0) / (radius * radius)
    # Balls whose discs can reach into this one's: only they are summed at its pixels (usually none).
    neighbours = wp.uint64(0)
    for k in range(num_balls):
        if k != i:
            d = position[b, k] - c
            if wp.dot(d, d) < wp.float64(4.0) * reach2:
                neighbours = neighbours | (wp.uint64(1) << wp.uint64(k))
    own = colors[i]
    unit_colour = is_unit_channel(own[0]) and is_unit_channel(own[1]) and is_unit_channel(own[2])
    cr = wp.int32(own[0])
    cg = wp.int32(own[1])
    cb = wp.int32(own[2])
    lit_colour = wp.max(cr, wp.max(cg, cb))

    if neighbours == wp.uint64(0) and unit_colour and write_float == 0:
        # Common case: every pixel of this disc is this ball's alone, and its level is the table's. Beyond q_zero and
        # q_visible the ball leaves the background as it is, so only the disc out to sqrt(max(q_zero, q_visible)) r
        # is visited: exactly the rows and columns whose centres lie within fast_reach (its margin covers the
        # rounding of the bounds). Float frames take the general path below, which keeps this loop lean.
        fast_reach = radius * wp.sqrt(wp.max(q_zero, q_visible)) * wp.float64(1.000001)
        fast_reach2 = fast_reach * fast_reach
        row = wp.max(0, wp.int32(wp.ceil(c[1] - wp.float64(0.5) - fast_reach)))
        row1 = wp.min(height - 1, wp.int32(wp.floor(c[1] - wp.float64(0.5) + fast_reach)))
        # while loops, with the pixel centre stepped by 1.0 (exact: integers + 0.5): leaner than range() here.
        while row <= row1:
            dy = (wp.float64(row) + wp.float64(0.5)) - c[1]
            dy2 = dy * dy
            h2 = fast_reach2 - dy2
            if h2 > wp.float64(0.0):
                half = wp.sqrt(h2)
                col = wp.max(0, wp.int32(wp.ceil(c[0] - wp.float64(0.5) - half)))
                col1 = wp.min(width - 1, wp.int32(wp.floor(c[0] - wp.float64(0.5) + half)))
                px = wp.float64(col) + wp.float64(0.5)
                while col <= col1:
                    # Free pixels are written whatever their level: where it is 0 the pixel is the free background
                    # (0) anyway, and no other ball reaches it, so no branch on the level is needed.
                    free = True
                    if has_env != 0:
                        free = env_mask[b, row, col] == wp.uint8(0)
                    dx = px - c[0]
                    q = (dx * dx + dy2) * inv_r2
                    level = profile_level(q, lut_scale, lut)
                    if free:
                        if write_u8 != 0:
                            rgb = wp.vec3ub(wp.uint8(level * cr), wp.uint8(level * cg), wp.uint8(level * cb))
                            pixels_u8[f, row, col] = rgb
                        if write_mask != 0:
                            ball_mask[f, row, col] = wp.uint8(wp.where(q < q_visible, i + 1, 0))
                    col = col + 1
                    px = px + wp.float64(1.0)
            row = row + 1
        return

    row0 = wp.max(0, wp.int32(wp.floor(c[1] - wp.float64(0.5) - reach)))
    row1 = wp.min(height - 1, wp.int32(wp.ceil(c[1] - wp.float64(0.5) + reach)))
    # 1/510: below this a ball's own term rounds to 0 on the 8-bit scale, so it is not "seen" at that pixel.
    visible = wp.float64(1.0) / wp.float64(510.0)
    for row in range(row0, row1 + 1):
        py = wp.float64(row) + wp.float64(0.5)
        dy0 = py - c[1]
        h2 = reach2 - dy0 * dy0
        if h2 <= wp.float64(0.0):
            continue
        # Only the chord of the disc on this row: pixels outside it get < 1e-18 from this ball.
        half = wp.sqrt(h2)
        col0 = wp.max(0, wp.int32(wp.floor(c[0] - wp.float64(0.5) - half)))
        col1 = wp.min(width - 1, wp.int32(wp.ceil(c[0] - wp.float64(0.5) + half)))
        for col in range(col0, col1 + 1):
            if has_env != 0:
                if env_mask[b, row, col] != wp.uint8(0):
                    continue
            px = wp.float64(col) + wp.float64(0.5)
            # Does any other ball reach this pixel? (Ascending k in every thread, so shared pixels get the same sum.)
            others = wp.int32(0)
            for k in range(num_balls):
                if k != i and (neighbours & (wp.uint64(1) << wp.uint64(k))) != wp.uint64(0):
                    ck = position[b, k]
                    dx = px - ck[0]
                    dy = py - ck[1]
                    if dx * dx + dy * dy < reach2:
                        others = others + 1
            if others == 0 and unit_colour:
                # At most this ball: the exact table, as on the fast path (nothing at all beyond its own reach).
                dx = px - c[0]
                d2 = dx * dx + dy0 * dy0
                if d2 >= reach2:
                    continue
                q = d2 * inv_r2
                level = profile_level(q, lut_scale, lut)
                owner = wp.int32(0)
                if q < q_visible:
                    owner = i + 1
                elif level * lit_colour == 0:
                    continue
                store_pixel(f, row, col, level * cr, level * cg, level * cb, owner, write_u8, write_float, write_mask,
                            pixels_u8, pixels_float, ball_mask)
                continue
            total = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
            best = wp.float64(0.0)
            owner = wp.int32(0)
            for k in range(num_balls):
                if k == i or (neighbours & (wp.uint64(1) << wp.uint64(k))) != wp.uint64(0):
                    ck = position[b, k]
                    dx = px - ck[0]
                    dy = py - ck[1]
                    if dx * dx + dy * dy < reach2:
                        g = intensity(px, py, ck, inv_r2)
                        total = total + colors[k] * g
                        if g > best:
                            best = g
                            owner = k + 1
            if best < visible:
                owner = 0
                # Every term is below 1/510 here; with several of them the sum could still round up, so skip the
                # write (the background is already in place) only when the channels round to 0.
            r8 = wp.floor(wp.min(total[0], wp.float64(1.0)) * wp.float64(255.0) + wp.float64(0.5))
            g8 = wp.floor(wp.min(total[1], wp.float64(1.0)) * wp.float64(255.0) + wp.float64(0.5))
            b8 = wp.floor(wp.min(total[2], wp.float64(1.0)) * wp.float64(255.0) + wp.float64(0.5))
            if owner == 0 and r8 + g8 + b8 == wp.float64(0.0):
                continue
            store_pixel(f, row, col, wp.int32(r8), wp.int32(g8), wp.int32(b8), owner, write_u8, write_float,
                        write_mask, pixels_u8, pixels_float, ball_mask)


@wp.kernel
def render_frame(
    frame: wp.int32,
    frames_per_scene: wp.int32,
    height: wp.int32,
    width: wp.int32,
    num_balls: wp.int32,
    radius: wp.float64,
    colors: wp.array(dtype=wp.vec3d),
    position: wp.array2d(dtype=wp.vec2d),
    velocity: wp.array2d(dtype=wp.vec2d),
    env_mask: wp.array3d(dtype=wp.uint8),
    has_env: wp.int32,
    write_u8: wp.int32,
    write_float: wp.int32,
    write_mask: wp.int32,
    lut_scale: wp.float64,
    lut: wp.array(dtype=wp.vec2d),
    q_visible: wp.float64,
    q_zero: wp.float64,
    pixels_u8: wp.array3d(dtype=wp.vec3ub),
    pixels_float: wp.array4d(dtype=wp.float32),
    ball_mask: wp.array3d(dtype=wp.uint8),
    boxes: wp.array2d(dtype=wp.vec4f),
    position_out: wp.array2d(dtype=wp.vec2f),
    velocity_out: wp.array2d(dtype=wp.vec2f),
):
    """Phase 3 (the parallel form, for CUDA): record frame `frame` of every scene, one thread a (scene, ball).

    Frame buffers are indexed [scene * frames_per_scene + frame]. The caller has filled them with the static
    background; each thread records its ball and writes its lit pixels (draw_ball).
    """
    b, i = wp.tid()
    f = b * frames_per_scene + frame
    record_ball(b, i, f, radius, position, velocity, boxes, position_out, velocity_out)
    if write_u8 == 0 and write_float == 0 and write_mask == 0:
        return
    draw_ball(b, i, f, height, width, num_balls, radius, colors, position, env_mask, has_env, write_u8, write_float,
              write_mask, lut_scale, lut, q_visible, q_zero, pixels_u8, pixels_float, ball_mask)


# --------------------------------------------------------------------------------------------------
# The one-pass render of the CPU
#
# On a CPU the frame buffers are far larger than the caches, so a separate background fill sends every frame to
# memory and the ball pass then reads its lines back. The one-pass kernel instead builds each scene's frame in a
# small scratch image that stays in the core's cache (background rows by memset, then the balls), and copies it to
# the buffer once, with non-temporal (streaming) stores where the buffer is large: each output byte crosses the
# memory bus once and no line is read for ownership first.

@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (long long k = 0; k < n; ++k) ((unsigned char*)dst.data)[offset + k] = (unsigned char)value;
#else
memset((unsigned char*)dst.data + offset, value, (size_t)n);
#endif
""")
def fill_bytes(dst: wp.array(dtype=wp.uint8), offset: wp.int64, value: wp.int32, n: wp.int64):
    """dst[offset : offset + n] = value (bytes)."""
    ...


@wp.func_native("""
float* p = (float*)dst.data + offset;
for (long long k = 0; k < n; ++k) p[k] = value;
""")
def fill_floats(dst: wp.array(dtype=wp.uint8), offset: wp.int64, value: wp.float32, n: wp.int64):
    """Floats offset .. offset + n - 1 of the float32 buffer whose bytes dst views = value."""
    ...


@wp.func_native("""
unsigned char* d = (unsigned char*)dst.data + (long long)row * (long long)dst.strides[0];
const unsigned char* s = (const unsigned char*)src.data + src_offset;
#if defined(__CUDA_ARCH__)
for (long long k = 0; k < n; ++k) d[k] = s[k];
#elif defined(__x86_64__) || defined(_M_X64)
if (streaming == 0 || n < 64) {
    memcpy(d, s, (size_t)n);
} else {
    // Plain stores up to a 16-byte boundary of d, streaming 16-byte stores for the middle, plain for the tail.
    typedef long long v2i __attribute__((vector_size(16)));
    long long head = (16 - ((long long)(unsigned long long)d & 15)) & 15;
    memcpy(d, s, (size_t)head);
    long long body = (n - head) & ~15LL;
    for (long long k = head; k < head + body; k += 16) {
        v2i x;
        memcpy(&x, s + k, 16);
        __builtin_nontemporal_store(x, (v2i*)(d + k));
    }
    memcpy(d + head + body, s + head + body, (size_t)(n - head - body));
    // Streaming stores are weakly ordered: fence them before anyone (this thread included) reads the buffer.
    __builtin_ia32_sfence();
}
#else
memcpy(d, s, (size_t)n);
#endif
""")
def copy_bytes(
    dst: wp.array2d(dtype=wp.uint8),
    row: wp.int32,
    src: wp.array(dtype=wp.uint8),
    src_offset: wp.int64,
    n: wp.int64,
    streaming: wp.int32,
):
    """dst[row, :n] = src[src_offset : src_offset + n], with streaming stores if asked (x86).

    dst is 2-D (a row a frame) because Warp array dimensions are 32-bit: a dataset's frames exceed 2**31 bytes.
    """
    ...


@wp.func
def fill_run(dst: wp.array(dtype=wp.uint8), offset: wp.int64, n: wp.int64, value_u8: wp.int32, value_float: wp.float32,
             as_float: wp.int32):
    """Elements offset .. offset + n - 1 of dst = the value: bytes, or float32s of the float buffer dst views."""
    if n > wp.int64(0):
        if as_float != 0:
            fill_floats(dst, offset, value_float, n)
        else:
            fill_bytes(dst, offset, value_u8, n)


@wp.func
def fill_background(
    b: wp.int32,
    dst: wp.array(dtype=wp.uint8),
    offset: wp.int64,
    height: wp.int32,
    width: wp.int32,
    borders: wp.array2d(dtype=wp.int32),
    bar_center: wp.array(dtype=wp.int32),
    has_bar: wp.int32,
    bar_half: wp.int32,
    grey_u8: wp.int32,
    grey_float: wp.float32,
    channels: wp.int32,
    as_float: wp.int32,
):
    """Scene b's background at element `offset` of dst: grey wherever init_scenes' env_mask is not free, else 0.

    `channels` elements a pixel, bytes (as_float = 0) or float32s (an image plane: channels = 1). By runs from the
    border widths and bar centre: all 0, the top and bottom border rows as one run each, then per interior row its
    left and right border and the bar's columns.
    """
    row_len = wp.int64(width * channels)
    top = wp.min(borders[b, 0], height)
    left = wp.min(borders[b, 1], width)
    bottom_start = wp.max(height - borders[b, 2], top)
    right_start = wp.max(width - borders[b, 3], left)
    fill_run(dst, offset, wp.int64(height) * row_len, 0, wp.float32(0.0), as_float)
    fill_run(dst, offset, wp.int64(top) * row_len, grey_u8, grey_float, as_float)
    fill_run(dst, offset + wp.int64(bottom_start) * row_len, wp.int64(height - bottom_start) * row_len, grey_u8,
             grey_float, as_float)
    c0 = wp.int32(0)
    c1 = wp.int32(-1)
    if has_bar != 0:
        c0 = wp.max(bar_center[b] - bar_half, 0)
        c1 = wp.min(bar_center[b] + bar_half, width - 1)
    if left > 0 or right_start < width or c1 >= c0:
        for row in range(top, bottom_start):
            o = offset + wp.int64(row) * row_len
            fill_run(dst, o, wp.int64(left * channels), grey_u8, grey_float, as_float)
            fill_run(dst, o + wp.int64(right_start * channels), wp.int64((width - right_start) * channels), grey_u8,
                     grey_float, as_float)
            fill_run(dst, o + wp.int64(c0 * channels), wp.int64((c1 - c0 + 1) * channels), grey_u8, grey_float,
                     as_float)


@wp.kernel
def render_frame_one_pass(
    frame: wp.int32,
    frames_per_scene: wp.int32,
    height: wp.int32,
    width: wp.int32,
    num_balls: wp.int32,
    radius: wp.float64,
    colors: wp.array(dtype=wp.vec3d),
    position: wp.array2d(dtype=wp.vec2d),
    velocity: wp.array2d(dtype=wp.vec2d),
    env_mask: wp.array3d(dtype=wp.uint8),
    borders: wp.array2d(dtype=wp.int32),
    bar_center: wp.array(dtype=wp.int32),
    has_env: wp.int32,
    has_bar: wp.int32,
    bar_half: wp.int32,
    grey: wp.int32,
    write_u8: wp.int32,
    write_float: wp.int32,
    write_mask: wp.int32,
    streaming: wp.int32,
    lut_scale: wp.float64,
    lut: wp.array(dtype=wp.vec2d),
    q_visible: wp.float64,
    q_zero: wp.float64,
    scratch_u8: wp.array3d(dtype=wp.vec3ub),
    scratch_u8_bytes: wp.array(dtype=wp.uint8),
    scratch_float: wp.array4d(dtype=wp.float32),
    scratch_float_bytes: wp.array(dtype=wp.uint8),
    scratch_mask: wp.array3d(dtype=wp.uint8),
    scratch_mask_bytes: wp.array(dtype=wp.uint8),
    pixels_u8_bytes: wp.array2d(dtype=wp.uint8),
    pixels_float_bytes: wp.array2d(dtype=wp.uint8),
    ball_mask_bytes: wp.array2d(dtype=wp.uint8),
    boxes: wp.array2d(dtype=wp.vec4f),
    position_out: wp.array2d(dtype=wp.vec2f),
    velocity_out: wp.array2d(dtype=wp.vec2f),
):
    """Phase 3 (the one-pass form, for the CPU): record frame `frame` of every scene, one thread a scene.

    The thread builds the scene's images in scratch slot b % slots (background, then draw_ball for every ball in
    ascending order) and copies them to image b * frames_per_scene + frame of the buffers (`*_bytes`: the same
    memory as bytes, a row an image), with streaming stores when `streaming` is set. Warp's CPU backend runs a
    launch's threads one after another, so one slot serves them all there; with one slot per scene any device could
    run it.
    The output equals fill-then-render_frame's byte for byte (tested): the same draw_ball on the same background.
    """
    b = wp.tid()
    f = b * frames_per_scene + frame
    for i in range(num_balls):
        record_ball(b, i, f, radius, position, velocity, boxes, position_out, velocity_out)
    if write_u8 == 0 and write_float == 0 and write_mask == 0:
        return
    slot = b % scratch_u8.shape[0]
    plane = wp.int64(height * width)
    grey_float = wp.float32(grey) / wp.float32(255.0)
    if write_u8 != 0:
        fill_background(b, scratch_u8_bytes, wp.int64(slot) * plane * wp.int64(3), height, width, borders, bar_center,
                        has_bar, bar_half, grey, grey_float, 3, 0)
    if write_float != 0:
        for ch in range(3):
            fill_background(b, scratch_float_bytes, wp.int64(slot * 3 + ch) * plane, height, width, borders,
                            bar_center, has_bar, bar_half, grey, grey_float, 1, 1)
    if write_mask != 0:
        fill_bytes(scratch_mask_bytes, wp.int64(slot) * plane, 0, plane)
    for i in range(num_balls):
        draw_ball(b, i, slot, height, width, num_balls, radius, colors, position, env_mask, has_env, write_u8,
                  write_float, write_mask, lut_scale, lut, q_visible, q_zero, scratch_u8, scratch_float, scratch_mask)
    if write_u8 != 0:
        n = plane * wp.int64(3)
        copy_bytes(pixels_u8_bytes, f, scratch_u8_bytes, wp.int64(slot) * n, n, streaming)
    if write_float != 0:
        n = plane * wp.int64(12)
        copy_bytes(pixels_float_bytes, f, scratch_float_bytes, wp.int64(slot) * n, n, streaming)
    if write_mask != 0:
        copy_bytes(ball_mask_bytes, f, scratch_mask_bytes, wp.int64(slot) * plane, plane, streaming)
