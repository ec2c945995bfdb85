"""Drawing one ball into an image (draw_ball) and recording its box and state (record_ball), for both render forms.

Only pixels whose centres lie within REACH = 1.6 r of a ball are visited: beyond that its profile is below 1e-18.
A pixel that other balls reach too gets the sum of all of them, so pixels shared by two balls get the same value
whichever ball writes them (last). A pixel that only its own ball reaches, when that ball's colour channels are 0 or
1, takes its level from the exact table (profile_table) instead of exp.
"""

from __future__ import annotations

import warp as wp

from .profile_table import profile_level
from .scene_structs import FrameState, Images, ProfileLut, SceneParams, SceneState

wp.set_module_options({"enable_backward": False})

REACH = wp.constant(wp.float64(1.6))
"""Radii from a ball's centre within which its pixels are visited."""


@wp.func
def intensity(px: wp.float64, py: wp.float64, c: wp.vec2d, inv_r2: wp.float64) -> wp.float64:
    """The published ball profile exp(-((d^2 / r^2)^4)) at a pixel centre."""
    dx = px - c[0]
    dy = py - c[1]
    q = (dx * dx + dy * dy) * inv_r2
    q2 = q * q
    return wp.exp(-(q2 * q2))


@wp.func
def is_unit_channel(x: wp.float64) -> wp.bool:
    """A colour channel of exactly 0 or 1: such a ball's level is the same in every lit channel (the table's)."""
    return x == wp.float64(0.0) or x == wp.float64(1.0)


@wp.func
def store_pixel(img: Images, f: wp.int32, row: wp.int32, col: wp.int32, r8: wp.int32, g8: wp.int32, b8: wp.int32,
                owner: wp.int32):
    """Write one lit pixel to every enabled output of image f."""
    if img.write_u8 != 0:
        img.pixels_u8[f, row, col] = wp.vec3ub(wp.uint8(r8), wp.uint8(g8), wp.uint8(b8))
    if img.write_float != 0:
        # Quantised like the stored frames, so a model sees the same input from a dataset or a live env.
        img.pixels_float[f, 0, row, col] = wp.float32(wp.float64(r8) / wp.float64(255.0))
        img.pixels_float[f, 1, row, col] = wp.float32(wp.float64(g8) / wp.float64(255.0))
        img.pixels_float[f, 2, row, col] = wp.float32(wp.float64(b8) / wp.float64(255.0))
    if img.write_mask != 0:
        img.ball_mask[f, row, col] = wp.uint8(owner)


@wp.func
def record_ball(b: wp.int32, i: wp.int32, f: wp.int32, radius: wp.float64, state: SceneState, out: FrameState):
    """Record ball i of scene b as image f: its box (x1, y1, x2, y2), position and velocity in float32."""
    c = state.position[b, i]
    v = state.velocity[b, i]
    rf = wp.float32(radius)
    cf = wp.vec2f(wp.float32(c[0]), wp.float32(c[1]))
    out.boxes[f, i] = wp.vec4f(cf[0] - rf, cf[1] - rf, cf[0] + rf, cf[1] + rf)
    out.position[f, i] = cf
    out.velocity[f, i] = wp.vec2f(wp.float32(v[0]), wp.float32(v[1]))


@wp.func
def neighbour_bits(position: wp.array2d(dtype=wp.vec2d), b: wp.int32, i: wp.int32, num_balls: wp.int32,
                   reach2: wp.float64) -> wp.uint64:
    """Bit k set for every other ball k whose disc of reach can overlap ball i's: only they share its pixels."""
    c = position[b, i]
    neighbours = wp.uint64(0)
    for k in range(num_balls):
        if k != i:
            d = position[b, k] - c
            if wp.dot(d, d) < wp.float64(4.0) * reach2:
                neighbours = neighbours | (wp.uint64(1) << wp.uint64(k))
    return neighbours


@wp.func
def is_neighbour(neighbours: wp.uint64, k: wp.int32) -> wp.bool:
    """Is bit k of neighbour_bits set."""
    return (neighbours & (wp.uint64(1) << wp.uint64(k))) != wp.uint64(0)


