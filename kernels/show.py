"""Pictures of a generated dataset: a contact sheet (PNG) or an animation (GIF) of one video, boxes drawn on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tensordict import TensorDict

from .errors import SimbError

BOX_COLORS = [(255, 80, 80), (80, 255, 80), (90, 140, 255), (255, 255, 0), (0, 255, 255), (255, 0, 255)]


def _video(root: str | Path, video: int) -> tuple[np.ndarray, np.ndarray]:
    td = TensorDict.load_memmap(root)
    V = td.batch_size[0]
    if not 0 <= video < V:
        raise SimbError(f"--video {video}: the dataset holds videos 0..{V - 1}")
    return td["pixels"][video].numpy(), td["boxes"][video].numpy()  # [T, H, W, 3] uint8, [T, N, 4]


def show_video(root: str | Path, video: int, out: str | Path, frames: int = 16, scale: int | None = None) -> Path:
    """Write `out` (.png: contact sheet of `frames` evenly spaced frames; .gif: every frame animated)."""
    from PIL import Image, ImageDraw

    out = Path(out)
    if out.suffix.lower() not in (".png", ".gif"):
        raise SimbError(f"--out {str(out)!r}: must end in .png (contact sheet) or .gif (animation)")
    pixels, boxes = _video(root, video)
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

    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        imgs = [frame_image(t) for t in range(T)]
        imgs[0].save(out, save_all=True, append_images=imgs[1:], duration=60, loop=0)
        return out
    picks = np.unique(np.linspace(0, T - 1, min(frames, T)).round().astype(int))
    cols = min(len(picks), 8 if W <= 96 else 4)
    rows = -(-len(picks) // cols)
    gap = 4
    sheet = Image.new("RGB", (cols * (W * scale + gap) + gap, rows * (H * scale + gap) + gap), (40, 40, 40))
    for n, t in enumerate(picks):
        r, c = divmod(n, cols)
        sheet.paste(frame_image(int(t)), (gap + c * (W * scale + gap), gap + r * (H * scale + gap)))
    sheet.save(out)
    return out
