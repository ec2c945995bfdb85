"""The position-encoding study (E1-E5 of study-protocol.md): cells of runs, resumable, with tables, plots and maps."""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from .model_config import HOURGLASS_INPUTS, PADDING_MODES

CONTEXT_PRESETS = ("simb-border", "simb-split")


@dataclass(frozen=True)
class Cell:
    """One configuration of the study, trained once per seed."""

    name: str
    overrides: dict = field(hash=False)
    """TrainConfig overrides (model knobs under "model")."""
    row: str = ""
    """Table row label."""
    col: str = ""
    """Table column label."""


def _cell(preset: str, hourglass_input: str, padding_mode: str, bias: bool = True, padding_size: int = 1,
          row: str | None = None, col: str | None = None) -> Cell:
    name = f"{preset}-{hourglass_input}-{padding_mode}-p{padding_size}-{'bias' if bias else 'nobias'}"
    model = dict(hourglass_input=hourglass_input, padding_mode=padding_mode, hourglass_bias=bias,
                 padding_size=padding_size)
    return Cell(name, {"preset": preset, "model": model}, row or hourglass_input, col or padding_mode)


def run_name(cell: Cell, seed: int) -> str:
    """The run directory name of one (cell, seed) under a study's runs/."""
    return f"{cell.name}-s{seed}"


def experiment_cells(experiment: str) -> list[Cell]:
    """The cells of one experiment."""
    if experiment == "E1":
        return [_cell("simb", i, m, True) for i in HOURGLASS_INPUTS for m in PADDING_MODES]
    if experiment == "E2":
        return [_cell("simb", i, m, False) for i in HOURGLASS_INPUTS for m in PADDING_MODES]
    if experiment == "E3":
        return [_cell("simb", "fixed_random", m, True, p, row=m, col=f"p={p}") for m in PADDING_MODES for p in (1, 2, 3, 4)]
    if experiment == "E4":
        return [_cell(s, i, "zeros", True, row=s, col=i) for s in CONTEXT_PRESETS for i in ("visual", "zeros", "fixed_random")]
    if experiment == "E5":
        return [_cell(s, "fixed_random", m, True, row=s, col=m) for s in CONTEXT_PRESETS for m in PADDING_MODES]
    raise ValueError(f"experiment={experiment!r} is not one of {', '.join(EXPERIMENTS)}")


EXPERIMENTS = ("E1", "E2", "E3", "E4", "E5")


def run_study(experiment: str, out: str | Path, seeds: list[int], base_overrides: dict, progress: bool = True,
              cells: list[str] | None = None) -> Path:
    """Train and evaluate every (cell, seed) that has no results yet, then write the report. Returns the report."""
    from tqdm import tqdm

    from .run_config import resolve_config
    from .evaluate import evaluate_run
    from .trainer import RESULTS, Trainer

    out = Path(out)
    todo = experiment_cells(experiment)
    if cells:
        unknown = set(cells) - {c.name for c in todo}
        if unknown:
            raise ValueError(f"cells {sorted(unknown)} are not in {experiment} (its cells: {', '.join(c.name for c in todo)})")
        todo = [c for c in todo if c.name in cells]
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(c, s) for c in todo for s in seeds]
    bar = tqdm(jobs, desc=f"study {experiment}", unit="run", disable=not progress)
    for cell, seed in bar:
        run_dir = out / "runs" / run_name(cell, seed)
        results = run_dir / RESULTS
        if results.exists() and "eval" in json.loads(results.read_text()):
            continue
        model = {**base_overrides.get("model", {}), **cell.overrides.get("model", {})}
        cfg = resolve_config({**base_overrides, **cell.overrides, "seed": seed, "model": model})
        bar.set_postfix_str(run_dir.name)
        Trainer(cfg, run_dir, progress=False).run()
        evaluate_run(run_dir, progress=False)
    return write_report(experiment, out, cells=todo)


def collect(experiment: str, out: Path, cells: list[Cell] | None = None) -> list[dict]:
    """Per cell: results of every finished seed, and their mean and std."""
    rows = []
    for cell in cells or experiment_cells(experiment):
        evals = []
        for p in sorted((out / "runs").glob(f"{cell.name}-s*/results.json")):
            r = json.loads(p.read_text()).get("eval")
            if r is not None:
                evals.append(r)
        row = {"cell": cell.name, "row": cell.row, "col": cell.col, "seeds": [r["seed"] for r in evals]}
        for k in ("P1", "P2", "P1_constant", "P2_constant"):
            vals = [r[k] for r in evals]
            row[k] = statistics.fmean(vals) if vals else None
            row[k + "_std"] = statistics.stdev(vals) if len(vals) > 1 else 0.0 if vals else None
        row["fails"] = [r["fails_to_encode_position"] for r in evals]
        rows.append(row)
    return rows


def _fmt(row: dict, key: str) -> str:
    if row[key] is None:
        return "–"
    if row[key] != row[key]:  # NaN: some seed's predictions were not finite
        return "diverged ✗"
    fail = " ✗" if row["fails"] and all(row["fails"]) else ""
    return f"{row[key]:.1f} ± {row[key + '_std']:.1f}{fail}"


