"""BilliardSim: a batch of billiard scenes whose state and outputs are torch tensors that the Warp kernels write in place."""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import tempfile
from dataclasses import dataclass

import torch
import warp as wp

from .simb_errors import SimbError
from .scene_config import GREY_U8, SceneConfig
from .warp_kernels import scene_structs as S
from .warp_kernels.physics_kernels import init_scenes, step_frame, write_env_masks
from .warp_kernels.profile_table import profile_tables
from .warp_kernels.render_kernels import render_frame, render_frame_one_pass

_wp_ready = False

NO_DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
"""What Warp's native start-up prints on every machine without a GPU; simb runs on the CPU there, as documented."""


@contextlib.contextmanager
def _native_stderr_without(line_start: str):
    """Capture what native code writes to file descriptor 2 and pass on every line except those starting so."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = [ln for ln in captured.read().decode(errors="replace").splitlines(True)
                    if not ln.startswith(line_start)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


def init_warp() -> None:
    """Initialise Warp once per process, without its no-GPU warning (other start-up messages are passed on)."""
    global _wp_ready
    if not _wp_ready:
        with _native_stderr_without(NO_DRIVER_WARNING):
            wp.init()
        _wp_ready = True


OUTPUTS = ("pixels", "pixels_float", "ball_mask")
"""Optional image outputs; boxes, positions and velocities are always recorded."""

STREAMING_MIN_BYTES = 64 << 20
"""Image buffers larger than this (bytes, all outputs together) are written with streaming stores on the CPU."""


@dataclass
class FrameBuffers:
    """Preallocated outputs for `frames` frames of every scene; the kernels write into them, torch reads them."""

    boxes: torch.Tensor  # [B, T, N, 4] float32 (x1, y1, x2, y2) px
    position: torch.Tensor  # [B, T, N, 2] float32 (x, y) px, state at the start of each frame
    velocity: torch.Tensor  # [B, T, N, 2] float32 px/frame
    pixels: torch.Tensor | None  # [B, T, H, W, 3] uint8
    pixels_float: torch.Tensor | None  # [B, T, 3, H, W] float32 in [0, 1]
    ball_mask: torch.Tensor | None  # [B, T, H, W] uint8, 0 = no ball, k = ball k-1


def _zero(t: torch.Tensor) -> None:
    """Zero a buffer: numpy's fill on the CPU (measured ~20 % faster than torch's zero_ here), torch elsewhere."""
    if t.device.type == "cpu" and t.is_contiguous():
        t.numpy().fill(0)
    else:
        t.zero_()


class BilliardSim:
    """B scenes of one SceneConfig, simulated on `device` ("cpu" or "cuda[:i]") by one kernel launch per phase.

    State (float64, so published trajectories are reproduced): `state_position`, `state_velocity` [B, N, 2];
    per scene: `borders` [B, 4] (top, left, bottom, right), `bar_center` [B] (-1 without bar),
    `env_mask` [B, H, W] uint8. All are torch tensors that Warp views without copies.
    """

    def __init__(
        self,
        config: SceneConfig,
        num_scenes: int,
        device: str | torch.device = "cpu",
        frames: int = 1,
        outputs: tuple[str, ...] = ("pixels",),
        one_pass: bool | None = None,
    ) -> None:
        if not isinstance(num_scenes, int) or num_scenes < 1:
            raise SimbError(f"num_scenes={num_scenes!r}: must be an integer >= 1")
        if not isinstance(frames, int) or frames < 1:
            raise SimbError(f"frames={frames!r}: must be an integer >= 1")
        unknown = set(outputs) - set(OUTPUTS)
        if unknown:
            raise SimbError(f"outputs={tuple(outputs)!r}: unknown {', '.join(sorted(unknown))}; "
                            f"allowed: {', '.join(OUTPUTS)}")
        init_warp()
        self.config = config
        self.num_scenes = B = num_scenes
        self.frames = T = frames
        self.device = torch.device(device)
        self.wp_device = wp.device_from_torch(self.device)
        self.outputs = tuple(outputs)
        H, W, N = config.height, config.width, config.num_balls
        dev = self.device

        self.state_position = torch.zeros(B, N, 2, dtype=torch.float64, device=dev)  # [B, N, 2] px
        self.state_velocity = torch.zeros(B, N, 2, dtype=torch.float64, device=dev)  # [B, N, 2] px/frame
        self.borders = torch.zeros(B, 4, dtype=torch.int32, device=dev)  # [B, 4] top, left, bottom, right
        self.bar_center = torch.full((B,), -1, dtype=torch.int32, device=dev)  # [B]
        self.env_mask = torch.zeros(B, H, W, dtype=torch.uint8, device=dev)  # [B, H, W]
        self.scene_index = torch.zeros(B, dtype=torch.int64, device=dev)  # [B]
        self.episode = torch.zeros(B, dtype=torch.int32, device=dev)  # [B]
        self.tries_used = torch.zeros(B, dtype=torch.int32, device=dev)  # [B]
        self._collided = torch.zeros(B, N, N, dtype=torch.uint8, device=dev)  # [B, N, N]
        self._impulse64 = torch.zeros(B, N, 2, dtype=torch.float64, device=dev)  # [B, N, 2]
        self._speeds = torch.tensor(config.speeds, dtype=torch.float64, device=dev)  # [S]
        self._masses = torch.tensor(config.mass_array(), dtype=torch.float64, device=dev)  # [N]
        self._colors = torch.tensor(config.color_array(), dtype=torch.float64, device=dev)  # [N, 3]
        self._all = torch.ones(B, dtype=torch.uint8, device=dev)  # [B] reset mask of every scene
        # One-element stand-ins for outputs that are off: a kernel argument must be an array of the right type.
        self._dummy_u8 = torch.zeros(1, 1, 1, 3, dtype=torch.uint8, device=dev)  # [1, 1, 1, 3]
        self._dummy_f = torch.zeros(1, 1, 1, 1, dtype=torch.float32, device=dev)  # [1, 1, 1, 1]
        self._dummy_mask = torch.zeros(1, 1, 1, dtype=torch.uint8, device=dev)  # [1, 1, 1]

        self.buffers = FrameBuffers(  # shapes and units: see FrameBuffers
            boxes=torch.zeros(B, T, N, 4, dtype=torch.float32, device=dev),
            position=torch.zeros(B, T, N, 2, dtype=torch.float32, device=dev),
            velocity=torch.zeros(B, T, N, 2, dtype=torch.float32, device=dev),
            pixels=torch.zeros(B, T, H, W, 3, dtype=torch.uint8, device=dev) if "pixels" in outputs else None,
            pixels_float=torch.zeros(B, T, 3, H, W, dtype=torch.float32, device=dev) if "pixels_float" in outputs else None,
            ball_mask=torch.zeros(B, T, H, W, dtype=torch.uint8, device=dev) if "ball_mask" in outputs else None,
        )
        self._has_border = config.border_range[1] > 0 or config.has_bar
        # The CPU renders each frame in one pass through a cache-sized scratch image (render_kernels.render_frame_one_pass);
        # other devices fill the background and then run the (scene, ball)-parallel render_frame.
        # (one_pass=False forces the parallel form anywhere, e.g. to compare the two; True on CUDA is correct but slow.)
        self.one_pass = self.device.type == "cpu" if one_pass is None else bool(one_pass)
        # Streaming stores pay off when the buffers are far larger than the caches (a dataset's frames); an env's
        # single frame is read back at once, so it stays in cache instead.
        image_bytes = sum(t.numel() * t.element_size() for t in (self.buffers.pixels, self.buffers.pixels_float,
                                                                  self.buffers.ball_mask) if t is not None)
        self.streaming_stores = image_bytes > STREAMING_MIN_BYTES
        if self.one_pass:
            # One scratch slot (a few hundred KB) on the CPU, whose Warp backend runs a launch's threads one after
            # another; one a scene elsewhere, where they run at once.
            slots = 1 if self.device.type == "cpu" else B
            self._scratch_pixels = torch.zeros(slots, H, W, 3, dtype=torch.uint8, device=dev)  # [slots, H, W, 3]
            self._scratch_float = torch.zeros(slots, 3, H, W, dtype=torch.float32, device=dev)  # [slots, 3, H, W]
            self._scratch_mask = torch.zeros(slots, H, W, dtype=torch.uint8, device=dev)  # [slots, H, W]
        self._make_views()

    # ----------------------------------------------------------------------------------------------
    def _make_views(self) -> None:
        """The kernels' argument bundles, made once: Warp views of the torch tensors, so kernels write torch memory."""
        cfg = self.config
        B, T, N = self.num_scenes, self.frames, cfg.num_balls
        H, W = cfg.height, cfg.width
        fb = self.buffers
        v = wp.from_torch
        bar = cfg.bar_center_range or (-1, -1)

        scene = S.SceneParams()
        scene.height, scene.width, scene.num_balls, scene.radius = H, W, N, float(cfg.radius)
        scene.border_lo, scene.border_hi = cfg.border_range
        scene.has_bar, scene.bar_lo, scene.bar_hi, scene.bar_half = int(cfg.has_bar), bar[0], bar[1], cfg.bar_half
        scene.has_env = int(self._has_border)
        scene.speeds = v(self._speeds)
        scene.num_angles, scene.speed_eps, scene.max_tries = cfg.num_angles, float(cfg.speed_eps), cfg.init_max_tries
        scene.substeps, scene.dt = cfg.substeps, float(cfg.dt)
        scene.masses = v(self._masses)
        scene.colors = v(self._colors, dtype=wp.vec3d)
        scene.grey = GREY_U8
        self._w_scene = scene

        state = S.SceneState()
        state.position = v(self.state_position, dtype=wp.vec2d)
        state.velocity = v(self.state_velocity, dtype=wp.vec2d)
        state.borders = v(self.borders)
        state.bar_center = v(self.bar_center)
        state.env_mask = v(self.env_mask)
        self._w_state = state

        keys = S.SceneKeys()
        keys.scene_index = v(self.scene_index)
        keys.episode = v(self.episode)
        self._w_keys = keys
        self._w_tries = v(self.tries_used)
        self._w_collided = v(self._collided)
        self._w_impulse = v(self._impulse64, dtype=wp.vec2d)
        self._w_all = v(self._all)

        out = S.FrameState()
        out.frames_per_scene = T
        out.boxes = v(fb.boxes.view(B * T, N, 4), dtype=wp.vec4f)
        out.position = v(fb.position.view(B * T, N, 2), dtype=wp.vec2f)
        out.velocity = v(fb.velocity.view(B * T, N, 2), dtype=wp.vec2f)
        self._w_out = out
        self._w_lut = _profile_lut(self.wp_device.alias)

        u8 = fb.pixels.view(B * T, H, W, 3) if fb.pixels is not None else self._dummy_u8  # [B*T, H, W, 3]
        fl = fb.pixels_float.view(B * T, 3, H, W) if fb.pixels_float is not None else self._dummy_f  # [B*T, 3, H, W]
        bm = fb.ball_mask.view(B * T, H, W) if fb.ball_mask is not None else self._dummy_mask  # [B*T, H, W]
        writes = (int(fb.pixels is not None), int(fb.pixels_float is not None), int(fb.ball_mask is not None))
        self._w_images = _images(u8, fl, bm, writes)

        def rows_of_bytes(t: torch.Tensor) -> wp.array:
            return v(t.reshape(t.shape[0], -1).view(torch.uint8))  # [images, bytes of one image]

        rows = S.BufferRows()
        rows.pixels_u8, rows.pixels_float, rows.ball_mask = map(rows_of_bytes, (u8, fl, bm))
        self._w_rows = rows
        if self.one_pass:
            sp, sf, sm = self._scratch_pixels, self._scratch_float, self._scratch_mask
            self._w_scratch = _images(sp, sf, sm, writes)
            flat = S.ScratchBytes()
            flat.pixels_u8, flat.pixels_float, flat.ball_mask = (v(t.reshape(-1).view(torch.uint8)) for t in (sp, sf, sm))
            self._w_scratch_bytes = flat

    # ----------------------------------------------------------------------------------------------
    def reset(
        self,
        seed: int,
        stream: int,
        scene_index: torch.Tensor,
        episode: torch.Tensor | int = 0,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Draw new initial states: scene b becomes scene `scene_index[b]` of (seed, stream) at `episode[b]`.

        With `mask` ([B] bool), only the masked scenes are reset (no host sync). Check `failed_scenes()` afterwards
        where an impossible configuration is possible.
        """
        self.scene_index.copy_(scene_index.to(self.device, torch.int64))
        if isinstance(episode, int):
            self.episode.fill_(episode)
        else:
            self.episode.copy_(episode.to(self.device, torch.int32))
        w_mask = self._w_all if mask is None else wp.from_torch(mask.to(self.device, torch.uint8).contiguous())
        self._w_keys.seed = seed & 0xFFFFFFFF
        self._w_keys.stream = stream & 0xFFFFFFFF
        wp.launch(init_scenes, dim=self.num_scenes, inputs=[self._w_keys, w_mask, self._w_scene, self._w_state],
                  outputs=[self._w_tries], device=self.wp_device)

    def failed_scenes(self) -> torch.Tensor:
        """Indices of scenes whose initial state could not be placed within init_max_tries (host sync)."""
        return torch.nonzero(self.tries_used < 0).flatten().cpu()

    def set_state(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor,
        borders: torch.Tensor | None = None,
        bar_center: torch.Tensor | None = None,
    ) -> None:
        """Load an explicit state (e.g. a golden scene's frame): position, velocity [B, N, 2] px, px/frame."""
        self.state_position.copy_(position.to(self.device, torch.float64))
        self.state_velocity.copy_(velocity.to(self.device, torch.float64))
        if borders is not None:
            self.borders.copy_(borders.to(self.device, torch.int32))
        if bar_center is not None:
            self.bar_center.copy_(bar_center.to(self.device, torch.int32))
        wp.launch(write_env_masks, dim=self.num_scenes, inputs=[self._w_scene, self._w_state], device=self.wp_device)

    # ----------------------------------------------------------------------------------------------
    def step(self, impulse: torch.Tensor | None = None) -> None:
        """Advance every scene by one frame; `impulse` [B, N, 2] px/frame is added to the velocities first."""
        if impulse is not None:
            self._impulse64.copy_(impulse)
        wp.launch(step_frame, dim=self.num_scenes,
                  inputs=[self._w_scene, self._w_state, int(impulse is not None), self._w_impulse, self._w_collided],
                  device=self.wp_device)

    def fill_background(self, frame: int | None = None) -> None:
        """Reset image buffers to the static background: every frame (None) or one frame index."""
        fb = self.buffers
        sl = slice(None) if frame is None else slice(frame, frame + 1)
        # Grey wherever the environment mask is not free. Only this parallel form reads the map: the CPU's one-pass
        # render draws its background from the border widths and bar centre (render_kernels.fill_background).
        background = (self.env_mask != 0).to(torch.uint8) * GREY_U8 if self._has_border else None  # [B, H, W]
        if fb.pixels is not None:
            if self._has_border:
                fb.pixels[:, sl].copy_(background[:, None, :, :, None].expand_as(fb.pixels[:, sl]))
            else:
                _zero(fb.pixels[:, sl])
        if fb.pixels_float is not None:
            if self._has_border:
                grey = background.to(torch.float32).div_(255.0)  # [B, H, W]
                fb.pixels_float[:, sl].copy_(grey[:, None, None].expand_as(fb.pixels_float[:, sl]))
            else:
                _zero(fb.pixels_float[:, sl])
        if fb.ball_mask is not None:
            _zero(fb.ball_mask[:, sl])

    def render(self, frame: int = 0, fill: bool = True) -> None:
        """Record the current state as frame `frame` of the buffers (boxes, state, and the enabled images).

        With fill=False the caller promises the frame already holds the background (e.g. after fill_background());
        the CPU's one-pass render writes whole frames and needs no fill either way.
        """
        if not 0 <= frame < self.frames:
            raise SimbError(f"frame={frame!r}: not a frame of the buffers; allowed 0..{self.frames - 1}")
        common = [frame, self._w_scene, self._w_state, self._w_lut]
        if self.one_pass:
            # Background and balls in one pass: the frame is written whole, whatever `fill` says.
            wp.launch(render_frame_one_pass, dim=self.num_scenes,
                      inputs=[*common, self._w_scratch, self._w_scratch_bytes, self._w_rows, int(self.streaming_stores)],
                      outputs=[self._w_out], device=self.wp_device)
            return
        if fill:
            self.fill_background(frame)
        wp.launch(render_frame, dim=(self.num_scenes, self.config.num_balls), inputs=[*common, self._w_images],
                  outputs=[self._w_out], device=self.wp_device)

    def run(self, frames: int | None = None) -> FrameBuffers:
        """Record `frames` consecutive frames (default: the buffer length) from the current state: render, step, ..."""
        T = self.frames if frames is None else frames
        if not self.one_pass:
            self.fill_background()
        for t in range(T):
            self.render(t, fill=False)
            if t + 1 < T:
                self.step()
        return self.buffers


@functools.lru_cache(maxsize=None)
def _profile_lut(device: str) -> S.ProfileLut:
    """The exact 8-bit table of the ball profile on `device`: the same for every radius and preset, so made once."""
    table = profile_tables()
    lut = S.ProfileLut()
    lut.scale, lut.q_visible, lut.q_zero = table["scale"], table["q_visible"], table["q_zero"]
    lut.cells = wp.array(table["cells"], dtype=wp.vec2d, device=device)  # [cells] (threshold, level)
    return lut


def _images(pixels_u8: torch.Tensor, pixels_float: torch.Tensor, ball_mask: torch.Tensor,
            writes: tuple[int, int, int]) -> S.Images:
    """Render targets over [images, H, W, 3] uint8, [images, 3, H, W] float32, [images, H, W] uint8 tensors."""
    img = S.Images()
    img.write_u8, img.write_float, img.write_mask = writes
    img.pixels_u8 = wp.from_torch(pixels_u8, dtype=wp.vec3ub)
    img.pixels_float = wp.from_torch(pixels_float)
    img.ball_mask = wp.from_torch(ball_mask)
    return img


__all__ = ["BilliardSim", "FrameBuffers", "init_warp", "OUTPUTS"]
