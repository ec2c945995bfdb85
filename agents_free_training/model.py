"""The RPCIN model (Qi et al., ICLR 2021) as configured for SimB, with the study's hourglass knobs."""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import roi_align

from .errors import StudyError
from .model_config import ModelConfig
from .norms import NormFactory, make_norm_factory
from .seeds import random_input_seed

# F.pad spells PyTorch's conv padding_mode "zeros" as "constant".
_F_PAD_MODE = {"zeros": "constant", "reflect": "reflect", "replicate": "replicate", "circular": "circular"}


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars in `model`."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class PreActBottleneck(nn.Module):
    """Pre-activation bottleneck, expansion 2: (norm, ReLU, conv) x 3 plus a (projected) shortcut."""

    expansion = 2

    def __init__(
        self,
        in_channels: int,
        planes: int,
        norm: NormFactory,
        bias: bool = True,
        padding_mode: str = "zeros",
    ) -> None:
        super().__init__()
        out_channels = planes * self.expansion
        self.norm1 = norm(in_channels)
        self.conv1 = nn.Conv2d(in_channels, planes, kernel_size=1, bias=bias)
        self.norm2 = norm(planes)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1, bias=bias, padding_mode=padding_mode)
        self.norm3 = norm(planes)
        self.conv3 = nn.Conv2d(planes, out_channels, kernel_size=1, bias=bias)
        # A 1x1 projection only where the channel count changes, as in the published code.
        self.shortcut: nn.Module | None = (
            nn.Conv2d(in_channels, out_channels, kernel_size=1, bias=bias) if in_channels != out_channels else None
        )

    def forward(self, x: Tensor) -> Tensor:  # [B, in, h, w] -> [B, 2*planes, h, w]
        # In-place ReLU is safe: BatchNorm/GroupNorm backward needs their input, not their output.
        out = self.conv1(F.relu(self.norm1(x), inplace=True))  # [B, planes, h, w]
        out = self.conv2(F.relu(self.norm2(out), inplace=True))  # [B, planes, h, w]
        out = self.conv3(F.relu(self.norm3(out), inplace=True))  # [B, 2*planes, h, w]
        residual = x if self.shortcut is None else self.shortcut(x)  # [B, 2*planes, h, w]
        # Added into conv3's fresh output (its backward needs its input, not its output): the same floats as
        # out + residual without another map of this size to allocate and write.
        return out.add_(residual)


class HourglassModule(nn.Module):
    """Recursive hourglass (depth levels, 3 blocks per level + 1 innermost) with the study's padding knobs.

    Level l (0 = outermost): out = upper(x) + up(lower_out(inner(lower_in(maxpool(x))))), where
    inner is level l + 1 or, at the deepest level, one more block; `up` is nearest-neighbour
    upsampling to the upper branch's size (which equals x2 for the plain network and also
    handles the odd sizes that padding_size > 1 produces).
    """

    def __init__(
        self,
        planes: int,
        depth: int,
        norm: NormFactory,
        bias: bool = True,
        padding_mode: str = "zeros",
        padding_size: int = 1,
    ) -> None:
        super().__init__()
        channels = planes * PreActBottleneck.expansion

        def block() -> PreActBottleneck:
            return PreActBottleneck(channels, planes, norm, bias=bias, padding_mode=padding_mode)

        self.depth = depth
        self.padding_mode = padding_mode
        self.extra_padding = padding_size - 1
        self.upper = nn.ModuleList(block() for _ in range(depth))
        self.lower_in = nn.ModuleList(block() for _ in range(depth))
        self.lower_out = nn.ModuleList(block() for _ in range(depth))
        self.innermost = block()

    def forward(self, x: Tensor) -> Tensor:  # [B, C, h, w] -> [B, C, h, w]
        pad = self.extra_padding
        if pad:
            x = F.pad(x, (pad, pad, pad, pad), mode=_F_PAD_MODE[self.padding_mode])  # [B, C, h+2pad, w+2pad]
        out = self._level(0, x)
        if pad:
            # Cropping back keeps the pooled map's size and its pixel <-> cell correspondence.
            out = out[..., pad:-pad, pad:-pad]  # [B, C, h, w]
        return out

    def _level(self, level: int, x: Tensor) -> Tensor:  # [B, C, h_l, w_l] -> same
        upper = self.upper[level](x)  # [B, C, h_l, w_l]
        lower = self.lower_in[level](F.max_pool2d(x, kernel_size=2, stride=2))  # [B, C, h_l//2, w_l//2]
        if level + 1 < self.depth:
            lower = self._level(level + 1, lower)
        else:
            lower = self.innermost(lower)
        lower = self.lower_out[level](lower)  # [B, C, h_l//2, w_l//2]
        lower = F.interpolate(lower, size=upper.shape[-2:], mode="nearest")  # [B, C, h_l, w_l]
        return upper.add_(lower)  # in place on the block's fresh sum, as in PreActBottleneck


