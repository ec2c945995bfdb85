"""Pictures of a generated dataset: a contact sheet (PNG) or an animation (GIF) of one video, boxes drawn on."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from kernels.simb_errors import SimbError

from .read import read_video

BOX_COLORS = [(255, 80, 80), (80, 255, 80), (90, 140, 255), (255, 255, 0), (0, 255, 255), (255, 0, 255)]


def _need_count(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SimbError(f"{name}={value!r}: must be an integer >= 1")


def show_video(root: str | Path, video: int, out: str | Path, frames: int = 16, scale: int | None = None) -> Path:
    """Write `out` (.png: contact sheet of `frames` evenly spaced frames; .gif: every frame animated). Refuses
    (SimbError) a video that is not fully there: never generated, or in a truncated file."""
    from PIL import Image, ImageDraw

    out = Path(out)
    if out.suffix.lower() not in (".png", ".gif"):
        raise SimbError(f"out={str(out)!r}: must end in .png (contact sheet) or .gif (animation)")
    _need_count("frames", frames)
    if scale is not None:
        _need_count("scale", scale)
    v = read_video(root, video, ("pixels", "boxes"))
    pixels, boxes = v["pixels"], v["boxes"]  # [T, H, W, 3] uint8, [T, N, 4]
    T, H, W, _ = pixels.shape
    if scale is None:
        scale = 4 if W <= 96 else 2

    def frame_image(t: int) -> Image.Image:
        img = Image.fromarray(pixels[t]).resize((W * scale, H * scale), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        for i, (x1, y1, x2, y2) in enumerate(boxes[t]):
            draw.rectangle([x1 * scale, y1 * scale, x2 * scale, y2 * scale], outline=BOX_COLORS[i % len(BOX_COLORS)])
        draw.text((3, 2), f"t={t}", fill=(255, 255, 255))
        return img

    if out.suffix.lower() == ".gif":
        imgs = [frame_image(t) for t in range(T)]
        return _save(out, lambda f: imgs[0].save(f, format="GIF", save_all=True, append_images=imgs[1:], duration=60,
                                                 loop=0))
    picks = np.unique(np.linspace(0, T - 1, min(frames, T)).round().astype(int))
    cols = min(len(picks), 8 if W <= 96 else 4)
    rows = -(-len(picks) // cols)
    gap = 4
    sheet = Image.new("RGB", (cols * (W * scale + gap) + gap, rows * (H * scale + gap) + gap), (40, 40, 40))
    for n, t in enumerate(picks):
        r, c = divmod(n, cols)
        sheet.paste(frame_image(int(t)), (gap + c * (W * scale + gap), gap + r * (H * scale + gap)))
    return _save(out, lambda f: sheet.save(f, format="PNG"))


def _save(out: Path, write) -> Path:
    """write(path) to a temporary name beside out, then rename: a failed write leaves no partial picture."""
    tmp = out.with_name(out.name + ".tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, out)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise SimbError(f"out={str(out)!r}: cannot write it ({e.strerror or e})") from None
    return out
