"""The argument bundles of the kernels: scene constants, scene state, draw keys, render targets, the profile table."""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class SceneParams:
    """The constants of one SceneConfig, shared by every scene of a batch (filled by BilliardSim from the config)."""

    height: wp.int32  # H, rows
    width: wp.int32  # W, columns
    num_balls: wp.int32  # N
    radius: wp.float64  # px, every ball
    border_lo: wp.int32  # each border width is drawn from [border_lo, border_hi] px
    border_hi: wp.int32
    has_bar: wp.int32  # 1: a split bar whose centre column is drawn from [bar_lo, bar_hi]
    bar_lo: wp.int32
    bar_hi: wp.int32
    bar_half: wp.int32  # the bar covers columns centre - bar_half .. centre + bar_half
    has_env: wp.int32  # 1 where borders or a bar can exist: the render must look at env_mask
    speeds: wp.array(dtype=wp.float64)  # [S] px/frame, the struck ball's speed is one of them
    num_angles: wp.int32  # the struck ball's direction is k * 2 pi / num_angles
    speed_eps: wp.float64  # the published direction normalisation |d| + speed_eps
    max_tries: wp.int32  # placement attempts before a scene is reported failed
    substeps: wp.int32  # per frame
    dt: wp.float64  # substep length in frames
    masses: wp.array(dtype=wp.float64)  # [N]
    colors: wp.array(dtype=wp.vec3d)  # [N] rgb in [0, 1]
    grey: wp.int32  # 8-bit value of border and bar pixels


@wp.struct
class SceneState:
    """The state of every scene of a batch: torch tensors of BilliardSim, viewed without copies."""

    position: wp.array2d(dtype=wp.vec2d)  # [B, N] px
    velocity: wp.array2d(dtype=wp.vec2d)  # [B, N] px/frame
    borders: wp.array2d(dtype=wp.int32)  # [B, 4] top, left, bottom, right widths px
    bar_center: wp.array(dtype=wp.int32)  # [B] column, -1 without bar
    env_mask: wp.array3d(dtype=wp.uint8)  # [B, H, W] ENV_FREE / ENV_BORDER / ENV_BAR


@wp.struct
class SceneKeys:
    """What a scene's random draws are a pure function of: scene b is scene scene_index[b] of (seed, stream)."""

    seed: wp.uint32  # the dataset seed
    stream: wp.uint32  # the split's stream (scene_config.split_stream)
    scene_index: wp.array(dtype=wp.int64)  # [B]
    episode: wp.array(dtype=wp.int32)  # [B]


@wp.struct
class EnvBounds:
    """Scene b's environment as column and row bounds clipped to the canvas (env_bounds): what is not free."""

    top: wp.int32  # rows < top are border
    bottom_start: wp.int32  # rows >= bottom_start are border
    left: wp.int32  # columns < left are border
    right_start: wp.int32  # columns >= right_start are border
    bar_first: wp.int32  # columns bar_first .. bar_last are bar (bar_last < bar_first: no bar)
    bar_last: wp.int32


@wp.struct
class ProfileLut:
    """The exact 8-bit table of the ball profile (profile_table.profile_tables) on the device."""

    scale: wp.float64  # cells per unit of q = d^2 / r^2
    cells: wp.array(dtype=wp.vec2d)  # [cells] (threshold, level at the cell's start)
    q_visible: wp.float64  # a ball is seen (ball mask) at q below this
    q_zero: wp.float64  # the smallest q at level 0


@wp.struct
class Images:
    """Where balls are drawn: the frame buffers (parallel render) or a scratch slot (one-pass render)."""

    write_u8: wp.int32  # 1: pixels_u8 is an output
    write_float: wp.int32  # 1: pixels_float is an output
    write_mask: wp.int32  # 1: ball_mask is an output
    pixels_u8: wp.array3d(dtype=wp.vec3ub)  # [images, H, W] rgb
    pixels_float: wp.array4d(dtype=wp.float32)  # [images, 3, H, W] in [0, 1]
    ball_mask: wp.array3d(dtype=wp.uint8)  # [images, H, W] 0 none, k = ball k-1


@wp.struct
class ScratchBytes:
    """The scratch slots of Images as flat bytes, for memset and the copy out."""

    pixels_u8: wp.array(dtype=wp.uint8)  # [slots * H * W * 3]
    pixels_float: wp.array(dtype=wp.uint8)  # [slots * 3 * H * W * 4]
    ball_mask: wp.array(dtype=wp.uint8)  # [slots * H * W]


@wp.struct
class BufferRows:
    """The frame buffers as bytes, an image a row: rows are 64-bit offsets, so buffers may pass 2**31 bytes."""

    pixels_u8: wp.array2d(dtype=wp.uint8)  # [B * T, H * W * 3]
    pixels_float: wp.array2d(dtype=wp.uint8)  # [B * T, 3 * H * W * 4]
    ball_mask: wp.array2d(dtype=wp.uint8)  # [B * T, H * W]


@wp.struct
class FrameState:
    """Per-frame records of every ball, image f = scene * frames_per_scene + frame of the buffers."""

    frames_per_scene: wp.int32  # T
    boxes: wp.array2d(dtype=wp.vec4f)  # [B * T, N] x1, y1, x2, y2 px
    position: wp.array2d(dtype=wp.vec2f)  # [B * T, N] px, state at the start of the frame
    velocity: wp.array2d(dtype=wp.vec2f)  # [B * T, N] px/frame
