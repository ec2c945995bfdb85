"""Configuration of the RPCIN model: reference sizes plus the study's hourglass knobs."""

from __future__ import annotations

from dataclasses import dataclass

NORMS = ("batch", "group")
HOURGLASS_INPUTS = ("visual", "zeros", "ones", "fixed_random", "random")
PADDING_MODES = ("zeros", "reflect", "replicate", "circular")
GROUP_NORM_GROUPS = 8
MAX_ROI_SIZE = 5


@dataclass
class ModelConfig:
    """Everything that decides the RPCIN network's shape and the study knobs.

    Defaults reproduce the published SimB configuration (rpcin-reference.md);
    the knobs act inside the hourglass module only (study-protocol.md).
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

    hourglass_input: str = "visual"
    """What the hourglass module receives: visual (stem output), zeros, ones, fixed_random, random."""

    padding_mode: str = "zeros"
    """Padding mode of every 3x3 conv in the hourglass module: zeros, reflect, replicate, circular."""

    padding_size: int = 1
    """p >= 1: hourglass input padded by p - 1 per side (same mode), output cropped back; 1 = plain network."""

    hourglass_bias: bool = True
    """Whether the convs inside the hourglass module have bias terms (nowhere else is affected)."""

    seed: int = 0
    """Seed of the generator that draws the `fixed_random` hourglass input at construction."""

    stem_channels: int = 16
    """Output channels of the stem's 7x7 conv; the first two stem blocks use it as their planes."""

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
        """Raise ValueError with a one-line message naming the first bad value and what is allowed."""
        _check_choice("norm", self.norm, NORMS)
        _check_choice("hourglass_input", self.hourglass_input, HOURGLASS_INPUTS)
        _check_choice("padding_mode", self.padding_mode, PADDING_MODES)
        for name in ("t_ref", "num_balls", "hourglass_depth", "stem_channels", "hourglass_planes",
                     "feature_channels", "state_channels", "roi_size", "roi_sampling_ratio", "padding_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r} must be an integer >= 1")
        if self.roi_size > MAX_ROI_SIZE:
            raise ValueError(
                f"roi_size={self.roi_size} must be <= {MAX_ROI_SIZE}: the rollout's fast 3x3 convolution "
                f"loses float32 accuracy on larger states"
            )
        if not isinstance(self.hourglass_bias, bool):
            raise ValueError(f"hourglass_bias={self.hourglass_bias!r} must be True or False")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed={self.seed!r} must be an integer")
        multiple = self.size_multiple
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < multiple or value % multiple:
                raise ValueError(
                    f"{name}={value!r} must be a positive multiple of {multiple} "
                    f"(stride {self.feature_stride} x 2**hourglass_depth={2**self.hourglass_depth}), "
                    f"e.g. 64 or 96 or 192, so each hourglass pooling halves the map exactly"
                )
        # Reflect padding needs pad < side; the innermost map has side >= 1, so reflect on the
        # 3x3 convs needs an innermost side >= 2.
        innermost = min(self.feature_height, self.feature_width) >> self.hourglass_depth
        if self.padding_mode == "reflect" and innermost < 2:
            raise ValueError(
                f"padding_mode='reflect' needs the innermost hourglass map to be >= 2 cells, "
                f"got {innermost} for image {self.image_height}x{self.image_width}"
            )
        if self.padding_size - 1 >= min(self.feature_height, self.feature_width) and self.padding_mode != "zeros":
            raise ValueError(
                f"padding_size={self.padding_size} is too large for padding_mode={self.padding_mode!r} "
                f"on a {self.feature_height}x{self.feature_width} map (needs padding_size - 1 < map side)"
            )
        if self.norm == "group":
            for name in ("stem_channels", "hourglass_planes", "feature_channels"):
                value = getattr(self, name)
                if value % GROUP_NORM_GROUPS:
                    raise ValueError(
                        f"{name}={value} must be a multiple of {GROUP_NORM_GROUPS} for norm='group' "
                        f"(GroupNorm with {GROUP_NORM_GROUPS} groups)"
                    )


def _check_choice(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not one of {', '.join(allowed)}")
