"""What the pictures of models show, computed apart from the drawing: the hourglass feature maps of every input x
padding mode, and a test window's true and predicted ball paths (plots.py draws them)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import torch

from kernels.scene_config import PRESETS
from kernels.videos import render_videos

from .batches import EvalWindows
from .model_config import HOURGLASS_INPUTS, PADDING_MODES
from .run_config import TrainConfig, resolve_config
from .run_dir import CHECKPOINT, build_model, cell_name, load_trained_model, run_folder
from .seeds import PICTURE_SCENE_SEED, random_input_seed
from .windows import normalise_boxes, split_window, to_model_frames


class FeatureMapGrid(NamedTuple):
    """The hourglass output of every hourglass input x padding mode on one scene (plots.feature_map_picture)."""

    preset: str
    seed: int
    inputs: tuple[str, ...]
    """The rows, in order."""
    modes: tuple[str, ...]
    """The columns, in order."""
    channels: int
    """Channels drawn per cell."""
    boxes: torch.Tensor
    """[N, 4] the scene's ball boxes (x1, y1, x2, y2) in image pixels."""
    maps: dict[tuple[str, str], torch.Tensor]
    """(input, mode) -> [channels, H/4, W/4]: the channels that vary most across space, most varying first."""
    sources: dict[tuple[str, str], str]
    """(input, mode) -> the model that drew it: 'trained N steps' or 'initialisation, batch statistics'."""
    knobs: dict
    """Model knobs given beside the grid's own (they change every panel, so the title names them)."""


def trained_run(runs_dir: str | Path, cfg: TrainConfig) -> Path | None:
    """The trained run of cfg's cell under runs_dir: the one of the protocol's own length, else the longest run of
    the cell trained with another `--steps` (whose name carries its length); None when there is none."""
    run = run_folder(runs_dir, cfg)
    if (run / CHECKPOINT).exists():
        return run
    stem = re.escape(cell_name(cfg).removesuffix(f"-{cfg.protocol}"))
    lengths = re.compile(f"{stem}-steps-([0-9]+)-{re.escape(cfg.protocol)}-s{cfg.seed}")
    found = [(int(m.group(1)), p) for p in Path(runs_dir).glob("*") if (m := lengths.fullmatch(p.name))
             and (p / CHECKPOINT).exists()]
    return max(found)[1] if found else None


@torch.no_grad()
def feature_map_grid(preset: str = "simb", runs_dir: str | Path | None = None, seed: int = 0,
                     protocol: str = "cpu-sweep", channels: int = 3, bias: bool = True,
                     model_overrides: dict | None = None) -> FeatureMapGrid:
    """The hourglass module's output for every hourglass input x padding mode on one test scene.

    Uses a trained run of the cell where `runs_dir` has one (named as `simb study` names it for `protocol`), else
    a freshly initialised model: whether the map varies across space is already visible at initialisation.
    """
    video = render_videos(PRESETS[preset], PICTURE_SCENE_SEED, "test", 0, 1, 1)
    frames = to_model_frames(video["pixels"])[:, 0]  # [1, 3, H, W]
    boxes = video["boxes"][0, 0]  # [N, 4]
    maps, sources = {}, {}
    for hin in HOURGLASS_INPUTS:
        for mode in PADDING_MODES:
            knobs = {**(model_overrides or {}), "hourglass_input": hin, "padding_mode": mode, "hourglass_bias": bias}
            cfg = resolve_config({"preset": preset, "seed": seed, "protocol": protocol, "model": knobs})
            run = trained_run(runs_dir, cfg) if runs_dir else None
            if run is not None:
                model, _, step = load_trained_model(run)
                sources[(hin, mode)] = f"trained {step} steps"
            else:
                # Batch statistics, as in training: a fresh model's running statistics (0 and 1) barely normalise,
                # so in eval mode a constant input stays a non-zero constant whose zero padding draws a border
                # pattern that no training step ever sees (under exact numerics too).
                model = build_model(cfg).train()
                sources[(hin, mode)] = "initialisation, batch statistics"
            model.reseed_random_input(random_input_seed(seed, "eval"))
            fmap = model.hourglass_output(frames)[0]  # [C, H/4, W/4]
            # The channels that vary most across space show best whether the map encodes position.
            order = fmap.flatten(1).std(1).argsort(descending=True)[:channels]
            maps[(hin, mode)] = fmap[order]  # [channels, H/4, W/4]
    given = {k: v for k, v in (model_overrides or {}).items() if k not in ("hourglass_input", "padding_mode", "hourglass_bias")}
    return FeatureMapGrid(preset, seed, HOURGLASS_INPUTS, PADDING_MODES, channels, boxes, maps, sources, given)


class TrajectoryPanels(NamedTuple):
    """One test window's true ball centres and each run's predicted ones (plots.trajectory_picture)."""

    frame: torch.Tensor
    """[H, W, 3] uint8: the window's last reference frame."""
    centres: torch.Tensor
    """[L, N, 2] px: every ball's true centre in every frame of the window."""
    t_ref: int
    """Reference frames at the window's start."""
    predicted_frames: int
    """Frames each run predicts after them."""
    predictions: list[torch.Tensor]
    """Per run, [T, N, 2] px: its predicted centres."""
    titles: list[str]
    """Per run, its panel's title."""
    steps: list[int]
    """Per run, its training steps."""


@torch.no_grad()
def trajectory_panels(run_dirs: list[Path], window: int | None = None, titles: list[str] | None = None,
                      candidates: int = 256) -> TrajectoryPanels:
    """Each run's predicted paths for one test window of the first run's test data. `titles` (one per run) head
    the panels; the run directory's name does otherwise. `window` None picks, among the first `candidates` test
    windows, the one whose least-moving ball travels farthest (in most windows one ball is struck and the others
    wait, and a ball at rest has no path to show)."""
    models = [load_trained_model(r) for r in run_dirs]
    cfg = models[0][1]
    pixels, boxes = next(EvalWindows(cfg, progress=False).batches(candidates if window is None else window + 1))
    if window is None:
        travel = (boxes[:, 1:, :, :2] - boxes[:, :-1, :, :2]).norm(dim=-1).sum(1)  # [windows, N] px
        window = int(travel.min(1).values.argmax())
    pixels, boxes = pixels[window : window + 1], boxes[window : window + 1]  # [1, L, H, W, 3], [1, L, N, 4]
    H, W = pixels.shape[2], pixels.shape[3]
    centres = normalise_boxes(boxes, H, W)[0, :, :, :2] * torch.tensor([W, H])  # [L, N, 2] px
    t_ref = cfg.t_ref
    predictions, steps = [], []
    for model, mcfg, step in models:
        model.reseed_random_input(random_input_seed(mcfg.seed, "eval"))
        w = split_window(pixels, boxes, t_ref)
        predictions.append(model(w.frames, w.ref_boxes, cfg.eval_t_pred)[0, :, :, :2] * torch.tensor([W, H]))  # [T, N, 2] px
        steps.append(step)
    names = list(titles) if titles else [Path(r).name for r in run_dirs]
    return TrajectoryPanels(pixels[0, t_ref - 1], centres, t_ref, cfg.eval_t_pred, predictions, names, steps)