@wp.func
def draw_lone_disc(b: wp.int32, i: wp.int32, f: wp.int32, scene: SceneParams, state: SceneState, img: Images,
                   lut: ProfileLut):
    """Ball i alone on its disc, unit colour, no float image: every free pixel's level comes from the table.

    Beyond q_zero and q_visible the ball leaves the background as it is, so only the disc out to
    sqrt(max(q_zero, q_visible)) r is visited: exactly the rows and columns whose centres lie within fast_reach (its
    margin covers the rounding of the bounds). Float images take draw_shared_disc, which keeps this loop lean.
    """
    c = state.position[b, i]
    radius = scene.radius
    inv_r2 = wp.float64(1.0) / (radius * radius)
    own = scene.colors[i]
    cr = wp.int32(own[0])
    cg = wp.int32(own[1])
    cb = wp.int32(own[2])
    fast_reach = radius * wp.sqrt(wp.max(lut.q_zero, lut.q_visible)) * wp.float64(1.000001)
    fast_reach2 = fast_reach * fast_reach
    row = wp.max(0, wp.int32(wp.ceil(c[1] - wp.float64(0.5) - fast_reach)))
    row1 = wp.min(scene.height - 1, wp.int32(wp.floor(c[1] - wp.float64(0.5) + fast_reach)))
    # while loops, with the pixel centre stepped by 1.0 (exact: integers + 0.5): leaner than range() here.
    while row <= row1:
        dy = (wp.float64(row) + wp.float64(0.5)) - c[1]
        dy2 = dy * dy
        h2 = fast_reach2 - dy2
        if h2 > wp.float64(0.0):
            half = wp.sqrt(h2)
            col = wp.max(0, wp.int32(wp.ceil(c[0] - wp.float64(0.5) - half)))
            col1 = wp.min(scene.width - 1, wp.int32(wp.floor(c[0] - wp.float64(0.5) + half)))
            px = wp.float64(col) + wp.float64(0.5)
            while col <= col1:
                # Free pixels are written whatever their level: where it is 0 the pixel is the free background
                # (0) anyway, and no other ball reaches it, so no branch on the level is needed.
                free = True
                if scene.has_env != 0:
                    free = state.env_mask[b, row, col] == wp.uint8(0)
                dx = px - c[0]
                q = (dx * dx + dy2) * inv_r2
                level = profile_level(q, lut.scale, lut.cells)
                if free:
                    if img.write_u8 != 0:
                        rgb = wp.vec3ub(wp.uint8(level * cr), wp.uint8(level * cg), wp.uint8(level * cb))
                        img.pixels_u8[f, row, col] = rgb
                    if img.write_mask != 0:
                        img.ball_mask[f, row, col] = wp.uint8(wp.where(q < lut.q_visible, i + 1, 0))
                col = col + 1
                px = px + wp.float64(1.0)
        row = row + 1


@wp.func
def others_reaching(position: wp.array2d(dtype=wp.vec2d), b: wp.int32, i: wp.int32, num_balls: wp.int32,
                    neighbours: wp.uint64, px: wp.float64, py: wp.float64, reach2: wp.float64) -> wp.int32:
    """How many balls other than i reach pixel centre (px, py); ascending k, so every thread sums alike."""
    others = wp.int32(0)
    for k in range(num_balls):
        if k != i and is_neighbour(neighbours, k):
            ck = position[b, k]
            dx = px - ck[0]
            dy = py - ck[1]
            if dx * dx + dy * dy < reach2:
                others = others + 1
    return others


@wp.func
def summed_profiles(position: wp.array2d(dtype=wp.vec2d), colors: wp.array(dtype=wp.vec3d), b: wp.int32,
                    i: wp.int32, num_balls: wp.int32, neighbours: wp.uint64, px: wp.float64, py: wp.float64,
                    reach2: wp.float64, inv_r2: wp.float64):
    """The colour sum of every ball reaching (px, py) by exp, its largest term, and that term's ball + 1 (owner)."""
    total = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    best = wp.float64(0.0)
    owner = wp.int32(0)
    for k in range(num_balls):
        if k == i or is_neighbour(neighbours, k):
            ck = position[b, k]
            dx = px - ck[0]
            dy = py - ck[1]
            if dx * dx + dy * dy < reach2:
                g = intensity(px, py, ck, inv_r2)
                total = total + colors[k] * g
                if g > best:
                    best = g
                    owner = k + 1
    return total, best, owner


