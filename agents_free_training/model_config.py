"""Configuration of the RPCIN model: reference sizes plus the study's hourglass knobs."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import StudyError

NORMS = ("batch", "group")
NORM_NUMERICS = ("native", "exact")
RANDOM_SHARES = ("frame", "sample", "batch")
RANDOM_DISTS = ("normal", "uniform")
PADDING_SCOPES = ("hourglass", "backbone")
HOURGLASS_INPUTS = ("visual", "zeros", "ones", "fixed_random", "random")
PADDING_MODES = ("zeros", "reflect", "replicate", "circular")
GROUP_NORM_GROUPS = 8
MAX_ROI_SIZE = 5


@dataclass
class ModelConfig:
    """Everything that decides the RPCIN network's shape and the study knobs.

    Defaults reproduce the published SimB configuration (rpcin-reference.md);
    the knobs act inside the hourglass module unless `padding_scope` widens them (study-protocol.md).
    """

    image_height: int = 64
    """Frame height in pixels (rows); a multiple of `size_multiple`."""

    image_width: int = 64
    """Frame width in pixels (columns); a multiple of `size_multiple`."""

    num_balls: int = 3
    """Informational only: the model works for any number of balls per sample."""

    t_ref: int = 4
    """Reference frames per sample = interaction blocks = length of the rollout's state window."""

    norm: str = "batch"
    """Normalisation in the backbone: "batch" (BatchNorm2d) or "group" (GroupNorm with 8 groups)."""

    norm_numerics: str = "native"
    """How norms compute: "native" (PyTorch's BatchNorm2d/GroupNorm kernels) or "exact" (shifted-data statistics and
    the mean subtracted before scaling, so a constant map normalises to exactly beta and passes exactly zero gradient
    through the ReLU after it). Same parameters and buffers either way; "exact" is slower."""

    norm_shift_init: float = 0.0
    """Initial shift (beta) of every BatchNorm and GroupNorm in the backbone; 0.0 is the published initialisation.
    Under exact numerics a constant map normalises to exactly this value, so a positive shift lets it and its gradient
    through the ReLU that follows: a controlled break of the constant-input fixed point, where native numerics leave
    that break to rounding. Any finite number."""

    hourglass_input: str = "visual"
    """What the hourglass module receives: visual (stem output), zeros, ones, fixed_random, random."""

    random_share: str = "frame"
    """Which frames share one `random` hourglass map: "frame" (a fresh map for every frame), "sample" (one map per
    sample, shared by its t_ref reference frames) or "batch" (one map per forward pass for the whole batch)."""

    random_dist: str = "normal"
    """Distribution of the `random` and `fixed_random` hourglass maps: "normal" (standard normal) or "uniform"
    ([0, 1))."""

    padding_mode: str = "zeros"
    """Padding mode of the 3x3 convs that `padding_scope` names: zeros, reflect, replicate, circular."""

    padding_scope: str = "hourglass"
    """Which convs get `padding_mode`: "hourglass" (the hourglass module's 3x3 convs only) or "backbone" (every
    padded conv of the backbone: the stem blocks', the hourglass module's and the head block's 3x3 convs, and the
    7x7 stem conv too, since it is the one place where zero padding would still mark the image border)."""

    padding_size: int = 1
    """p >= 1: hourglass input padded by p - 1 per side (same mode), output cropped back; 1 = plain network."""

    hourglass_bias: bool = True
    """Whether the convs inside the hourglass module have bias terms (nowhere else is affected)."""

    seed: int = 0
    """Run seed: draws the `fixed_random` map at construction and seeds the model's own `random`-input generator
    (seeds.random_input_seed(seed, "train")); it does not touch torch's global generator."""

    stem_channels: int = 16
    """Output channels of the stem's 7x7 conv = planes of the first stem block; the second stem block's planes are
    what the first leaves (2 * stem_channels), as in the published code."""

    hourglass_planes: int = 32
    """Bottleneck planes in the hourglass module; its maps have 2 * planes channels (expansion 2)."""

    hourglass_depth: int = 3
    """Number of pooling levels in the hourglass module (3 levels -> 10 bottleneck blocks)."""

    feature_channels: int = 64
    """Channels of the head's output: the map that boxes are RoI-pooled from."""

    state_channels: int = 64
    """Channels of an object state (and of every interaction-network conv)."""

    roi_size: int = 3
    """RoIAlign output side: an object state is state_channels x roi_size x roi_size (1..5)."""

    roi_sampling_ratio: int = 1
    """RoIAlign sampling points per bin side (torchvision semantics, aligned=False)."""

    def __post_init__(self) -> None:
        self.validate()

    @property
    def hourglass_channels(self) -> int:
        """Channels of the maps inside the hourglass module (bottleneck expansion 2)."""
        return 2 * self.hourglass_planes

    @property
    def feature_stride(self) -> int:
        """Downsampling of the feature map relative to the image (stride-2 stem conv, then 2x2 max-pool)."""
        return 4

    @property
    def spatial_scale(self) -> float:
        """RoIAlign scale from image pixels to feature-map cells."""
        return 1.0 / self.feature_stride

    @property
    def size_multiple(self) -> int:
        """Image sides must be multiples of this so every hourglass pooling halves the map exactly."""
        return self.feature_stride * 2**self.hourglass_depth

    @property
    def feature_height(self) -> int:
        """Rows of the stride-4 map (the hourglass input and the pooled feature map)."""
        return self.image_height // self.feature_stride

    @property
    def feature_width(self) -> int:
        """Columns of the stride-4 map (the hourglass input and the pooled feature map)."""
        return self.image_width // self.feature_stride

    def validate(self) -> None:
        """Raise StudyError with a one-line message `field=value: what is allowed` for the first bad value."""
        _check_choice("norm", self.norm, NORMS)
        _check_choice("norm_numerics", self.norm_numerics, NORM_NUMERICS)
        _check_choice("hourglass_input", self.hourglass_input, HOURGLASS_INPUTS)
        _check_choice("random_share", self.random_share, RANDOM_SHARES)
        _check_choice("random_dist", self.random_dist, RANDOM_DISTS)
        _check_choice("padding_mode", self.padding_mode, PADDING_MODES)
        _check_choice("padding_scope", self.padding_scope, PADDING_SCOPES)
        for name in ("t_ref", "num_balls", "hourglass_depth", "stem_channels", "hourglass_planes",
                     "feature_channels", "state_channels", "roi_size", "roi_sampling_ratio", "padding_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise StudyError(f"{name}={value!r}: must be an integer >= 1")
        if self.roi_size > MAX_ROI_SIZE:
            raise StudyError(
                f"roi_size={self.roi_size}: must be <= {MAX_ROI_SIZE}, since the rollout's fast 3x3 convolution "
                f"loses float32 accuracy on larger states"
            )
        if not isinstance(self.hourglass_bias, bool):
            raise StudyError(f"hourglass_bias={self.hourglass_bias!r}: must be True or False")
        shift = self.norm_shift_init
        if not isinstance(shift, (int, float)) or isinstance(shift, bool) or not math.isfinite(shift):
            raise StudyError(f"norm_shift_init={shift!r}: must be a finite number (0.0 is the published initialisation)")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise StudyError(f"seed={self.seed!r}: must be an integer")
        multiple = self.size_multiple
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < multiple or value % multiple:
                raise StudyError(
                    f"{name}={value!r}: must be a positive multiple of {multiple} "
                    f"(stride {self.feature_stride} x 2**hourglass_depth={2**self.hourglass_depth}), "
                    f"e.g. 64 or 96 or 192, so each hourglass pooling halves the map exactly"
                )
        # Reflect padding needs pad < side; the innermost map has side >= 1, so reflect on the
        # 3x3 convs needs an innermost side >= 2.
        innermost = min(self.feature_height, self.feature_width) >> self.hourglass_depth
        if self.padding_mode == "reflect" and innermost < 2:
            raise StudyError(
                f"padding_mode='reflect': needs the innermost hourglass map to be >= 2 cells, "
                f"got {innermost} for image {self.image_height}x{self.image_width}"
            )
        if self.padding_size - 1 >= min(self.feature_height, self.feature_width) and self.padding_mode != "zeros":
            raise StudyError(
                f"padding_size={self.padding_size}: too large for padding_mode={self.padding_mode!r} "
                f"on a {self.feature_height}x{self.feature_width} map (needs padding_size - 1 < map side)"
            )
        if self.norm == "group":
            for name in ("stem_channels", "hourglass_planes", "feature_channels"):
                value = getattr(self, name)
                if value % GROUP_NORM_GROUPS:
                    raise StudyError(
                        f"{name}={value}: must be a multiple of {GROUP_NORM_GROUPS} for norm='group' "
                        f"(GroupNorm with {GROUP_NORM_GROUPS} groups)"
                    )


def _check_choice(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise StudyError(f"{name}={value!r}: must be one of {', '.join(allowed)}")
