"""Render kernels: record a frame of every scene, in the parallel form (render_frame) or the CPU's one pass.

On a CPU the frame buffers are far larger than the caches, so a separate background fill sends every frame to
memory and the ball pass then reads its lines back. The one-pass kernel instead builds each scene's frame in a
small scratch image that stays in the core's cache (background rows by memset, then the balls), and copies it to
the buffer once, with non-temporal (streaming) stores where the buffer is large: each output byte crosses the
memory bus once and no line is read for ownership first. On CUDA, where threads run at once, the parallel form (one
thread a ball, on a background filled beforehand) is the fast one.
"""

from __future__ import annotations

import warp as wp

from .draw_balls import draw_ball, record_ball
from .native_copies import copy_bytes, fill_bytes, fill_run
from .physics_kernels import env_bounds
from .scene_structs import BufferRows, FrameState, Images, ProfileLut, SceneParams, SceneState, ScratchBytes

wp.set_module_options({"enable_backward": False})


@wp.kernel
def render_frame(
    frame: wp.int32,
    scene: SceneParams,
    state: SceneState,
    lut: ProfileLut,
    images: Images,
    out: FrameState,
):
    """Record frame `frame` of every scene, one thread a (scene, ball): the parallel form, for CUDA.

    Images are indexed [scene * frames_per_scene + frame]. The caller has filled them with the static background;
    each thread records its ball and writes its lit pixels (draw_ball).
    """
    b, i = wp.tid()
    f = b * out.frames_per_scene + frame
    record_ball(b, i, f, scene.radius, state, out)
    if images.write_u8 == 0 and images.write_float == 0 and images.write_mask == 0:
        return
    draw_ball(b, i, f, scene, state, images, lut)


@wp.func
def fill_background(b: wp.int32, dst: wp.array(dtype=wp.uint8), offset: wp.int64, scene: SceneParams,
                    state: SceneState, grey_float: wp.float32, channels: wp.int32, as_float: wp.int32):
    """Scene b's background at element `offset` of dst: grey wherever env_class is not free, else 0.

    `channels` elements a pixel, bytes (as_float = 0) or float32s (an image plane: channels = 1). By runs of
    env_bounds: all 0, the top and bottom border rows as one run each, then per interior row its left and right
    border and the bar's columns.
    """
    height = scene.height
    width = scene.width
    grey_u8 = scene.grey
    e = env_bounds(scene, state, b)
    row_len = wp.int64(width * channels)
    fill_run(dst, offset, wp.int64(height) * row_len, 0, wp.float32(0.0), as_float)
    fill_run(dst, offset, wp.int64(e.top) * row_len, grey_u8, grey_float, as_float)
    fill_run(dst, offset + wp.int64(e.bottom_start) * row_len, wp.int64(height - e.bottom_start) * row_len, grey_u8,
             grey_float, as_float)
    if e.left > 0 or e.right_start < width or e.bar_last >= e.bar_first:
        for row in range(e.top, e.bottom_start):
            o = offset + wp.int64(row) * row_len
            fill_run(dst, o, wp.int64(e.left * channels), grey_u8, grey_float, as_float)
            fill_run(dst, o + wp.int64(e.right_start * channels), wp.int64((width - e.right_start) * channels),
                     grey_u8, grey_float, as_float)
            fill_run(dst, o + wp.int64(e.bar_first * channels), wp.int64((e.bar_last - e.bar_first + 1) * channels),
                     grey_u8, grey_float, as_float)


@wp.kernel
def render_frame_one_pass(
    frame: wp.int32,
    scene: SceneParams,
    state: SceneState,
    lut: ProfileLut,
    scratch: Images,
    scratch_bytes: ScratchBytes,
    buffer_rows: BufferRows,
    streaming: wp.int32,  # 1: copy out with streaming stores
    out: FrameState,
):
    """Record frame `frame` of every scene, one thread a scene: the one-pass form, for the CPU.

    The thread builds the scene's images in scratch slot b % slots (background, then draw_ball for every ball in
    ascending order) and copies them to image b * frames_per_scene + frame of the buffers (buffer_rows: the same
    memory as bytes, a row an image). Warp's CPU backend runs a launch's threads one after another, so one slot
    serves them all there; with one slot per scene any device could run it.
    The output equals fill-then-render_frame's byte for byte (tested): the same draw_ball on the same background.
    """
    b = wp.tid()
    f = b * out.frames_per_scene + frame
    for i in range(scene.num_balls):
        record_ball(b, i, f, scene.radius, state, out)
    if scratch.write_u8 == 0 and scratch.write_float == 0 and scratch.write_mask == 0:
        return
    slot = b % scratch.pixels_u8.shape[0]
    plane = wp.int64(scene.height * scene.width)
    grey_float = wp.float32(scene.grey) / wp.float32(255.0)
    if scratch.write_u8 != 0:
        fill_background(b, scratch_bytes.pixels_u8, wp.int64(slot) * plane * wp.int64(3), scene, state, grey_float, 3,
                        0)
    if scratch.write_float != 0:
        for ch in range(3):
            fill_background(b, scratch_bytes.pixels_float, wp.int64(slot * 3 + ch) * plane, scene, state, grey_float,
                            1, 1)
    if scratch.write_mask != 0:
        fill_bytes(scratch_bytes.ball_mask, wp.int64(slot) * plane, 0, plane)
    for i in range(scene.num_balls):
        draw_ball(b, i, slot, scene, state, scratch, lut)
    if scratch.write_u8 != 0:
        n = plane * wp.int64(3)
        copy_bytes(buffer_rows.pixels_u8, f, scratch_bytes.pixels_u8, wp.int64(slot) * n, n, streaming)
    if scratch.write_float != 0:
        n = plane * wp.int64(12)
        copy_bytes(buffer_rows.pixels_float, f, scratch_bytes.pixels_float, wp.int64(slot) * n, n, streaming)
    if scratch.write_mask != 0:
        copy_bytes(buffer_rows.ball_mask, f, scratch_bytes.ball_mask, wp.int64(slot) * plane, plane, streaming)
