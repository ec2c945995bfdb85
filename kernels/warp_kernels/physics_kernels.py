"""Physics kernels: draw the initial state of scenes (init_scenes) and advance them by a frame (step_frame)."""

from __future__ import annotations

import warp as wp

from ..scene_config import ENV_BAR, ENV_BORDER, ENV_FREE
from .scene_random import CTR_ANGLE, CTR_BAR, CTR_BORDER, CTR_POSITION, CTR_SPEED, CTR_STRUCK, scene_key, uniform01, uniform_int
from .scene_structs import EnvBounds, SceneKeys, SceneParams, SceneState

wp.set_module_options({"enable_backward": False})

PI = wp.constant(wp.float64(3.141592653589793))
_FREE = wp.constant(wp.uint8(ENV_FREE))
_BORDER = wp.constant(wp.uint8(ENV_BORDER))
_BAR = wp.constant(wp.uint8(ENV_BAR))


@wp.func
def env_bounds(scene: SceneParams, state: SceneState, b: wp.int32) -> EnvBounds:
    """Scene b's borders and bar as bounds clipped to the canvas: the one environment rule (see env_class)."""
    e = EnvBounds()
    e.top = wp.min(state.borders[b, 0], scene.height)
    e.left = wp.min(state.borders[b, 1], scene.width)
    e.bottom_start = wp.max(scene.height - state.borders[b, 2], e.top)
    e.right_start = wp.max(scene.width - state.borders[b, 3], e.left)
    e.bar_first = wp.int32(0)
    e.bar_last = wp.int32(-1)
    if scene.has_bar != 0:
        e.bar_first = wp.max(state.bar_center[b] - scene.bar_half, 0)
        e.bar_last = wp.min(state.bar_center[b] + scene.bar_half, scene.width - 1)
    return e


@wp.func
def env_class(e: EnvBounds, row: wp.int32, col: wp.int32) -> wp.uint8:
    """The environment mask at (row, col): the bar over the border over free space."""
    m = _FREE
    if row < e.top or row >= e.bottom_start or col < e.left or col >= e.right_start:
        m = _BORDER
    if col >= e.bar_first and col <= e.bar_last:
        m = _BAR
    return m


@wp.func
def write_env_mask(scene: SceneParams, state: SceneState, b: wp.int32):
    """state.env_mask[b] from scene b's borders and bar centre."""
    e = env_bounds(scene, state, b)
    for row in range(scene.height):
        for col in range(scene.width):
            state.env_mask[b, row, col] = env_class(e, row, col)


@wp.kernel
def write_env_masks(scene: SceneParams, state: SceneState):
    """Every scene's env_mask from its borders and bar centre (after an explicit state is loaded)."""
    write_env_mask(scene, state, wp.tid())


