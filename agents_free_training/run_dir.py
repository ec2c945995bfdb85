"""A training run's directory: its file names, atomic writes, its name, and loading the model it trained."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import io
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

from envs.atomic_files import atomic_write
from envs.datasets.format import generator_fingerprint, read_meta

from .errors import StudyError
from .model import RPCIN
from .model_config import ModelConfig
from .run_config import PROTOCOLS, TrainConfig, bf16_support, config_json, from_dict, portable_path

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
METRICS = "metrics.jsonl"
RESULTS = "results.json"
RUN_FILES = (CHECKPOINT, CONFIG, METRICS, RESULTS)
"""Every file simb writes in a run directory (plus the lock file and *.tmp while writing)."""


KNOB_LABELS = {"norm_numerics": ("numerics", "native"), "random_share": ("share", "frame"),
               "random_dist": ("dist", "normal"), "padding_scope": ("scope", "hourglass")}
"""Model knobs a run name carries only away from their default: field -> (the label its name part starts with, the
default). A labelled part (`share-batch`) cannot be read as the norm (`batch`) or as another knob's value."""

SCALE_LABELS = {"steps": "steps", "train_videos": "videos", "source": "source"}
"""Run fields a scaling study varies, named in a run's name only away from their protocol's value (or, for a field
the protocol leaves alone, TrainConfig's default): field -> the label its name part starts with (`steps-4000`)."""
WIDTH_LABELS = {"stem_channels": "stem", "hourglass_planes": "planes", "hourglass_depth": "depth",
                "feature_channels": "features", "state_channels": "state"}
"""Model sizes, named in a run's name only away from ModelConfig's published default (`stem-32-planes-64`)."""


def scale_parts(cfg: TrainConfig) -> list[str]:
    """`<label>-<value>` for each run length, scene count, source and model size away from its default: two points of
    a scaling study (or a curve run and a cpu-sweep cell) never share a run folder."""
    protocol = PROTOCOLS[cfg.protocol]
    train_defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.name in SCALE_LABELS}
    parts = [f"{label}-{getattr(cfg, k)}" for k, label in SCALE_LABELS.items()
             if getattr(cfg, k) != protocol.get(k, train_defaults[k])]
    model_defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    return parts + [f"{label}-{getattr(cfg.model, k)}" for k, label in WIDTH_LABELS.items()
                    if getattr(cfg.model, k) != model_defaults[k]]


def cell_name(cfg: TrainConfig) -> str:
    """Everything that tells runs apart except the seed: preset, the study's knobs, norm, run length, scenes, model
    sizes and protocol.

    Knobs at their defaults are left out, so names stay short and stable; the others read `<label>-<value>`."""
    return _cell_name(cfg, labelled=True)


def legacy_cell_name(cfg: TrainConfig) -> str:
    """cell_name as runs were first named: the non-default knobs' bare values (`...-bias-batch-batch-...`). Folders
    named so are still found (run_folder), so a study resumed in such a folder does not train its runs again."""
    return _cell_name(cfg, labelled=False)


def _cell_name(cfg: TrainConfig, labelled: bool) -> str:
    m = cfg.model
    parts = [cfg.preset, m.hourglass_input, m.padding_mode, f"p{m.padding_size}",
             "bias" if m.hourglass_bias else "nobias", m.norm]
    parts += [f"{label}-{getattr(m, k)}" if labelled else str(getattr(m, k))
              for k, (label, default) in KNOB_LABELS.items() if getattr(m, k) != default]
    if m.norm_shift_init:
        parts.append(f"shift-{m.norm_shift_init:g}" if labelled else f"shift{m.norm_shift_init:g}")
    return "-".join([*parts, *scale_parts(cfg), cfg.protocol])


def run_name(cfg: TrainConfig) -> str:
    """The run directory name of a config: the same in `simb train`, `simb study` and the pictures."""
    return f"{cell_name(cfg)}-s{cfg.seed}"


def run_folder(parent: str | os.PathLike, cfg: TrainConfig) -> Path:
    """The run directory of a config under parent: run_name's, or the legacy-named one where only that exists."""
    parent = Path(parent)
    legacy = parent / f"{legacy_cell_name(cfg)}-s{cfg.seed}"
    return legacy if legacy.is_dir() and not (parent / run_name(cfg)).exists() else parent / run_name(cfg)