def draw_maps(shape: tuple[int, ...], dist: str, generator: torch.Generator, device: torch.device | None = None,
              dtype: torch.dtype | None = None) -> Tensor:
    """Values of a synthetic hourglass map: standard normal ("normal") or uniform on [0, 1) ("uniform")."""
    sampler = torch.randn if dist == "normal" else torch.rand
    return sampler(shape, generator=generator, device=device, dtype=dtype)


class RandomMaps(nn.Module):
    """Draws the `random` hourglass input from a generator of its own, so no caller needs torch's global one.

    The generator's state is the module's extra state: checkpoints carry it and a resumed run continues the same
    stream. A generator that has not drawn yet follows the frames to their device (seeded there); one that has
    drawn refuses to switch devices, since a CPU stream cannot continue on CUDA.
    """

    def __init__(self, seed: int, dist: str, share: str) -> None:
        super().__init__()
        self.dist = dist
        self.share = share
        self.reseed(seed)

    def reseed(self, seed: int, device: torch.device | str = "cpu") -> None:
        """Restart the stream at `seed`."""
        self.seed = seed
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.fresh = True

    def _generator_on(self, device: torch.device) -> torch.Generator:
        if self.generator.device != device:
            if not self.fresh:
                raise StudyError(
                    f"device={device}: the random-input stream has drawn on {self.generator.device} and cannot "
                    f"continue elsewhere; call reseed_random_input(seed) after moving the model"
                )
            self.generator = torch.Generator(device=device).manual_seed(self.seed)
        return self.generator

    def forward(self, count: int, map_shape: tuple[int, int, int], frames_per_sample: int,
                device: torch.device, dtype: torch.dtype) -> Tensor:  # -> [count, C, h, w] channels_last
        if self.share == "frame":
            draws = count
        elif self.share == "batch":
            draws = 1
        else:
            if count % frames_per_sample:
                raise StudyError(
                    f"frames_per_sample={frames_per_sample}: must divide the {count} frames of a forward pass "
                    f"for random_share='sample'"
                )
            draws = count // frames_per_sample
        maps = draw_maps((draws, *map_shape), self.dist, self._generator_on(device), device, dtype)  # [D, C, h, w]
        self.fresh = False
        out = torch.empty((count, *map_shape), device=device, dtype=dtype, memory_format=torch.channels_last)
        # Consecutive frames share a draw: frame k uses map k // (count // draws).
        out.view(draws, count // draws, *map_shape).copy_(maps.unsqueeze(1))  # [D, count/D, C, h, w]
        return out

    def get_extra_state(self) -> dict:
        return {"seed": self.seed, "device": str(self.generator.device), "state": self.generator.get_state(),
                "fresh": self.fresh}

    def set_extra_state(self, state: dict) -> None:
        self.seed = state["seed"]
        self.generator = torch.Generator(device=state["device"])
        self.generator.set_state(state["state"])
        self.fresh = state["fresh"]


class HourglassBackbone(nn.Module):
    """Stride-4 image encoder: stem -> hourglass module -> head; the hourglass input is selectable."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        norm = make_norm_factory(config.norm, config.norm_numerics)
        stem = config.stem_channels
        expansion = PreActBottleneck.expansion
        self.hourglass_input_kind = config.hourglass_input
        self.hourglass_channels = config.hourglass_channels
        self.map_size = (config.feature_height, config.feature_width)
        # Padding of the padded convs outside the hourglass module (stem and head).
        outer_mode = config.padding_mode if config.padding_scope == "backbone" else "zeros"

        self.stem_conv = nn.Conv2d(3, stem, kernel_size=7, stride=2, padding=3, padding_mode=outer_mode)
        self.stem_norm = norm(stem)
        self.stem_block1 = PreActBottleneck(stem, stem, norm, padding_mode=outer_mode)
        # The published code builds each stem block from the channel count the previous one left.
        self.stem_block2 = PreActBottleneck(stem * expansion, stem * expansion, norm, padding_mode=outer_mode)
        self.stem_block3 = PreActBottleneck(
            stem * expansion**2, config.hourglass_planes, norm, padding_mode=outer_mode
        )

        self.hourglass = HourglassModule(
            config.hourglass_planes,
            config.hourglass_depth,
            norm,
            bias=config.hourglass_bias,
            padding_mode=config.padding_mode,
            padding_size=config.padding_size,
        )

        channels = config.hourglass_channels
        self.head_block = PreActBottleneck(channels, config.hourglass_planes, norm, padding_mode=outer_mode)
        self.head_conv = nn.Conv2d(channels, channels, kernel_size=1)
        self.head_norm = norm(channels)
        self.head_out = nn.Conv2d(channels, config.feature_channels, kernel_size=1)

        if config.hourglass_input == "fixed_random":
            generator = torch.Generator().manual_seed(config.seed)
            fixed = draw_maps((channels, *self.map_size), config.random_dist, generator)  # [C, H/4, W/4]
            # Persistent, so a checkpoint carries the exact input the model was trained with.
            self.register_buffer("fixed_input", fixed, persistent=True)
        self.random_maps: RandomMaps | None = None
        if config.hourglass_input == "random":
            self.random_maps = RandomMaps(
                random_input_seed(config.seed, "train"), config.random_dist, config.random_share
            )
        if config.norm_shift_init:
            for layer in self.modules():
                if isinstance(layer, (nn.BatchNorm2d, nn.GroupNorm)) and layer.bias is not None:
                    nn.init.constant_(layer.bias, config.norm_shift_init)
        # oneDNN convolutions, norms and pools run markedly faster on NHWC maps on CPU (measured
        # ~1.3x on this backbone's training step), so weights and activations are kept channels_last.
        self.to(memory_format=torch.channels_last)

    def reseed_random_input(self, seed: int) -> None:
        """Restart the `random` input's stream at `seed`, on the backbone's device; a no-op for other inputs."""
        if self.random_maps is not None:
            self.random_maps.reseed(seed, self.stem_conv.weight.device)

    def stem(self, frames: Tensor) -> Tensor:  # [B*, 3, H, W] -> [B*, C, H/4, W/4]
        frames = frames.contiguous(memory_format=torch.channels_last)
        x = F.relu(self.stem_norm(self.stem_conv(frames)), inplace=True)  # [B*, 16, H/2, W/2]
        x = self.stem_block1(x)  # [B*, 32, H/2, W/2]
        x = F.max_pool2d(x, kernel_size=2, stride=2)  # [B*, 32, H/4, W/4]
        x = self.stem_block2(x)  # [B*, 64, H/4, W/4]
        return self.stem_block3(x)  # [B*, 64, H/4, W/4]

    def hourglass_input(self, frames: Tensor, frames_per_sample: int | None = None) -> Tensor:
        """The map the hourglass module receives, [B*, 3, H, W] -> [B*, C, H/4, W/4]; synthetic kinds never run
        the stem. frames_per_sample: consecutive frames that form one sample, for random_share="sample"
        (None: every frame is its own sample)."""
        kind = self.hourglass_input_kind
        if kind == "visual":
            return self.stem(frames)
        shape = (frames.shape[0], self.hourglass_channels, *self.map_size)
        if kind in ("zeros", "ones"):
            constant = torch.empty(shape, device=frames.device, dtype=frames.dtype, memory_format=torch.channels_last)
            return constant.fill_(0.0 if kind == "zeros" else 1.0)
        if kind == "fixed_random":
            return self.fixed_input.to(frames.dtype).expand(shape).contiguous(memory_format=torch.channels_last)
        assert self.random_maps is not None  # kind == "random"; ModelConfig allows nothing else
        return self.random_maps(shape[0], shape[1:], frames_per_sample or 1, frames.device, frames.dtype)

    def head(self, hourglass_out: Tensor) -> Tensor:  # [B*, C, H/4, W/4] -> [B*, F, H/4, W/4]
        x = self.head_block(hourglass_out)  # [B*, C, H/4, W/4]
        x = F.relu(self.head_norm(self.head_conv(x)), inplace=True)  # [B*, C, H/4, W/4]
        return self.head_out(x)  # [B*, F, H/4, W/4]

    def feature_maps(self, frames: Tensor, frames_per_sample: int | None = None) -> dict[str, Tensor]:
        """All three stages, for pictures and probes: hourglass_input, hourglass_output, features."""
        hg_in = self.hourglass_input(frames, frames_per_sample)  # [B*, C, H/4, W/4]
        hg_out = self.hourglass(hg_in)  # [B*, C, H/4, W/4]
        return {"hourglass_input": hg_in, "hourglass_output": hg_out, "features": self.head(hg_out)}

    def forward(self, frames: Tensor, frames_per_sample: int | None = None) -> Tensor:
        # [B*, 3, H, W] -> [B*, F, H/4, W/4]
        return self.head(self.hourglass(self.hourglass_input(frames, frames_per_sample)))


def ordered_pairs(num_objects: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Index tensors (i, j) of all ordered pairs with j != i, i-major, so a [N, N-1] reshape groups by i."""
    grid_i, grid_j = torch.meshgrid(
        torch.arange(num_objects, device=device), torch.arange(num_objects, device=device), indexing="ij"
    )
    off_diagonal = grid_i != grid_j
    return grid_i[off_diagonal], grid_j[off_diagonal]  # [N(N-1)], [N(N-1)]


class InteractionBlock(nn.Module):
    """One interaction network over the object states of one window slot (f_R, f_O, f_A, f_Z).

    `forward` is the direct convolutional form (all ordered pairs in one f_R conv); RPCIN's
    rollout uses the algebraically identical fused form in `FusedInteraction` for speed.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.relation = nn.Conv2d(2 * channels, channels, kernel_size=3, padding=1)  # f_R on (s_i, s_j)
        self.self_dynamics = nn.Conv2d(channels, channels, kernel_size=3, padding=1)  # f_O on s_i
        self.affector = nn.Conv2d(channels, channels, kernel_size=3, padding=1)  # f_A on f_O + sum_j f_R
        self.aggregator = nn.Conv2d(2 * channels, channels, kernel_size=3, padding=1)  # f_Z on (f_A, s_i)

    def forward(self, states: Tensor) -> Tensor:  # [B, N, C, S, S] -> [B, N, C, S, S]
        batch, num_objects, channels, size, _ = states.shape
        flat = states.flatten(0, 1)  # [B*N, C, S, S]
        pair_i, pair_j = ordered_pairs(num_objects, states.device)
        pairs = torch.cat([states[:, pair_i], states[:, pair_j]], dim=2)  # [B, N(N-1), 2C, S, S]
        relations = F.relu(self.relation(pairs.flatten(0, 1)))  # [B*N(N-1), C, S, S]
        relations = relations.view(batch, num_objects, num_objects - 1, channels, size, size).sum(2)
        own = F.relu(self.self_dynamics(flat)).view(batch, num_objects, channels, size, size)
        affected = F.relu(self.affector((own + relations).flatten(0, 1)))  # [B*N, C, S, S]
        out = F.relu(self.aggregator(torch.cat([affected, flat], dim=1)))  # [B*N, C, S, S]
        return out.view(batch, num_objects, channels, size, size)


def winograd_matrices(size: int) -> tuple[Tensor, Tensor, Tensor]:
    """Winograd/Toom-Cook F(size, 3) for a zero-padded ("same") 3-tap correlation of length `size`.

    Returns float64 (input_transform [A, size], kernel_transform [A, 3], output_transform [size, A]),
    A = size + 2, such that for x of length size and taps w, with x zero outside 0..size-1:
    y_j = sum_k w_k x_{j+k-1}  ==  (output_transform @ ((kernel_transform @ w) * (input_transform @ x)))_j.
    Built as the transpose of Toom-Cook polynomial multiplication at the points 0, 1, -1, 2, -2,
    1/2, -1/2, ... and infinity; the two padded input samples are zero, so their columns are dropped.
    """
    alpha = size + 2
    candidates = [0.0, 1.0, -1.0, 2.0, -2.0, 0.5, -0.5, 3.0, -3.0, 1 / 3, -1 / 3, 4.0, -4.0, 0.25, -0.25]
    if alpha - 1 > len(candidates):
        raise ValueError(f"winograd_matrices supports sizes up to {len(candidates) - 1}, got {size}")
    points = torch.tensor(candidates[: alpha - 1], dtype=torch.float64)  # finite points

    def evaluation(terms: int) -> Tensor:  # [A, terms]: evaluate a polynomial with `terms` coefficients
        finite = points[:, None] ** torch.arange(terms, dtype=torch.float64)  # [A-1, terms]
        at_infinity = torch.zeros(1, terms, dtype=torch.float64)
        at_infinity[0, -1] = 1.0  # leading coefficient
        return torch.cat([finite, at_infinity], dim=0)

    vandermonde = evaluation(alpha)  # [A, A]
    input_transform = torch.linalg.inv(vandermonde).t()[:, 1 : size + 1]  # [A, size]
    return input_transform, evaluation(3), evaluation(size).t()


def same_conv3_rank4() -> tuple[Tensor, Tensor, Tensor]:
    """A 4-multiplication algorithm for the zero-padded 3-tap correlation of length 3 (float64).

    y0 = w1 x0 + w2 x1, y1 = w0 x0 + w1 x1 + w2 x2, y2 = w0 x1 + w1 x2 needs only 4 products,
    not Winograd F(3,3)'s 5, because the padded samples are zero. Product k is
    (w0 + t_k w1 + r_k w2) (r_k x0 + t_k x1 + x2) with (t, r) = (1, -3/2), (-1, -3/2), (2, 3/2),
    (-2, 3/2): the even pair sums give y1, the odd differences give y0 and y2 (derived by matching
    the coefficients of w_a x_b; the tests check it exactly). Same (input, kernel, output) layout
    as `winograd_matrices`; in float32 it is as accurate as the direct conv (~3e-7 relative).
    """
    t_r = [(1.0, -1.5), (-1.0, -1.5), (2.0, 1.5), (-2.0, 1.5)]
    kernel = torch.tensor([[1.0, t, r] for t, r in t_r], dtype=torch.float64)  # [4, 3]
    input_transform = torch.tensor([[r, t, 1.0] for t, r in t_r], dtype=torch.float64)  # [4, 3]
    output = torch.tensor(
        [[-1 / 6, 1 / 6, 1 / 12, -1 / 12], [-1 / 6, -1 / 6, 1 / 6, 1 / 6], [1 / 4, -1 / 4, 1 / 8, -1 / 8]],
        dtype=torch.float64,
    )  # [3, 4]
    return input_transform, kernel, output


@lru_cache(maxsize=None)
def conv3x3_transforms(size: int) -> tuple[Tensor, Tensor, Tensor]:
    """2-D (row-major flattened) fast-conv matrices for a zero-padded 3x3 conv on a size x size map:
    input [F, P], kernel [F, 9], output [P, F], P = size*size, built by nesting a 1-D algorithm:
    the 4-product one for size 3 (F = 16), Winograd F(size, 3) otherwise (F = (size+2)^2).
    Cached (built once per size): treat the returned tensors as read-only."""
    input_1d, kernel_1d, output_1d = same_conv3_rank4() if size == 3 else winograd_matrices(size)
    return (
        torch.kron(input_1d, input_1d),
        torch.kron(kernel_1d, kernel_1d),
        torch.kron(output_1d, output_1d),
    )


class FusedInteraction:
    """All interaction blocks and f_P for one rollout, as a few large batched GEMMs.

    Built once per forward from the modules' conv weights (autograd reaches them through it).
    Same function as `InteractionBlock.forward`, computed differently, for speed on CPU:
    - every 3x3 conv on the 3x3 states runs as a fast (Winograd-style) convolution: F = 16
      per-"frequency" channel GEMMs (`same_conv3_rank4` nested in 2-D) instead of 81 (or 49
      non-padding) tap products, batched over the K = t_ref blocks (separate weights) and the
      frequencies in one bmm;
    - conv(concat(s_i, s_j)) = W_i s_i + W_j s_j, so f_R costs one product per object, not per
      pair; pair (i, j)'s pre-activation is R_i[i] + R_j[j] + b, and f_O, R_i, R_j share one GEMM;
    - the window is kept in the frequency domain, so each new state is transformed once.
    Layouts: spatial [P, K, n, C] and frequency [F, K, n, C] with P = S*S positions, F
    frequencies, n = B*N objects; position-first so each transform is one plain 2-D GEMM.
    Agrees with the direct convs to float32 rounding (~3e-7 relative on 3x3 states).
    """

    def __init__(self, blocks: nn.ModuleList, predictor: nn.Conv2d, state_size: int) -> None:
        weight = predictor.weight
        channels = predictor.out_channels
        num_blocks = len(blocks)
        input_2d, kernel_2d, output_2d = conv3x3_transforms(state_size)
        self.channels = channels
        self.positions = state_size * state_size
        self.frequencies = input_2d.shape[0]
        self.input_transform = input_2d.to(device=weight.device, dtype=weight.dtype)  # [F, P]
        self.output_transform = output_2d.to(device=weight.device, dtype=weight.dtype)  # [P, F]
        kernel_2d = kernel_2d.to(device=weight.device, dtype=weight.dtype)  # [F, 9]

        def stacked(get: Callable[[InteractionBlock], Tensor]) -> Tensor:
            return torch.stack([get(block) for block in blocks])  # [K, ...]

        def frequency_weight(conv_weight: Tensor) -> Tensor:  # [K, O, I, 3, 3] -> [F*K, I, O]
            _, out_ch, in_ch = conv_weight.shape[:3]
            transformed = torch.einsum("ft,koit->fkio", kernel_2d, conv_weight.flatten(3))  # [F, K, I, O]
            return transformed.reshape(self.frequencies * num_blocks, in_ch, out_ch)

        relation = stacked(lambda b: b.relation.weight)  # [K, C, 2C, 3, 3]
        state_conv = torch.cat(
            [stacked(lambda b: b.self_dynamics.weight), relation[:, :, :channels], relation[:, :, channels:]], dim=1
        )  # [K, 3C, C, 3, 3]: f_O, f_R's s_i half, f_R's s_j half
        self.state_weight = frequency_weight(state_conv)  # [F*K, C, 3C]
        self.affector_weight = frequency_weight(stacked(lambda b: b.affector.weight))  # [F*K, C, C]
        self.aggregator_weight = frequency_weight(stacked(lambda b: b.aggregator.weight))  # [F*K, 2C, C]

        def bias(get: Callable[[InteractionBlock], Tensor]) -> Tensor:  # -> [1, K, 1, C]
            return stacked(get)[None, :, None, :]

        self.self_bias = bias(lambda b: b.self_dynamics.bias)
        self.relation_bias = bias(lambda b: b.relation.bias)
        self.affector_bias = bias(lambda b: b.affector.bias)
        self.aggregator_bias = bias(lambda b: b.aggregator.bias)
        self.predictor_weight = weight.flatten(1).t()  # [K*C, C]
        self.predictor_bias = predictor.bias  # [C]

    def to_frequency(self, spatial: Tensor) -> Tensor:  # [P, ...] -> [F, ...]
        return torch.mm(self.input_transform, spatial.reshape(self.positions, -1)).view(
            self.frequencies, *spatial.shape[1:]
        )

    def to_spatial(self, frequency: Tensor) -> Tensor:  # [F, ...] -> [P, ...]
        return torch.mm(self.output_transform, frequency.reshape(self.frequencies, -1)).view(
            self.positions, *frequency.shape[1:]
        )

    def _conv(self, frequency: Tensor, weight: Tensor) -> Tensor:
        """Per-frequency channel GEMM: [F, K, n, I] x [F*K, I, O] -> [F, K, n, O]."""
        freqs, num_blocks, rows, in_ch = frequency.shape
        out = torch.bmm(frequency.reshape(freqs * num_blocks, rows, in_ch), weight)  # [F*K, n, O]
        return out.view(freqs, num_blocks, rows, weight.shape[-1])

    @staticmethod
    def relation_sum(rel_i: Tensor, rel_j: Tensor, pair_j: Tensor, batch: int) -> Tensor:
        """sum_{j != i} relu(rel_i[i] + rel_j[j]) for [P, K, B*N, C] inputs (bias already in rel_i).

        pair_j [N(N-1)] is `ordered_pairs(N)[1]`: i-major, so row i of its [N, N-1] view lists the j != i.
        """
        positions, num_blocks, rows, channels = rel_i.shape
        num_objects = rows // batch
        rel_i = rel_i.view(positions, num_blocks, batch, num_objects, channels)
        rel_j = rel_j.view(positions, num_blocks, batch, num_objects, channels)
        # index_select (backward: index_add) rather than advanced indexing, whose backward is a
        # sort-based scatter on CPU; the i side is a broadcast, no copy.
        others = rel_j.index_select(3, pair_j).view(positions, num_blocks, batch, num_objects, num_objects - 1, channels)
        relations = (rel_i.unsqueeze(4) + others).relu_().sum(4)  # [P, K, B, N, C]
        return relations.view(positions, num_blocks, rows, channels)

    def step(self, window: Tensor, pair_j: Tensor, batch: int) -> Tensor:
        """One rollout step: frequency-domain window [F, K, n, C] (slot k feeds block k) -> next [P, n, C]."""
        channels = self.channels
        projected = self.to_spatial(self._conv(window, self.state_weight))  # [P, K, n, 3C]
        own, rel_i, rel_j = projected.split(channels, dim=-1)  # each [P, K, n, C]
        # ReLUs run in place on the fresh sums they follow (autograd keeps the result, as for F.relu): the same
        # floats without a second buffer of each size to allocate and write.
        own = (own + self.self_bias).relu_()  # f_O(s_i)
        relations = self.relation_sum(rel_i + self.relation_bias, rel_j, pair_j, batch)  # sum_j f_R
        effect = self.to_frequency(relations.add_(own))  # [F, K, n, C]; in place on the sum's fresh result
        affected = (self.to_spatial(self._conv(effect, self.affector_weight)) + self.affector_bias).relu_()  # f_A
        aggregator_in = torch.cat([self.to_frequency(affected), window], dim=-1)  # [F, K, n, 2C] = (f_A, s_i)
        block_out = self.to_spatial(self._conv(aggregator_in, self.aggregator_weight))  # [P, K, n, C]
        block_out = (block_out + self.aggregator_bias).relu_()  # f_Z
        positions, num_blocks, rows, _ = block_out.shape  # [P, K, n, C]
        concatenated = block_out.permute(0, 2, 1, 3).reshape(positions * rows, num_blocks * channels)  # [P*n, K*C]
        nxt = torch.addmm(self.predictor_bias, concatenated, self.predictor_weight).relu_()  # f_P: [P*n, C]
        return nxt.view(positions, rows, channels)

    def rollout(self, states: Tensor, num_steps: int) -> Tensor:
        """[B, T, N, C, S, S] -> [B, num_steps, N, C, S, S]; the window of T states slides by one per step."""
        batch, t_ref, num_objects, channels, size, _ = states.shape
        spatial = states.permute(4, 5, 1, 0, 2, 3).reshape(self.positions, t_ref, batch * num_objects, channels)
        window = self.to_frequency(spatial)  # [F, T, n, C]
        _, pair_j = ordered_pairs(num_objects, states.device)
        predicted = []
        for _ in range(num_steps):
            nxt = self.step(window, pair_j, batch)  # [P, n, C]
            predicted.append(nxt)
            window = torch.cat([window[:, 1:], self.to_frequency(nxt).unsqueeze(1)], dim=1)  # [F, T, n, C]
        out = torch.stack(predicted).view(num_steps, size, size, batch, num_objects, channels)
        return out.permute(3, 0, 4, 5, 1, 2)  # [B, steps, N, C, S, S]


class RPCIN(nn.Module):
    """Region Proposal Convolutional Interaction Network: boxes choose where states are pooled from.

    Args:
        config: the network's sizes and the study's knobs (ModelConfig validates itself).

    Example:
        >>> import torch
        >>> from agents_free_training.model_config import ModelConfig
        >>> model = RPCIN(ModelConfig(hourglass_input="fixed_random", padding_mode="circular")).eval()
        >>> frames = torch.rand(2, 4, 3, 64, 64)  # [B, t_ref, 3, H, W] in [0, 1]
        >>> boxes = torch.tensor([10.0, 10.0, 14.0, 14.0]).expand(2, 4, 3, 4)  # [B, t_ref, N, 4] px
        >>> model(frames, boxes, 20).shape  # normalised (cx, cy, w, h) for 20 predicted frames
        torch.Size([2, 20, 3, 4])
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        channels = config.state_channels
        self.backbone = HourglassBackbone(config)
        self.object_state = nn.Sequential(
            nn.Conv2d(config.feature_channels, channels, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.interactions = nn.ModuleList(InteractionBlock(channels) for _ in range(config.t_ref))
        self.predictor = nn.Conv2d(config.t_ref * channels, channels, kernel_size=1)  # f_P, then ReLU
        self.decoder = nn.Linear(channels * config.roi_size**2, 4)

    def features(self, frames_flat: Tensor, frames_per_sample: int | None = None) -> Tensor:
        """The map that boxes are RoI-pooled from: [B*, 3, H, W] -> [B*, F, H/4, W/4].

        frames_per_sample: how many consecutive frames form one sample (random_share="sample");
        None treats every frame as its own sample, as for independent frames in probes and pictures.
        """
        return self.backbone(frames_flat, frames_per_sample)

    def feature_maps(self, frames_flat: Tensor, frames_per_sample: int | None = None) -> dict[str, Tensor]:
        """hourglass_input, hourglass_output and features maps [B*, C, H/4, W/4], for pictures/probes."""
        return self.backbone.feature_maps(frames_flat, frames_per_sample)

    def hourglass_output(self, frames_flat: Tensor, frames_per_sample: int | None = None) -> Tensor:
        """The hourglass module's output (after the padding_size crop): [B*, 3, H, W] -> [B*, C, H/4, W/4]."""
        return self.backbone.hourglass(self.backbone.hourglass_input(frames_flat, frames_per_sample))

    def reseed_random_input(self, seed: int) -> None:
        """Restart the `random` hourglass input's stream at `seed` (a no-op for other inputs).

        The model seeds it at construction with seeds.random_input_seed(config.seed, "train"); the evaluator
        calls this with random_input_seed(seed, "eval") so every evaluation draws the same maps.
        """
        self.backbone.reseed_random_input(seed)

    def pool(self, feature_map: Tensor, boxes: Tensor) -> Tensor:
        """RoIAlign: feature_map [M, F, h, w], boxes [M, N, 4] pixels -> [M, N, F, S, S]."""
        images, num_objects, _ = boxes.shape
        image_index = torch.arange(images, device=boxes.device, dtype=boxes.dtype).repeat_interleave(num_objects)
        rois = torch.cat([image_index[:, None], boxes.reshape(-1, 4)], dim=1)  # [M*N, 5]
        size = self.config.roi_size
        pooled = roi_align(
            feature_map,
            rois,
            output_size=(size, size),
            spatial_scale=self.config.spatial_scale,
            sampling_ratio=self.config.roi_sampling_ratio,
            aligned=False,
        )  # [M*N, F, S, S]
        return pooled.view(images, num_objects, *pooled.shape[1:])

    def encode(self, frames: Tensor, ref_boxes: Tensor) -> Tensor:
        """Object states of the reference frames: [B, T, 3, H, W], [B, T, N, 4] -> [B, T, N, C, S, S]."""
        batch, t_ref = frames.shape[:2]
        num_objects = ref_boxes.shape[2]
        feature_map = self.features(frames.flatten(0, 1), frames_per_sample=t_ref)  # [B*T, F, H/4, W/4]
        pooled = self.pool(feature_map, ref_boxes.flatten(0, 1))  # [B*T, N, F, S, S]
        states = self.object_state(pooled.flatten(0, 1))  # [B*T*N, C, S, S]
        return states.view(batch, t_ref, num_objects, *states.shape[1:])

    def rollout(self, states: Tensor, num_steps: int) -> Tensor:
        """Carry states forward in feature space: [B, T, N, C, S, S] -> [B, num_steps, N, C, S, S].

        The window of T states slides by one each step; nothing is re-pooled from images.
        """
        fused = FusedInteraction(self.interactions, self.predictor, self.config.roi_size)
        return fused.rollout(states, num_steps)

    def rollout_reference(self, states: Tensor, num_steps: int) -> Tensor:
        """The same rollout with the InteractionBlock convs applied directly (slower; for checks)."""
        window = list(states.unbind(1))  # T x [B, N, C, S, S]
        predicted = []
        for _ in range(num_steps):
            outputs = torch.cat([block(s) for block, s in zip(self.interactions, window)], dim=2)  # [B, N, T*C, S, S]
            nxt = F.relu(self.predictor(outputs.flatten(0, 1))).view_as(window[0])  # [B, N, C, S, S]
            predicted.append(nxt)
            window = window[1:] + [nxt]
        return torch.stack(predicted, dim=1)  # [B, steps, N, C, S, S]

    def decode(self, states: Tensor) -> Tensor:  # [..., C, S, S] -> [..., 4] normalised (cx, cy, w, h)
        return self.decoder(states.flatten(-3))

    def forward(self, frames: Tensor, ref_boxes: Tensor, num_steps: int) -> Tensor:
        """frames [B, T, 3, H, W] in [0, 1], ref_boxes [B, T, N, 4] pixel (x1, y1, x2, y2) ->
        predicted normalised (cx, cy, w, h) boxes [B, num_steps, N, 4]."""
        if frames.shape[1] != self.config.t_ref or ref_boxes.shape[1] != self.config.t_ref:
            raise StudyError(
                f"frames={tuple(frames.shape)}: expected {self.config.t_ref} reference frames in dim 1 of frames "
                f"and of ref_boxes (got ref_boxes {tuple(ref_boxes.shape)})"
            )
        states = self.encode(frames, ref_boxes)  # [B, T, N, C, S, S]
        return self.decode(self.rollout(states, num_steps))  # [B, steps, N, 4]
