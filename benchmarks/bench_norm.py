"""Cost of exact normalisation numerics: forward + backward of the RPCIN backbone, native against exact norms.

Times the backbone alone (stem, hourglass module, head) on `visual` input, training mode, batch 32 samples x 4
reference frames of 64 x 64, for BatchNorm and GroupNorm. Native and exact steps alternate so a shared machine's
load falls on both alike; each figure is the median of the timed steps. Prints one line per norm and numerics,
and last `exact_to_native_time=X` (BatchNorm, the SimB default).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from agents_free_training.model import HourglassBackbone  # noqa: E402
from agents_free_training.model_config import ModelConfig  # noqa: E402


def step_time(backbone: HourglassBackbone, frames: torch.Tensor) -> float:
    """Seconds for one forward + backward of the backbone (gradients cleared first)."""
    backbone.zero_grad(set_to_none=True)
    start = time.perf_counter()
    backbone(frames).square().mean().backward()
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8, help="timed steps per numerics and norm")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32, help="samples; each has 4 reference frames")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    frames = torch.rand(a.batch * 4, 3, 64, 64, generator=torch.Generator().manual_seed(0))  # [B*4, 3, H, W]
    medians: dict[tuple[str, str], float] = {}
    for norm in ("batch", "group"):
        backbones = {}
        for numerics in ("native", "exact"):
            torch.manual_seed(0)
            backbones[numerics] = HourglassBackbone(ModelConfig(norm=norm, norm_numerics=numerics)).train()
        times: dict[str, list[float]] = {numerics: [] for numerics in backbones}
        for step in range(a.warmup + a.steps):
            for numerics, backbone in backbones.items():
                seconds = step_time(backbone, frames)
                if step >= a.warmup:
                    times[numerics].append(seconds)
        for numerics, values in times.items():
            medians[norm, numerics] = statistics.median(values)
            print(f"{norm} norm, {numerics:>6}: {1000 * medians[norm, numerics]:7.1f} ms forward+backward "
                  f"(batch {a.batch} x 4 frames, 64 x 64, median of {a.steps}, {a.threads} threads)")
        print(f"{norm} norm: exact / native = {medians[norm, 'exact'] / medians[norm, 'native']:.2f}")
    print(f"exact_to_native_time={medians['batch', 'exact'] / medians['batch', 'native']:.2f}")


if __name__ == "__main__":
    main()