def git_commit() -> str:
    """HEAD of the source checkout (with -dirty for uncommitted tracked changes), or "unknown"."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"


def dataset_provenance(root: Path | None) -> dict | None:
    """Which dataset a run used and which generator code made it (its fingerprint), for config.json/results.json."""
    if root is None:
        return None
    meta = read_meta(root) or {}
    return {"dir": Path(root).name, "generator_fingerprint": meta.get("generator_fingerprint"),
            "videos": meta.get("videos"), "frames": meta.get("frames")}


PACKAGES = ("torch", "torchvision", "warp-lang", "torchrl", "tensordict", "numpy")
"""Packages whose versions a run records."""


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine() -> dict:
    """The machine a run ran on: host, cores, CPU model, Python and its bf16 support (whether the run used bf16 is its
    config's precision, resolved when the config was made)."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    bf16, found = bf16_support()
    return {"host": platform.node(), "cores": os.cpu_count(), "cpu": model, "python": platform.python_version(),
            "bf16_support": bf16, "bf16_found": found}


def run_meta(cfg: TrainConfig, train_dataset: Path | None = None) -> dict:
    """What config.json records beside the config: how, where and when the run started, from which code and data."""
    return {"config": json.loads(config_json(cfg)), "argv": [portable_path(a) for a in sys.argv], "git_commit": git_commit(),
            "packages": package_versions(), "machine": machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "generator_fingerprint": generator_fingerprint(), "train_dataset": dataset_provenance(train_dataset),
            "resumes": []}


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save through a temporary file: a kill leaves the old checkpoint or the new one, never half of one.

    Serialised in memory, then written as bytes: torch.save straight to a full disk raises a RuntimeError that
    names neither the disk nor the file, where a plain write raises OSError(ENOSPC) with the file's name."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write(path, lambda tmp: tmp.write_bytes(buffer.getbuffer()))


def read_json(path: Path, what: str) -> dict:
    """A JSON file simb wrote, or a one-line StudyError saying what is wrong with it."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise StudyError(f"{str(path)!r}: no {what} there") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StudyError(f"{str(path)!r}: not a readable {what} ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise StudyError(f"{str(path)!r}: not a {what} (a JSON object was expected)")
    return data


def read_run_config(run_dir: str | os.PathLike) -> TrainConfig:
    return config_of(read_json(Path(run_dir) / CONFIG, "run config"), Path(run_dir) / CONFIG)


def config_of(meta: dict, path: Path) -> TrainConfig:
    """The TrainConfig in a run's config.json contents (meta), read from path."""
    if "config" not in meta:
        raise StudyError(f"{str(path)!r}: has no 'config' entry (not written by simb train)")
    return from_dict(meta["config"])


def load_checkpoint(path: Path) -> dict:
    """A checkpoint simb wrote (tensors and plain data only), or a one-line StudyError."""
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise StudyError(f"{str(path)!r}: no checkpoint there") from None
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError... for damaged files
        raise StudyError(f"{str(path)!r}: damaged checkpoint ({type(e).__name__}); delete it to train from the "
                         f"start, or restore it") from None
    if not isinstance(ckpt, dict) or not {"model", "step"} <= set(ckpt):
        raise StudyError(f"{str(path)!r}: not a simb checkpoint (no model/step entries)")
    return ckpt


def init_model(config: ModelConfig, seed: int) -> RPCIN:
    """A freshly initialised model whose weights are a pure function of `seed` (seeds.py: model_init)."""
    torch.manual_seed(seed)
    return RPCIN(config)


def build_model(cfg: TrainConfig) -> RPCIN:
    """The freshly initialised model of a run."""
    return init_model(cfg.model, cfg.seed)


def require_checkpoint(run_dir: Path) -> None:
    """A one-line StudyError unless run_dir holds a checkpoint, saying how to get one for a finished run kept
    without it: the runs under results/ are committed without their checkpoints (megabytes each)."""
    if (run_dir / CHECKPOINT).exists():
        return
    if (run_dir / RESULTS).exists():
        raise StudyError(f"{str(run_dir)!r}: a finished run kept without its {CHECKPOINT} (the runs under results/ "
                         f"keep none); train it again with `simb train --config {run_dir / CONFIG} --run-dir DIR` "
                         f"and give DIR")
    raise StudyError(f"{str(run_dir)!r}: no {CHECKPOINT} there (not a training run directory)")


def load_trained_model_and_checkpoint(run_dir: str | os.PathLike) -> tuple[RPCIN, TrainConfig, dict]:
    """The model of a run directory at its last checkpoint, in eval mode, with its config and the checkpoint (step,
    training time, optimiser state), read once."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise StudyError(f"run_dir={str(run_dir)!r}: not a directory")
    cfg = read_run_config(run_dir)
    require_checkpoint(run_dir)
    ckpt = load_checkpoint(run_dir / CHECKPOINT)
    model = RPCIN(cfg.model)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise StudyError(f"{str(run_dir / CHECKPOINT)!r}: does not fit the run's config ({first})") from None
    if cfg.device.startswith("cuda") and torch.cuda.is_available():
        model = model.to(cfg.device)
    model.eval()
    return model, cfg, ckpt


def load_trained_model(run_dir: str | os.PathLike) -> tuple[RPCIN, TrainConfig, int]:
    """The model of a run directory at its last checkpoint, in eval mode, with its config and step."""
    model, cfg, ckpt = load_trained_model_and_checkpoint(run_dir)
    return model, cfg, int(ckpt["step"])
