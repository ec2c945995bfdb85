"""Typed run configurations (training + evaluation), the named protocols, and their command-line parsing."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import textwrap
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, get_type_hints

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
    """Dataset seed (train and test splits derive distinct streams from it)."""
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
    """Run seed: initial weights, data order, flips, and the fixed_random hourglass input."""
    nonfinite_grads: str = "zero"
    """What to do with non-finite gradient entries (loss still finite): zero them (counted in the log) or stop.

    A cell whose hourglass map is exactly constant (ones/zeros input with reflect/replicate/circular padding) gives
    BatchNorm zero variance: its backward multiplies gradients by 1/sqrt(eps) ~ 316 per layer and overflows float32
    inside the hourglass. Zeroing those entries lets the rest of the network train (and the cell fail honestly)."""
    device: str = "cpu"
    """Torch device of the model and its batches: cpu, or cuda[:i] where a GPU is present."""
    threads: int = 2
    """Torch intra-op threads for the training step."""
    data_workers: int = 1
    """Processes preparing the next batches while the model trains (0 = in the training process)."""
    log_every: int = 10
    """Steps between metrics-log lines."""
    checkpoint_every: int = 100
    """Steps between checkpoints (written atomically; a killed run resumes from the last one)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The network and the study's knobs (image size and seed are set from the scenes and the run)."""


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
    "source": ("dataset", "env"),
    "nonfinite_grads": ("zero", "stop"),
}


class ConfigValueError(ValueError):
    """A configuration value is out of range; the message names it and what is allowed."""


def validate_train_config(cfg: TrainConfig) -> None:
    from kernels.scene_config import PRESETS

    for name, allowed in CHOICES.items():
        if getattr(cfg, name) not in allowed:
            raise ConfigValueError(f"{name}={getattr(cfg, name)!r} is not one of {', '.join(allowed)}")
    if cfg.preset not in PRESETS:
        raise ConfigValueError(f"preset={cfg.preset!r} is not one of {', '.join(PRESETS)}")
    for name in ("train_videos", "test_videos", "frames", "t_ref", "t_pred", "eval_t_pred", "eval_window_stride",
                 "eval_batch_size", "batch_size", "steps", "threads", "log_every", "checkpoint_every"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigValueError(f"{name}={v!r} must be an integer >= 1")
    if not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise ConfigValueError(f"device={cfg.device!r} is not cpu or cuda[:i]")
    if cfg.warmup_steps < 0 or cfg.data_workers < 0:
        raise ConfigValueError("warmup_steps and data_workers must be >= 0")
    if not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        raise ConfigValueError(f"lr={cfg.lr!r} must be a positive number")
    if not 0 < cfg.tau_start <= 1:
        raise ConfigValueError(f"tau_start={cfg.tau_start!r} must be in (0, 1]")
    if cfg.eval_t_pred < 20:
        raise ConfigValueError(f"eval_t_pred={cfg.eval_t_pred} must be >= 20 (P1 averages steps 1..20)")
    need = cfg.t_ref + max(cfg.t_pred, cfg.eval_t_pred)
    if cfg.frames < need:
        raise ConfigValueError(f"frames={cfg.frames} is too short for windows of t_ref + t_pred = {need} frames")


# --------------------------------------------------------------------------------------------------
# Dataclass <-> dict / command line
def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    model = ModelConfig(**d.pop("model"))
    return TrainConfig(**d, model=model)


@lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string right under each field) of a dataclass, for --help."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(getattr(b, "value", None), ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


MODEL_FIELDS_SET_BY_RUN = {"image_height", "image_width", "num_balls", "seed", "t_ref"}
"""Model fields that follow from the scenes and the run, so they get no flag of their own."""


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{s!r} is not a boolean (true/false)")


def _arg_type(tp):
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return tp
    if tp == (str | None):
        return lambda s: None if s.lower() == "none" else s
    raise TypeError(tp)


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig and ModelConfig field (defaults None: unset fields come from the protocol)."""
    g = p.add_argument_group("run configuration (unset fields come from --protocol)")
    hints = get_type_hints(TrainConfig)
    docs = field_docs(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if f.name == "model":
            continue
        extra = {"choices": CHOICES[f.name]} if f.name in CHOICES else {}
        g.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=_arg_type(hints[f.name]), default=None,
                       help=docs.get(f.name, ""), **extra)
    m = p.add_argument_group("model (the study's knobs)")
    mhints = get_type_hints(ModelConfig)
    mdocs = field_docs(ModelConfig)
    for f in dataclasses.fields(ModelConfig):
        if f.name in MODEL_FIELDS_SET_BY_RUN:
            continue
        m.add_argument("--" + f.name.replace("_", "-"), dest="model__" + f.name, type=_arg_type(mhints[f.name]),
                       default=None, help=mdocs.get(f.name, ""))


def overrides_from_args(a: argparse.Namespace) -> dict:
    out, model = {}, {}
    for k, v in vars(a).items():
        if v is None:
            continue
        if k.startswith("model__"):
            model[k[len("model__"):]] = v
        elif k in {f.name for f in dataclasses.fields(TrainConfig)}:
            out[k] = v
    if model:
        out["model"] = model
    return out


def resolve_config(overrides: dict) -> TrainConfig:
    """Protocol defaults, then explicit overrides; model image size and seed follow the scenes and the run."""
    from kernels.scene_config import PRESETS

    protocol = overrides.get("protocol", TrainConfig.protocol)
    if protocol not in PROTOCOLS:
        raise ConfigValueError(f"protocol={protocol!r} is not one of {', '.join(PROTOCOLS)}")
    values = {**PROTOCOLS[protocol], **{k: v for k, v in overrides.items() if k != "model"}, "protocol": protocol}
    preset_name = values.get("preset", TrainConfig.preset)
    if preset_name not in PRESETS:
        raise ConfigValueError(f"preset={preset_name!r} is not one of {', '.join(PRESETS)}")
    scene = PRESETS[preset_name]
    model_kw = dict(overrides.get("model", {}))
    unknown = set(model_kw) - {f.name for f in dataclasses.fields(ModelConfig)}
    if unknown:
        raise ConfigValueError(f"unknown model field(s) {sorted(unknown)}")
    model_kw.update(image_height=scene.height, image_width=scene.width, num_balls=scene.num_balls,
                    seed=values.get("seed", TrainConfig.seed), t_ref=values.get("t_ref", TrainConfig.t_ref))
    try:
        model = ModelConfig(**model_kw)
        cfg = TrainConfig(**values, model=model)
    except TypeError as e:
        raise ConfigValueError(str(e)) from None
    validate_train_config(cfg)
    return cfg


def config_json(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True)