@wp.kernel
def init_scenes(
    keys: SceneKeys,
    reset_mask: wp.array(dtype=wp.uint8),  # [B] 1: draw scene b anew
    scene: SceneParams,
    state: SceneState,
    tries_used: wp.array(dtype=wp.int32),  # [B] placement attempts, -1 where all max_tries failed
):
    """Draw the initial state of every scene whose reset_mask is set (one thread a scene)."""
    b = wp.tid()
    if reset_mask[b] == wp.uint8(0):
        return
    key = scene_key(keys.seed, keys.stream, keys.scene_index[b], keys.episode[b])
    radius = scene.radius
    num_balls = scene.num_balls

    top = uniform_int(key, CTR_BORDER + 0, scene.border_lo, scene.border_hi)
    left = uniform_int(key, CTR_BORDER + 1, scene.border_lo, scene.border_hi)
    bottom = uniform_int(key, CTR_BORDER + 2, scene.border_lo, scene.border_hi)
    right = uniform_int(key, CTR_BORDER + 3, scene.border_lo, scene.border_hi)
    state.borders[b, 0] = top
    state.borders[b, 1] = left
    state.borders[b, 2] = bottom
    state.borders[b, 3] = right
    c = wp.int32(-1)
    if scene.has_bar != 0:
        c = uniform_int(key, CTR_BAR, scene.bar_lo, scene.bar_hi)
    state.bar_center[b] = c
    bar_l = wp.float64(c - scene.bar_half)
    bar_r = wp.float64(c + scene.bar_half)
    write_env_mask(scene, state, b)

    # Centres uniform over the valid interior, redrawn together until they are 2r apart and clear of the bar:
    # the same distribution as the published "uniform over the canvas, reject" loop, with fewer wasted draws.
    ox = wp.float64(left)
    oy = wp.float64(top)
    span_x = wp.float64(scene.width - left - right - 1) - wp.float64(2.0) * radius
    span_y = wp.float64(scene.height - top - bottom - 1) - wp.float64(2.0) * radius
    min_d2 = wp.float64(4.0) * radius * radius
    tries = wp.int32(-1)
    for attempt in range(scene.max_tries):
        ok = wp.int32(1)
        for i in range(num_balls):
            ctr = CTR_POSITION + 2 * (attempt * num_balls + i)
            x = ox + radius + uniform01(key, ctr) * span_x
            y = oy + radius + uniform01(key, ctr + 1) * span_y
            state.position[b, i] = wp.vec2d(x, y)
            if scene.has_bar != 0:
                if (x - radius < bar_l and bar_l <= x + radius) or (x - radius <= bar_r and bar_r < x + radius):
                    ok = 0
        if ok != 0:
            for i in range(num_balls):
                for j in range(i):
                    d = state.position[b, i] - state.position[b, j]
                    if wp.dot(d, d) < min_d2:
                        ok = 0
        if ok != 0:
            tries = attempt + 1
            break
    tries_used[b] = tries

    struck = uniform_int(key, CTR_STRUCK, 0, num_balls - 1)
    speed = scene.speeds[uniform_int(key, CTR_SPEED, 0, scene.speeds.shape[0] - 1)]
    k = uniform_int(key, CTR_ANGLE, 0, scene.num_angles - 1)
    theta = wp.float64(k) * wp.float64(2.0) * PI / wp.float64(scene.num_angles)
    for i in range(num_balls):
        state.velocity[b, i] = wp.vec2d(wp.float64(0.0), wp.float64(0.0))
    state.velocity[b, struck] = wp.vec2d(wp.cos(theta), wp.sin(theta)) * (speed / (wp.float64(1.0) + scene.speed_eps))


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
    scene: SceneParams,
    state: SceneState,
    use_impulse: wp.int32,  # 1: add impulse to the velocities first
    impulse: wp.array2d(dtype=wp.vec2d),  # [B, N] px/frame
    collided: wp.array3d(dtype=wp.uint8),  # [B, N, N] scratch: pair (i, j) has collided this frame
):
    """Advance every scene by one frame of `substeps` substeps (one thread a scene).

    Order within a substep, as published: move; walls (then bar); ball pairs (i, j < i), each pair at most once a frame.
    """
    b = wp.tid()
    num_balls = scene.num_balls
    radius = scene.radius
    dt = scene.dt
    top = wp.float64(state.borders[b, 0])
    left = wp.float64(state.borders[b, 1])
    inner_h = wp.float64(scene.height - state.borders[b, 0] - state.borders[b, 2])
    inner_w = wp.float64(scene.width - state.borders[b, 1] - state.borders[b, 3])
    bar_l = wp.float64(state.bar_center[b] - scene.bar_half)
    bar_r = wp.float64(state.bar_center[b] + scene.bar_half)
    min_d2 = wp.float64(4.0) * radius * radius

    for i in range(num_balls):
        if use_impulse != 0:
            state.velocity[b, i] = state.velocity[b, i] + impulse[b, i]
        for j in range(num_balls):
            collided[b, i, j] = wp.uint8(0)

    for s in range(scene.substeps):
        for i in range(num_balls):
            p = state.position[b, i] + dt * state.velocity[b, i]
            v = state.velocity[b, i]
            vx = reflect_axis(p[0], v[0], left, inner_w, radius)
            vy = reflect_axis(p[1], v[1], top, inner_h, radius)
            if scene.has_bar != 0:
                if p[0] - radius < bar_l and bar_l < p[0] + radius:
                    vx = -wp.abs(vx)
                if p[0] - radius < bar_r and bar_r < p[0] + radius:
                    vx = wp.abs(vx)
            state.position[b, i] = p
            state.velocity[b, i] = wp.vec2d(vx, vy)
        for i in range(num_balls):
            for j in range(i):
                if collided[b, i, j] == wp.uint8(0):
                    d = state.position[b, i] - state.position[b, j]
                    d2 = wp.dot(d, d)
                    if d2 < min_d2:
                        w = d / wp.sqrt(d2)
                        vi = wp.dot(state.velocity[b, i], w)
                        vj = wp.dot(state.velocity[b, j], w)
                        mi = scene.masses[i]
                        mj = scene.masses[j]
                        # 1-D elastic law along the line of centres; for equal masses it swaps vi and vj exactly.
                        vi_new = ((mi - mj) * vi + wp.float64(2.0) * mj * vj) / (mi + mj)
                        vj_new = ((mj - mi) * vj + wp.float64(2.0) * mi * vi) / (mi + mj)
                        state.velocity[b, i] = state.velocity[b, i] + (vi_new - vi) * w
                        state.velocity[b, j] = state.velocity[b, j] + (vj_new - vj) * w
                        collided[b, i, j] = wp.uint8(1)
