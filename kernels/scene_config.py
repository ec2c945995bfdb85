"""Typed scene configuration and the SimB, SimB-Border and SimB-Split presets (see shared/docs/simb-physics.md)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .simb_errors import SimbError

# Ball colours in ball order: the published scenes use red, green, blue; more balls cycle through the rest.
DEFAULT_COLORS: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, 1.0),
    (1.0, 1.0, 0.0),
    (0.0, 1.0, 1.0),
    (1.0, 0.0, 1.0),
    (1.0, 0.5, 0.0),
    (0.5, 0.0, 1.0),
)

ENV_FREE, ENV_BORDER, ENV_BAR = 0, 1, 2
"""Classes of the static environment mask."""

GREY_U8 = 128
"""round(255 * 0.5): the stored value of border and bar pixels."""


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a family of billiard scenes. Every field is passed to the kernels as a typed argument."""

    height: int = 64
    """Canvas height H in pixels (rows)."""
    width: int = 64
    """Canvas width W in pixels (columns)."""
    num_balls: int = 3
    """Balls per scene N."""
    radius: float = 2.0
    """Ball radius r in pixels (all balls)."""
    masses: tuple[float, ...] | None = None
    """Per-ball masses; None means mass 1 for every ball (the published scenes)."""
    speeds: tuple[float, ...] = (2.0, 3.0, 4.0, 5.0, 6.0)
    """The struck ball's speed is drawn uniformly from these values (px/frame)."""
    num_angles: int = 12
    """The struck ball's direction is k * 360/num_angles degrees, k uniform in 0..num_angles-1."""
    speed_eps: float = 1e-5
    """The published generators normalise the direction by (|d| + speed_eps): speeds come out as s / (1 + 1e-5)."""
    substeps: int = 5
    """Substeps per frame."""
    dt: float = 0.2
    """Substep length in frames."""
    border_range: tuple[int, int] = (0, 0)
    """Each of the 4 border widths (top, left, bottom, right) is an integer uniform in this inclusive range."""
    bar_center_range: tuple[int, int] | None = None
    """Inclusive range of the split bar's centre column c; None means no bar."""
    bar_width: int = 5
    """Drawn width of the bar in columns (c - w//2 .. c + w//2); its physical edge lines are at x = c -+ w//2."""
    colors: tuple[tuple[float, float, float], ...] = DEFAULT_COLORS
    """RGB colours in ball order (cycled when there are more balls than colours)."""
    init_max_tries: int = 100_000
    """Rejection-sampling budget for initial states before a scene is reported as impossible to place."""

    def __post_init__(self) -> None:
        self.validate()

    # ----------------------------------------------------------------------------------------------
    @property
    def has_bar(self) -> bool:
        return self.bar_center_range is not None

    @property
    def bar_half(self) -> int:
        """Offset of the bar's edge lines (and drawn edge columns) from its centre."""
        return self.bar_width // 2

    def mass_array(self) -> list[float]:
        return list(self.masses) if self.masses is not None else [1.0] * self.num_balls

    def color_array(self) -> list[tuple[float, float, float]]:
        return [self.colors[i % len(self.colors)] for i in range(self.num_balls)]

    def smallest_interior(self) -> tuple[int, int]:
        """Interior (H, W) when every border takes its largest width."""
        b = self.border_range[1]
        return self.height - 2 * b, self.width - 2 * b

    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise SimbError(msg)

        need(isinstance(self.height, int) and self.height >= 4, f"height={self.height!r}: must be an integer >= 4")
        need(isinstance(self.width, int) and self.width >= 4, f"width={self.width!r}: must be an integer >= 4")
        need(isinstance(self.num_balls, int) and 1 <= self.num_balls <= 64, f"num_balls={self.num_balls!r}: must be an integer in 1..64")
        need(self.radius > 0 and math.isfinite(self.radius), f"radius={self.radius!r}: must be a positive finite number")
        need(self.substeps >= 1, f"substeps={self.substeps!r}: must be >= 1")
        need(self.dt > 0, f"dt={self.dt!r}: must be > 0")
        need(len(self.speeds) >= 1 and all(s >= 0 for s in self.speeds), f"speeds={self.speeds!r}: must be a non-empty list of speeds >= 0")
        need(self.num_angles >= 1, f"num_angles={self.num_angles!r}: must be >= 1")
        need(len(self.colors) >= 1, "colors: need at least one colour")
        if self.masses is not None:
            need(
                len(self.masses) == self.num_balls and all(m > 0 for m in self.masses),
                f"masses={self.masses!r}: need {self.num_balls} positive masses (one per ball)",
            )
        lo, hi = self.border_range
        need(0 <= lo <= hi, f"border_range={self.border_range!r}: need 0 <= min <= max")
        ih, iw = self.smallest_interior()
        # A centre must satisfy r <= x <= L - 1 - r, so the interior needs L - 1 >= 2r.
        need(
            min(ih, iw) - 1 >= 2 * self.radius,
            f"radius={self.radius!r}: too large for the table (smallest interior {ih}x{iw} px needs radius <= {(min(ih, iw) - 1) / 2:g})",
        )
        if self.bar_center_range is not None:
            c0, c1 = self.bar_center_range
            h = self.bar_half
            need(self.bar_width >= 1, f"bar_width={self.bar_width!r}: must be >= 1")
            need(c0 <= c1, f"bar_center_range={self.bar_center_range!r}: need min <= max")
            # The bar must lie inside the interior for every border draw.
            need(
                c0 - h >= hi and c1 + h <= self.width - 1 - hi,
                f"bar_center_range={self.bar_center_range!r}: bar outside the table "
                f"(with borders up to {hi} px and width {self.bar_width}, centres must lie in [{hi + h}, {self.width - 1 - hi - h}])",
            )
        # Packing bound: discs of radius r around each centre, kept 2r apart, cannot cover more than the hexagonal density.
        free_area = ih * iw
        need(
            self.num_balls * (2 * self.radius) ** 2 * math.sqrt(3) / 2 <= free_area,
            f"num_balls={self.num_balls} of radius {self.radius:g}: cannot fit in a {ih}x{iw} interior",
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "SceneConfig":
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, SceneConfig] = {
    "simb": SceneConfig(),
    "simb-border": SceneConfig(height=96, width=192, border_range=(0, 15)),
    "simb-split": SceneConfig(height=96, width=192, border_range=(0, 15), bar_center_range=(64, 128)),
    # The generator behind the published SimB-Split drew the bar centre from [63, 127].
    "simb-split-published": SceneConfig(height=96, width=192, border_range=(0, 15), bar_center_range=(63, 127)),
}


def preset(name: str, **overrides) -> SceneConfig:
    """The named preset with some fields replaced (None values are ignored)."""
    if name not in PRESETS:
        raise SimbError(f"preset={name!r}: unknown; choose one of {', '.join(PRESETS)}")
    changes = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(changes) - {f.name for f in dataclasses.fields(SceneConfig)}
    if unknown:
        raise SimbError(f"unknown scene field(s) {sorted(unknown)}")
    return dataclasses.replace(PRESETS[name], **changes)


SPLIT_STREAMS: dict[str, int] = {"train": 0, "test": 1, "val": 2}
"""Each split draws from its own random stream, so splits never share scenes."""


def split_stream(split: str) -> int:
    if split not in SPLIT_STREAMS:
        raise SimbError(f"split={split!r}: unknown; choose one of {', '.join(SPLIT_STREAMS)}")
    return SPLIT_STREAMS[split]


__all__ = [
    "SceneConfig",
    "PRESETS",
    "preset",
    "split_stream",
    "SPLIT_STREAMS",
    "ENV_FREE",
    "ENV_BORDER",
    "ENV_BAR",
    "GREY_U8",
]