def table_markdown(rows: list[dict], key: str) -> str:
    row_labels = list(dict.fromkeys(r["row"] for r in rows))
    col_labels = list(dict.fromkeys(r["col"] for r in rows))
    by = {(r["row"], r["col"]): r for r in rows}
    lines = ["| | " + " | ".join(col_labels) + " |", "|---" * (len(col_labels) + 1) + "|"]
    for rl in row_labels:
        cells = [_fmt(by[(rl, cl)], key) if (rl, cl) in by else "" for cl in col_labels]
        lines.append(f"| {rl} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(experiment: str, out: Path, cells: list[Cell] | None = None) -> Path:
    """report.md (P1 and P2 tables, mean ± std over seeds, ✗ = fails to encode position) plus a plot."""
    rows = collect(experiment, out, cells)
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    consts = [r["P1_constant"] for r in rows if r["P1_constant"] is not None]
    lines = [f"# {experiment}: P1 and P2 (1000 x squared centre error), mean ± std over seeds", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M')}. ✗ marks a cell whose P1 stays above 90 % of the constant "
             f"(mean-centre) predictor's in every seed: it fails to encode position."]
    if consts:
        lines.append(f"Constant predictor on this test set: P1 {statistics.fmean(consts):.1f}.")
    lines += ["", "## P1 (steps 1-20)", "", table_markdown(rows, "P1"), "", "## P2 (steps 21-40)", "",
              table_markdown(rows, "P2"), ""]
    plot = _plot(experiment, rows, out)
    if plot:
        lines += [f"![{experiment}]({plot.name})", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def _plot(experiment: str, rows: list[dict], out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["P1"] is not None]
    if not done:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    if experiment == "E3":
        for mode in dict.fromkeys(r["row"] for r in done):
            pts = sorted((int(r["col"][2:]), r["P1"], r["P1_std"]) for r in done if r["row"] == mode)
            ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3,
                        label=mode)
        ax.set_xlabel("padding size p")
        ax.set_xticks([1, 2, 3, 4])
    else:
        labels = [f"{r['row']}\n{r['col']}" for r in done]
        ax.bar(range(len(done)), [r["P1"] for r in done], yerr=[r["P1_std"] for r in done], capsize=2,
               color=["#c44" if r["fails"] and all(r["fails"]) else "#48c" for r in done])
        ax.set_xticks(range(len(done)), labels, rotation=90, fontsize=6)
        # Diverged cells have no finite P1 to draw: say so where their bar would be, not leave a gap.
        for k, r in enumerate(done):
            if not math.isfinite(r["P1"]):
                ax.text(k, 2, "diverged ✗", rotation=90, ha="center", va="bottom", fontsize=7, color="#c44")
    consts = [r["P1_constant"] for r in done]
    ax.axhline(statistics.fmean(consts), color="k", ls="--", lw=1, label="constant predictor")
    ax.set_ylabel("P1")
    ax.set_title(f"{experiment}: P1 by cell (mean ± std over seeds)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / f"{experiment}_P1.png"
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def feature_map_picture(out: str | Path, preset: str = "simb", runs_dir: str | Path | None = None, seed: int = 0,
                        channels: int = 3, bias: bool = True) -> Path:
    """The hourglass module's output for every hourglass input x padding mode, boxes drawn on.

    Uses a trained run of the cell where `runs_dir` has one (name as the study writes it), else a freshly
    initialised model: the question "does the map vary across space" is already visible at initialisation.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from kernels.scene_config import PRESETS
    from kernels.generate import render_videos

    from .run_config import resolve_config
    from .model import RPCIN
    from .trainer import load_trained_model, to_model_frames

    scene = PRESETS[preset]
    video = render_videos(scene, 12345, "test", 0, 1, 1)
    frames = to_model_frames(video["pixels"])[:, 0]  # [1, 3, H, W]
    boxes = video["boxes"][0, 0]  # [N, 4]
    inputs, modes = HOURGLASS_INPUTS, PADDING_MODES
    fig, axes = plt.subplots(len(inputs), len(modes) * channels, figsize=(1.6 * len(modes) * channels, 1.9 * len(inputs)))
    sources = {}
    for i, hin in enumerate(inputs):
        for j, mode in enumerate(modes):
            run = Path(runs_dir) / run_name(_cell(preset, hin, mode, bias), seed) if runs_dir else None
            if run is not None and (run / "checkpoint.pt").exists():
                model, _, step = load_trained_model(run)
                sources[(hin, mode)] = f"trained {step} steps"
            else:
                cfg = resolve_config({"preset": preset, "seed": seed, "model": dict(
                    hourglass_input=hin, padding_mode=mode, hourglass_bias=bias)})
                torch.manual_seed(seed)
                model = RPCIN(cfg.model).eval()
                sources[(hin, mode)] = "initialisation"
            with torch.no_grad():
                torch.manual_seed(seed + 1)  # `random` input: another draw than the fixed_random buffer's
                fmap = model.hourglass_output(frames)[0]  # [C, H/4, W/4]
            # The channels that vary most across space show best whether the map encodes position.
            order = fmap.flatten(1).std(1).argsort(descending=True)[:channels]
            for c in range(channels):
                ax = axes[i, j * channels + c]
                ax.imshow(fmap[order[c]].numpy(), cmap="viridis", interpolation="nearest")
                for x1, y1, x2, y2 in (boxes / 4).tolist():
                    ax.add_patch(plt.Rectangle((x1 - 0.5, y1 - 0.5), x2 - x1, y2 - y1, fill=False, ec="r", lw=0.8))
                ax.set_xticks([])
                ax.set_yticks([])
                if c == 0:
                    ax.set_title(f"{mode}", fontsize=8)
            axes[i, 0].set_ylabel(hin, fontsize=8)
    kinds = sorted(set(sources.values()))
    fig.suptitle(f"Hourglass output on {preset} ({', '.join(kinds)}); {channels} most varying channels per cell; "
                 f"red: ball boxes / 4", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