@wp.func
def to_level(x: wp.float64) -> wp.float64:
    """A summed channel in 8-bit levels, saturated at 255 and rounded half up (as the published frames)."""
    return wp.floor(wp.min(x, wp.float64(1.0)) * wp.float64(255.0) + wp.float64(0.5))


@wp.func
def draw_shared_disc(b: wp.int32, i: wp.int32, f: wp.int32, neighbours: wp.uint64, unit_colour: wp.bool,
                     scene: SceneParams, state: SceneState, img: Images, lut: ProfileLut):
    """Ball i's free pixels where other balls may reach too, or into float images: per pixel, the table where ball
    i is alone and its colour is unit, else the exp sum of every ball there."""
    c = state.position[b, i]
    radius = scene.radius
    num_balls = scene.num_balls
    reach = REACH * radius
    reach2 = reach * reach
    inv_r2 = wp.float64(1.0) / (radius * radius)
    own = scene.colors[i]
    cr = wp.int32(own[0])
    cg = wp.int32(own[1])
    cb = wp.int32(own[2])
    lit_colour = wp.max(cr, wp.max(cg, cb))
    row0 = wp.max(0, wp.int32(wp.floor(c[1] - wp.float64(0.5) - reach)))
    row1 = wp.min(scene.height - 1, wp.int32(wp.ceil(c[1] - wp.float64(0.5) + reach)))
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
        col1 = wp.min(scene.width - 1, wp.int32(wp.ceil(c[0] - wp.float64(0.5) + half)))
        for col in range(col0, col1 + 1):
            if scene.has_env != 0:
                if state.env_mask[b, row, col] != wp.uint8(0):
                    continue
            px = wp.float64(col) + wp.float64(0.5)
            others = others_reaching(state.position, b, i, num_balls, neighbours, px, py, reach2)
            if others == 0 and unit_colour:
                # This ball alone: the exact table, as in draw_lone_disc (nothing at all beyond its own reach).
                dx = px - c[0]
                d2 = dx * dx + dy0 * dy0
                if d2 >= reach2:
                    continue
                q = d2 * inv_r2
                level = profile_level(q, lut.scale, lut.cells)
                owner = wp.int32(0)
                if q < lut.q_visible:
                    owner = i + 1
                elif level * lit_colour == 0:
                    continue
                store_pixel(img, f, row, col, level * cr, level * cg, level * cb, owner)
                continue
            total, best, owner = summed_profiles(state.position, scene.colors, b, i, num_balls, neighbours, px, py,
                                                 reach2, inv_r2)
            if best < visible:
                owner = 0
                # Every term is below 1/510 here; with several of them the sum could still round up, so skip the
                # write (the background is already in place) only when the channels round to 0.
            r8 = to_level(total[0])
            g8 = to_level(total[1])
            b8 = to_level(total[2])
            if owner == 0 and r8 + g8 + b8 == wp.float64(0.0):
                continue
            store_pixel(img, f, row, col, wp.int32(r8), wp.int32(g8), wp.int32(b8), owner)


@wp.func
def draw_ball(b: wp.int32, i: wp.int32, f: wp.int32, scene: SceneParams, state: SceneState, img: Images,
              lut: ProfileLut):
    """Write the lit pixels of ball i of scene b into image f of img, which holds the background already."""
    reach = REACH * scene.radius
    neighbours = neighbour_bits(state.position, b, i, scene.num_balls, reach * reach)
    own = scene.colors[i]
    unit_colour = is_unit_channel(own[0]) and is_unit_channel(own[1]) and is_unit_channel(own[2])
    if neighbours == wp.uint64(0) and unit_colour and img.write_float == 0:
        draw_lone_disc(b, i, f, scene, state, img, lut)
    else:
        draw_shared_disc(b, i, f, neighbours, unit_colour, scene, state, img, lut)
