"""Warp kernels of the billiard scenes: one kernel per phase (init, step, render), shared maths in @wp.func.

Every constant (canvas size, radius, dt, seed ...) is a typed kernel argument, so the same compiled module serves
every preset, on "cpu" and on "cuda". Positions and velocities are simulated in float64 so that a scene reproduces
the published generators' float64 trajectories (shared/golden) to ~1e-9 px; outputs are float32 / uint8.
"""

from __future__ import annotations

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
    pixels_u8: wp.array3d(dtype=wp.vec3ub),
    pixels_float: wp.array4d(dtype=wp.float32),
    ball_mask: wp.array3d(dtype=wp.uint8),
    boxes: wp.array2d(dtype=wp.vec4f),
    position_out: wp.array2d(dtype=wp.vec2f),
    velocity_out: wp.array2d(dtype=wp.vec2f),
):
    """Phase 3: record frame `frame` of every scene (one thread a (scene, ball)).

    Frame buffers are indexed [scene * frames_per_scene + frame]. The caller has filled them with the static
    background; a thread writes only the lit pixels whose centres lie within 1.6 r of its ball (beyond that the
    profile is below 1e-18), summing every ball that reaches the pixel, so pixels shared by two windows get the
    same value from both threads.
    """
    b, i = wp.tid()
    f = b * frames_per_scene + frame
    c = position[b, i]
    v = velocity[b, i]
    rf = wp.float32(radius)
    cf = wp.vec2f(wp.float32(c[0]), wp.float32(c[1]))
    boxes[f, i] = wp.vec4f(cf[0] - rf, cf[1] - rf, cf[0] + rf, cf[1] + rf)
    position_out[f, i] = cf
    velocity_out[f, i] = wp.vec2f(wp.float32(v[0]), wp.float32(v[1]))
    if write_u8 == 0 and write_float == 0 and write_mask == 0:
        return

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
            total = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
            best = wp.float64(0.0)
            owner = wp.int32(0)
            for k in range(num_balls):
                # Ascending k in every thread, so a pixel shared by two windows gets the same sum and owner.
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
            if write_u8 != 0:
                pixels_u8[f, row, col] = wp.vec3ub(wp.uint8(r8), wp.uint8(g8), wp.uint8(b8))
            if write_float != 0:
                # Quantised like the stored frames, so a model sees the same input from a dataset or a live env.
                pixels_float[f, 0, row, col] = wp.float32(r8 / wp.float64(255.0))
                pixels_float[f, 1, row, col] = wp.float32(g8 / wp.float64(255.0))
                pixels_float[f, 2, row, col] = wp.float32(b8 / wp.float64(255.0))
            if write_mask != 0:
                ball_mask[f, row, col] = wp.uint8(owner)
