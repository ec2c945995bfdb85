"""Typed run configuration (training + evaluation), the named protocols that fill it, and its dict form."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

from kernels.scene_config import PRESETS

from .errors import StudyError
from .model_config import ModelConfig


@dataclass
class TrainConfig:
    """One training run of RPCIN on passive billiard rollouts, and its evaluation."""

    protocol: str = "cpu"
    """Named schedule whose values fill every field not given explicitly: paper (GPUs), cpu (2 cores, ~15 min a run)
    or cpu-sweep (2 cores, ~5 min a run, for whole experiments)."""
    preset: str = "simb"
    """Scene family (kernels.PRESETS): simb, simb-border, simb-split, simb-split-published."""
    source: str = "dataset"
    """Where training windows come from: dataset (a generated directory) or env (live BilliardsEnv rollouts)."""
    train_data: str | None = None
    """Training dataset directory; None generates (and caches) one under data_root."""
    test_data: str | None = None
    """Test dataset directory; None generates (and caches) one under data_root."""
    data_root: str = "data"
    """Where generated datasets are cached when train_data/test_data are not given."""
    train_videos: int = 1000
    """Training videos (dataset source)."""
    test_videos: int = 1000
    """Test videos for evaluation."""
    frames: int = 100
    """Frames per video."""
    data_seed: int = 0
    """Scene seed of generated datasets, in [0, 2**32) (train and test splits derive distinct streams from it);
    `seed` seeds the run, this seeds the scenes."""
    t_ref: int = 4
    """Reference frames per window."""
    t_pred: int = 20
    """Predicted steps per training window."""
    eval_t_pred: int = 40
    """Predicted steps per evaluation window (P1 = steps 1..20, P2 = steps 21..40)."""
    eval_window_stride: int = 1
    """Evaluate every k-th window start of each test video (1 = every window, as published)."""
    eval_batch_size: int = 128
    """Windows per evaluation batch."""
    precise_bn_batches: int = 0
    """Before evaluating, recompute every BatchNorm's population statistics from this many training batches
    (reset, then a cumulative average over the batches, in train mode without gradients); 0 evaluates with the
    running statistics that training left. Recorded in results.json."""
    batch_size: int = 200
    """Training windows per step."""
    steps: int = 100_000
    """Optimiser steps."""
    lr: float = 1e-3
    """Peak learning rate (Adam)."""
    weight_decay: float = 1e-6
    """L2 penalty added to the gradient (Adam's weight_decay, not decoupled)."""
    warmup_steps: int = 200
    """Linear warm-up from 0, then cosine decay 0.5 * lr * (1 + cos(pi * step / steps))."""
    tau_start: float = 0.01 ** (1 / 20)
    """Time weighting tau^t / sum tau^t starts at this tau and rises linearly to 1 over training."""
    flips: bool = True
    """Random horizontal and vertical flips (p = 0.5 each) of whole training windows."""
    seed: int = 0
    """Run seed: initial weights, data order, flips, and the fixed_random and random hourglass inputs
    (agents_free_training/seeds.py lists every stream); `data_seed` seeds the scenes."""
    nonfinite_grads: str = "zero"
    """What to do with non-finite gradient entries (loss still finite): zero them (counted in the log) or stop.

    A cell whose hourglass map is exactly constant (ones/zeros input with reflect/replicate/circular padding) gives
    BatchNorm zero variance: its backward multiplies gradients by 1/sqrt(eps) ~ 316 per layer and overflows float32
    inside the hourglass. Zeroing those entries lets the rest of the network train (and the cell fail honestly)."""
    device: str = "cpu"
    """Torch device of the model and its batches: cpu, or cuda[:i] where a GPU is present."""
    precision: str = "fp32"
    """Arithmetic of training and evaluation: fp32, or bf16 (torch.autocast to bfloat16 for the convolutions and
    matrix products, float32 master weights, optimiser state and loss; needs a CPU with AVX512-BF16 or AMX-BF16,
    else a one-line error), or auto (bf16 where the CPU supports it, else fp32). auto is resolved when the config
    is made, so config.json records the precision actually used."""
    threads: int = 2
    """Torch intra-op threads for the training step."""
    adam: str = "foreach"
    """How Adam updates the parameter tensors: foreach (one multi-tensor update; the very floats of loop), loop (one
    tensor at a time, torch's CPU default) or fused (torch's fused kernel: fewest passes over memory, and results
    that differ from the other two by float32 rounding)."""
    data_workers: int = 1
    """Processes preparing the next batches while the model trains (0 = in the training process)."""
    log_every: int = 10
    """Steps between metrics-log lines."""
    checkpoint_every: int = 100
    """Steps between checkpoints (written atomically; a killed run resumes from the last one)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The network and the study's knobs (image size and seed are set from the scenes and the run)."""

    def __post_init__(self) -> None:
        if self.precision == "auto":
            self.precision = "bf16" if bf16_support()[0] else "fp32"
        validate_train_config(self)


PROTOCOLS: dict[str, dict[str, Any]] = {
    # The published schedule (rpcin-reference.md).
    "paper": dict(batch_size=200, steps=100_000, train_videos=1000, test_videos=1000, t_pred=20,
                  warmup_steps=200, eval_window_stride=1, checkpoint_every=1000, log_every=50),
    # Sized for a 2-core CPU: about 15 minutes a run (measured in benchmarks/bench_train.py and the study notes).
    "cpu": dict(batch_size=32, steps=1400, train_videos=1000, test_videos=100, t_pred=20,
                warmup_steps=100, eval_window_stride=4, checkpoint_every=100, log_every=10),
    # The study's sweep on a 2-core CPU: ~5 minutes a cell, so E1 + E2 (40 cells) take ~3.5 hours per seed.
    "cpu-sweep": dict(batch_size=32, steps=400, train_videos=1000, test_videos=100, t_pred=20,
                      warmup_steps=50, eval_window_stride=4, checkpoint_every=50, log_every=10),
    # Seconds: for tests and the quick demo's smoke runs.
    "tiny": dict(batch_size=8, steps=20, train_videos=8, test_videos=4, t_pred=4, frames=40,
                 warmup_steps=5, eval_window_stride=8, checkpoint_every=10, log_every=5, eval_t_pred=24),
}

CHOICES: dict[str, tuple[str, ...]] = {
    "protocol": tuple(PROTOCOLS),
    "preset": tuple(PRESETS),
    "source": ("dataset", "env"),
    "nonfinite_grads": ("zero", "stop"),
    "precision": ("fp32", "bf16", "auto"),
    "adam": ("foreach", "loop", "fused"),
}
"""TrainConfig fields that take one of a few names."""

POSITIVE_INTS = ("train_videos", "test_videos", "frames", "t_ref", "t_pred", "eval_t_pred", "eval_window_stride",
                 "eval_batch_size", "batch_size", "steps", "threads", "log_every", "checkpoint_every")
NON_NEGATIVE_INTS = ("warmup_steps", "data_workers", "seed", "precise_bn_batches")
SEED_LIMIT = 2**32
"""data_seed (the scenes' seed) must lie in [0, SEED_LIMIT): the kernels' counter-based streams take 32 bits."""


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def validate_train_config(cfg: TrainConfig) -> None:
    """Raise StudyError naming the first bad field, its value and what is allowed."""
    for name, allowed in CHOICES.items():
        if getattr(cfg, name) not in allowed:
            raise StudyError(f"{name}={getattr(cfg, name)!r}: not one of {', '.join(allowed)}")
    for name in POSITIVE_INTS:
        if not _is_int(v := getattr(cfg, name)) or v < 1:
            raise StudyError(f"{name}={v!r}: must be an integer >= 1")
    for name in NON_NEGATIVE_INTS:
        if not _is_int(v := getattr(cfg, name)) or v < 0:
            raise StudyError(f"{name}={v!r}: must be an integer >= 0")
    if not _is_int(cfg.data_seed) or not 0 <= cfg.data_seed < SEED_LIMIT:
        raise StudyError(f"data_seed={cfg.data_seed!r}: must be an integer in [0, 2**32)")
    if not isinstance(cfg.device, str) or not (cfg.device == "cpu" or cfg.device.split(":")[0] == "cuda"):
        raise StudyError(f"device={cfg.device!r}: must be cpu or cuda[:i]")
    if not isinstance(cfg.lr, (int, float)) or not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        raise StudyError(f"lr={cfg.lr!r}: must be a finite number > 0")
    if not isinstance(cfg.weight_decay, (int, float)) or not (cfg.weight_decay >= 0 and math.isfinite(cfg.weight_decay)):
        raise StudyError(f"weight_decay={cfg.weight_decay!r}: must be a finite number >= 0")
    if not isinstance(cfg.tau_start, (int, float)) or not 0 < cfg.tau_start <= 1:
        raise StudyError(f"tau_start={cfg.tau_start!r}: must be in (0, 1]")
    if not isinstance(cfg.flips, bool):
        raise StudyError(f"flips={cfg.flips!r}: must be true or false")
    for name in ("train_data", "test_data"):
        if (v := getattr(cfg, name)) is not None and not isinstance(v, str):
            raise StudyError(f"{name}={v!r}: must be a directory path or None")
    if not isinstance(cfg.data_root, str) or not cfg.data_root:
        raise StudyError(f"data_root={cfg.data_root!r}: must be a directory path")
    if cfg.eval_t_pred < 20:
        raise StudyError(f"eval_t_pred={cfg.eval_t_pred}: must be >= 20 (P1 averages steps 1..20)")
    need = cfg.t_ref + max(cfg.t_pred, cfg.eval_t_pred)
    if cfg.frames < need:
        raise StudyError(f"frames={cfg.frames}: too short for windows of t_ref + max(t_pred, eval_t_pred) = {need} frames")
    if not isinstance(cfg.model, ModelConfig):
        raise StudyError(f"model={cfg.model!r}: must be a ModelConfig")
    if cfg.model.t_ref != cfg.t_ref:
        raise StudyError(f"t_ref={cfg.t_ref}: the model was configured for t_ref={cfg.model.t_ref}")


def check_precision_support(cfg: TrainConfig) -> None:
    """Refuse, in one line, a bf16 run on a CPU that cannot run it. A check of this machine, so it belongs where a run
    is made or trained, not in reading a config: a committed bf16 run's config reads on any CPU (its report, its
    folder's checks)."""
    if cfg.precision == "bf16" and cfg.device == "cpu":
        supported, why = bf16_support()
        if not supported:
            raise StudyError(f"precision='bf16': this CPU has no bf16 support ({why}); use --precision fp32 or auto")


# --------------------------------------------------------------------------------------------------
# Precision
def bf16_support() -> tuple[bool, str]:
    """(whether this CPU runs bf16 convolutions and matrix products natively, what was found).

    oneDNN's bf16 kernels need AVX512-BF16 or AMX-BF16; without them torch still accepts bf16 but emulates it,
    slower than float32, so that counts as no support.
    """
    import torch  # here, not at the top: the `simb` parser reads this module's dataclasses and must start fast

    if not torch.backends.mkldnn.is_available():
        return False, "torch was built without oneDNN"
    found = [name for name, check in (("AMX-BF16", torch.cpu._is_amx_tile_supported),
                                      ("AVX512-BF16", torch.cpu._is_avx512_bf16_supported)) if check()]
    if not found:
        return False, "neither AVX512-BF16 nor AMX-BF16 found"
    return True, " and ".join(found)


def autocast(cfg: TrainConfig) -> contextlib.AbstractContextManager:
    """The arithmetic context of a forward pass: bf16 autocast for precision bf16, else nothing."""
    if cfg.precision == "bf16":
        import torch

        return torch.autocast(device_type=torch.device(cfg.device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# --------------------------------------------------------------------------------------------------
def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def _known(cls, values: dict, where: str) -> dict:
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise StudyError(f"{where}: unknown field(s) {unknown}; the fields are {', '.join(f.name for f in dataclasses.fields(cls))}")
    return values


def _default(f: dataclasses.Field):
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def with_defaults(d: dict) -> dict:
    """A config dict written before some fields existed, with those fields at their defaults.

    Every field added to TrainConfig or ModelConfig defaults to what runs did before it existed (precision fp32,
    native numerics, no precise BatchNorm, ...), so an older run's config means the same with them filled in: it
    can be resumed, compared and re-run by newer code. Data locations are read in config_json's portable form."""
    out = {f.name: _default(f) for f in dataclasses.fields(TrainConfig) if f.name != "model"}
    out.update({k: v for k, v in d.items() if k != "model"})
    _portable_locations(out)  # runs recorded before locations were made portable compare in today's form
    model = {f.name: _default(f) for f in dataclasses.fields(ModelConfig)}
    model.update(d.get("model") or {})
    out["model"] = model
    return out


def from_dict(d: dict) -> TrainConfig:
    """The TrainConfig a config.json's "config" entry describes (validated like any other)."""
    if not isinstance(d, dict) or not isinstance(d.get("model"), dict):
        raise StudyError("config: needs a dict of TrainConfig fields with a 'model' dict of ModelConfig fields")
    _known(TrainConfig, d, "config")
    _known(ModelConfig, d["model"], "config model")
    d = with_defaults(d)
    model = ModelConfig(**d.pop("model"))
    return TrainConfig(**d, model=model)


def resolve_config(overrides: dict) -> TrainConfig:
    """Protocol defaults, then explicit overrides (model knobs under "model"); the model's image size, ball count,
    t_ref and seed follow the scenes and the run. This is the one path by which any knob reaches a model."""
    protocol = overrides.get("protocol", TrainConfig.protocol)
    if not isinstance(protocol, str) or protocol not in PROTOCOLS:
        raise StudyError(f"protocol={protocol!r}: not one of {', '.join(PROTOCOLS)}")
    values = {**PROTOCOLS[protocol], **{k: v for k, v in overrides.items() if k != "model"}, "protocol": protocol}
    _known(TrainConfig, values, "overrides")
    preset_name = values.get("preset", TrainConfig.preset)
    if not isinstance(preset_name, str) or preset_name not in PRESETS:
        raise StudyError(f"preset={preset_name!r}: not one of {', '.join(PRESETS)}")
    scene = PRESETS[preset_name]
    if not isinstance(overrides.get("model", {}), dict):
        raise StudyError(f"model={overrides['model']!r}: must be a dict of ModelConfig fields")
    model_kw = _known(ModelConfig, dict(overrides.get("model", {})), "model overrides")
    model_kw.update(image_height=scene.height, image_width=scene.width, num_balls=scene.num_balls,
                    seed=values.get("seed", TrainConfig.seed), t_ref=values.get("t_ref", TrainConfig.t_ref))
    cfg = TrainConfig(**values, model=ModelConfig(**model_kw))
    check_precision_support(cfg)
    return cfg


LOCATION_FIELDS = ("data_root", "train_data", "test_data")
"""TrainConfig fields that say where data lies on this machine, not what the run is."""


def portable_path(text: str) -> str:
    """A command-line word as config.json records it: an absolute path inside the working directory relative to
    it, as portable_location writes locations (so committed records name no machine); any other word as given."""
    return portable_location(text) if os.path.isabs(text) else text


def portable_location(text: str) -> str:
    """A data location as config.json records it: relative to the working directory when it lies inside it (however
    it was spelled), else as given."""
    if not os.path.isabs(text):
        return os.path.normpath(text)
    rel = os.path.relpath(text, os.getcwd())
    return text if rel == ".." or rel.startswith("../") else rel


def _portable_locations(d: dict) -> dict:
    for k in LOCATION_FIELDS:
        if isinstance(d.get(k), str):
            d[k] = portable_location(d[k])
    return d


def config_json(cfg: TrainConfig) -> str:
    """The config as recorded in config.json and compared on resume: data locations inside the working directory are
    written relative to it, so a committed run names no machine path and an absolute and a relative spelling of one
    location are the same run."""
    return json.dumps(_portable_locations(to_dict(cfg)), indent=1, sort_keys=True)
