"""The `simb` parser: one function per subcommand, each adding that subcommand's parser and flags."""

from __future__ import annotations

import argparse
import re

from envs.datasets.options import GENERATE_EXECUTORS
from kernels.scene_config import PRESETS, SPLIT_STREAMS

# Only import-light modules here (no torch, warp, torchrl, matplotlib): `simb --help` and a mistyped flag answer
# at once. The commands' bodies, and the library they call, are in .commands, which .entry imports once a
# command runs.
from ..cli_choices import EXPERIMENTS, LOGGERS, NORM_STATISTICS, PROBE_SOURCES, SCALING_AXES, STUDY_EXECUTORS
from ..model_config import HOURGLASS_INPUTS, PADDING_MODES
from .config_flags import add_config_arguments, add_model_arguments

STUDY_ALIASES = ("maps", "curve")
"""`simb study --experiment maps|curve`: the spelling of `simb maps` and `simb curve` that scripts use."""

BENCHMARKS = ("generate", "env", "train", "norm", "cell", "compile", "roofline", "profile")


# --------------------------------------------------------------------------------------------------
# Parsers
class OneLineParser(argparse.ArgumentParser):
    """Bad flags get one line on stderr and exit status 2, like every other bad input (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_scene_arguments(p: argparse.ArgumentParser, default_preset: str = "simb") -> None:
    g = p.add_argument_group("scene")
    g.add_argument("--preset", default=default_preset, choices=tuple(PRESETS), metavar="{" + ",".join(PRESETS) + "}",
                   help=f"scene family (default {default_preset})")
    g.add_argument("--height", type=int, metavar="PX", help="canvas height (overrides the preset)")
    g.add_argument("--width", type=int, metavar="PX", help="canvas width (overrides the preset)")
    g.add_argument("--balls", type=int, metavar="N", help="balls per scene (overrides the preset)")
    g.add_argument("--radius", type=float, metavar="PX", help="ball radius in px (overrides the preset)")
    g.add_argument("--border-min", type=int, metavar="PX", help="smallest border width (with --border-max)")
    g.add_argument("--border-max", type=int, metavar="PX", help="largest border width (with --border-min)")
    g.add_argument("--bar-min", type=int, metavar="COL",
                   help="smallest bar centre column (with --bar-max); 63 for the published SimB-Split")
    g.add_argument("--bar-max", type=int, metavar="COL", help="largest bar centre column (with --bar-min)")


def _add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def package_version() -> str:
    """The installed simb's version (pyproject.toml's), or "unknown" when run from a tree that was never installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("simb")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The `simb` parser and its subcommands' parsers by name (for naming flags in error messages)."""
    p = OneLineParser(prog="simb", description="Billiard scenes, TorchRL envs and the RPCIN position study")
    p.add_argument("--version", action="version", version=f"simb {package_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (add_generate_parser, add_verify_parser, add_show_parser, add_train_parser, add_eval_parser, add_study_parser,
                add_scaling_parser,
                add_maps_parser, add_curve_parser, add_probe_parser, add_bench_parser, add_demo_parser, add_export_parser,
                add_predict_parser):
        add(sub)
    return p, dict(sub.choices)


def add_generate_parser(sub) -> argparse.ArgumentParser:
    g = sub.add_parser("generate", help="generate a dataset (tensordict memmap directory)")
    add_scene_arguments(g)
    g.add_argument("--split", default="train", choices=tuple(SPLIT_STREAMS),
                   help="each split has its own seed stream (default train)")
    g.add_argument("--videos", type=int, default=1000, metavar="N", help="videos (default 1000)")
    g.add_argument("--frames", type=int, default=100, metavar="N", help="frames per video (default 100)")
    g.add_argument("--seed", type=int, default=0, metavar="INT",
                   help="scene seed, in [0, 2**32): what `simb train --data-seed` calls it (default 0)")
    g.add_argument("--out", required=True, metavar="DIR", help="output directory")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (Warp CPU kernels are single-threaded; default 1); with --executor ray, "
                        "chunk tasks in flight (default: as many as Ray schedules)")
    g.add_argument("--chunk-size", type=int, default=None, metavar="N", help="videos per chunk (default: ~128 MB a chunk)")
    g.add_argument("--force", action="store_true", help="replace an existing simb dataset made with other parameters")
    g.add_argument("--shard", metavar="I/N",
                   help="write only shard I of N of the chunks (run all N, at once or not, on machines sharing the "
                        "directory, with the same other flags; the last to finish marks the dataset complete)")
    g.add_argument("--executor", default="local", choices=GENERATE_EXECUTORS,
                   help="run chunks in local worker processes or as Ray tasks (ray: pip install -e .[cluster]; "
                        "connects to RAY_ADDRESS if set, else starts a local Ray) (default local)")
    _add_quiet(g)
    # `--shard -1/2` is a (bad) value, not an unknown flag: let argparse take -N/M as a value, so it is named.
    g._negative_number_matcher = re.compile(r"^-\d+(/\d*)?$|^-\d*\.\d+$")
    return g


def add_verify_parser(sub) -> argparse.ArgumentParser:
    v = sub.add_parser("verify", help="recompute a dataset's checksums (read-only)")
    v.add_argument("dir", help="dataset directory")
    return v


def add_show_parser(sub) -> argparse.ArgumentParser:
    s = sub.add_parser("show", help="picture of one video: contact sheet (.png) or animation (.gif)")
    s.add_argument("dir", help="dataset directory")
    s.add_argument("--video", type=int, default=0, metavar="INDEX", help="video index (default 0)")
    s.add_argument("--out", required=True, metavar="FILE", help="a .png contact sheet or a .gif animation")
    s.add_argument("--sheet-frames", type=int, default=16, metavar="N", help="frames on the contact sheet (default 16)")
    return s


def add_train_parser(sub) -> argparse.ArgumentParser:
    t = sub.add_parser("train", help="train RPCIN on passive rollouts (resumes a killed run with the same command)")
    t.add_argument("--run-dir", metavar="DIR", help="run directory (default runs/<preset>-<knobs>-<protocol>-s<seed>)")
    t.add_argument("--force", action="store_true", help="start over in a run directory that holds another config")
    t.add_argument("--config", metavar="FILE",
                   help="start from this config (a run's config.json re-runs that run); flags given still override")
    t.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and run nothing")
    t.add_argument("--logger", default="none", choices=LOGGERS,
                   help="also mirror metrics.jsonl, the config and the evaluation (eval/P1, ...) into a TorchRL logger "
                        "under RUN/logs (csv needs no extra; tensorboard, wandb, mlflow: pip install -e .[NAME]) (default none)")
    t.add_argument("--eval", action=argparse.BooleanOptionalAction, default=True,
                   help="evaluate the last checkpoint at the end (default: yes)")
    t.add_argument("--nproc", type=int, metavar="K",
                   help="train on K processes (DDP, BatchNorm statistics of the whole batch; K must divide the batch "
                        "size): K CPU processes with --device cpu, one per GPU with --device cuda; the same as "
                        "`torchrun --nproc-per-node K -m agents_free_training.cli train ...` (default 1)")
    _add_quiet(t)
    add_config_arguments(t)
    return t


def add_eval_parser(sub) -> argparse.ArgumentParser:
    e = sub.add_parser("eval", help="P1, P2, S1, S2 of a run's last checkpoint on every test window")
    e.add_argument("run_dir", help="a training run directory")
    e.add_argument("--test-data", metavar="DIR", help="test dataset directory (default: the run's)")
    e.add_argument("--eval-window-stride", type=int, metavar="K", help="every k-th window start (default: the run's)")
    e.add_argument("--precise-bn-batches", type=int, metavar="N",
                   help="recompute BatchNorm statistics from N training batches first (default: the run's, usually 0)")
    e.add_argument("--logger", default="none", choices=LOGGERS,
                   help="also log the numbers as eval/<name> into a TorchRL logger under RUN/logs (default none)")
    _add_quiet(e)
    return e


def add_study_parser(sub) -> argparse.ArgumentParser:
    st = sub.add_parser("study", help="run an experiment of the study (E1..E5)")
    st.add_argument("--experiment", required=True, choices=(*EXPERIMENTS, *STUDY_ALIASES),
                    help="the experiment; maps and curve are aliases of `simb maps` and `simb curve` (with --seeds "
                         "for their one seed)")
    st.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED", help="run seeds (default 0 1 2)")
    st.add_argument("--cells", nargs="+", metavar="CELL", help="only these cells (names as in the report's Cell names table)")
    st.add_argument("--out", metavar="DIR", help="study directory (default studies/<experiment>)")
    st.add_argument("--runs", metavar="DIR", help="maps: a study's runs/ directory to take trained models from; curve: another runs/ "
                    "directory with shorter runs of the curve's cells (e.g. E1's)")
    st.add_argument("--report-only", action="store_true", help="rebuild the report from finished runs")
    st.add_argument("--adopt-from", metavar="DIR",
                    help="first copy in another study's finished runs that are exactly runs of this one (same config "
                         "field for field), e.g. E3 --adopt-from results/E1/default: E3's p = 1 row is E1's "
                         "fixed_random row; with --report-only, adopt and report without training")
    _add_executor_arguments(st)
    _add_quiet(st)
    add_config_arguments(st)
    return st


def _add_executor_arguments(p: argparse.ArgumentParser) -> None:
    """--executor and the Ray options of `simb study` and `simb scaling`."""
    p.add_argument("--executor", default="local", choices=STUDY_EXECUTORS,
                   help="local: one run after another here (default); ray: one Ray task per run (pip install -e "
                        ".[cluster]); runs another study process is on are skipped, failed runs reported")
    p.add_argument("--address", metavar="ADDR",
                   help="ray: join this Ray cluster (host:port, or auto); default: start a local Ray instance")
    p.add_argument("--cpus-per-task", type=float, metavar="N",
                   help="ray: CPUs each run asks for; its torch threads follow (default: --threads if given, else 1)")
    p.add_argument("--gpus-per-task", type=float, metavar="N",
                   help="ray: GPUs each run asks for, a fraction shares one (default 0; >0 needs --device cuda)")
    p.add_argument("--max-retries", type=int, metavar="N",
                   help="ray: reruns of a run whose worker died; it resumes from its checkpoint (default 3)")


def add_scaling_parser(sub) -> argparse.ArgumentParser:
    sc = sub.add_parser("scaling", help="a scaling study: P1 of a few cells against samples seen, distinct training "
                                        "scenes or width, with fits (resumable; one run per point and seed)")
    sc.add_argument("--axis", required=True, choices=SCALING_AXES,
                    help="samples: one run per budget (--budgets); scenes: training videos or live scenes at one "
                         "budget (--scenes, --budget); width: the backbone's planes times a factor (--widths, --budget)")
    sc.add_argument("--cells", nargs="+", metavar="CELLS",
                    help="cells, comma- or space-separated: <input>-<mode> (visual-circular) or a study's cell name "
                         "(simb-visual-circular-p1-bias); needed to train, optional with --report-only")
    sc.add_argument("--seeds", nargs="+", default=["0"], metavar="SEEDS", help="run seeds, e.g. 0,1 (default 0)")
    sc.add_argument("--out", metavar="DIR", help="study directory (default studies/scaling-<axis>)")
    sc.add_argument("--budgets", nargs="+", metavar="STEPS",
                    help="samples axis: run lengths in steps of the protocol's batch, e.g. 1000,2000,4000 (default "
                         "1000,2000,4000,8000,16000; paper 6250,...,100000)")
    sc.add_argument("--budget", type=str, metavar="STEPS",
                    help="scenes and width axes: the one run length (default 4000; paper 25000)")
    sc.add_argument("--scenes", nargs="+", metavar="VIDEOS",
                    help="scenes axis: training videos, or env for live scenes (default 100,1000,10000,env)")
    sc.add_argument("--widths", nargs="+", metavar="FACTORS",
                    help="width axis: factors of stem_channels and hourglass_planes (default 0.5,1,2)")
    sc.add_argument("--runs", nargs="+", metavar="DIR",
                    help="runs/ folders of other studies: a finished run there whose config is a point's (but for "
                         "where it ran: threads, data root, ...) counts as that point, and the report compares "
                         "the points this study trained itself with such runs")
    sc.add_argument("--reuse-runs", action=argparse.BooleanOptionalAction, default=True,
                    help="copy a --runs run in as its point instead of training it (default: yes); --no-reuse-runs "
                         "trains every point here and the report checks it against the given run")
    sc.add_argument("--report-only", action="store_true", help="rebuild the report from finished runs")
    sc.add_argument("--plan", action="store_true",
                    help="print each run of the study with where it stands (finished, given, running elsewhere, "
                         "resumes from a checkpoint, to train), the steps left and an estimate of the hours left; "
                         "trains and writes nothing")
    _add_executor_arguments(sc)
    _add_quiet(sc)
    add_config_arguments(sc)
    return sc


def _add_report_parser(sub, name: str, help: str, out_help: str, runs_help: str) -> argparse.ArgumentParser:
    """A study report drawn from runs (`maps`, `curve`): --out, --runs and the config flags (--seed: whose runs)."""
    r = sub.add_parser(name, help=help)
    r.add_argument("--out", metavar="DIR", help=out_help)
    r.add_argument("--runs", metavar="DIR", help=runs_help)
    add_config_arguments(r, default_protocol="cpu-sweep")  # the protocol the study's runs were trained with
    return r


def add_maps_parser(sub) -> argparse.ArgumentParser:
    return _add_report_parser(
        sub, "maps", "picture of the hourglass output of every input x padding mode (feature maps); --seed picks "
        "whose trained runs are drawn", "output directory, for OUT/feature_maps.png (default studies/maps)",
        "a study's runs/ directory to take trained models from (default: every cell at initialisation)")


def add_curve_parser(sub) -> argparse.ArgumentParser:
    return _add_report_parser(
        sub, "curve", "the learning-curve report: P1 against training steps of the --seed runs of "
        "scripts/learning_curve.sh", "curve directory: its runs/ and the report (default studies/curve)",
        "another runs/ directory with shorter runs of the curve's cells (e.g. E1's)")


def add_probe_parser(sub) -> argparse.ArgumentParser:
    pr = sub.add_parser("probe", help="can position be read from a backbone's pooled features? (ridge R2, seconds)")
    pr.add_argument("--run", metavar="DIR", help="probe this training run's model (default: fresh models over a grid)")
    pr.add_argument("--preset", default="simb", choices=tuple(PRESETS), metavar="{" + ",".join(PRESETS) + "}",
                    help="scene family: image size and the frames for visual input (default simb)")
    pr.add_argument("--inputs", nargs="+", default=list(HOURGLASS_INPUTS), choices=HOURGLASS_INPUTS, metavar="INPUT",
                    help=f"hourglass inputs of the grid: {', '.join(HOURGLASS_INPUTS)} (default all)")
    pr.add_argument("--padding-modes", nargs="+", default=list(PADDING_MODES), choices=PADDING_MODES, metavar="MODE",
                    help=f"padding modes of the grid: {', '.join(PADDING_MODES)} (default all)")
    pr.add_argument("--biases", default="both", choices=("both", "with", "without"),
                    help="hourglass convs with bias, without, or both (default both)")
    pr.add_argument("--source", default="features", choices=PROBE_SOURCES, help="which map is pooled (default features)")
    pr.add_argument("--norm-statistics", choices=NORM_STATISTICS, default="running",
                    help="BatchNorm statistics in the probe's eval-mode passes: the model's own (running, default; "
                         "0 and 1 in a fresh model) or recomputed from a few probe batches first (calibrated: "
                         "precise BatchNorm on the probe's frames)")
    pr.add_argument("--visual-frames", default="scenes", choices=("scenes", "noise"),
                    help="images for visual input: rendered test scenes or uniform noise (default scenes)")
    pr.add_argument("--num-boxes", type=int, default=2048, metavar="N", help="boxes pooled per configuration")
    pr.add_argument("--seed", type=int, default=0, metavar="INT",
                    help="probe seed: model initialisation, boxes, noise frames and random inputs (default 0)")
    pr.add_argument("--out", metavar="FILE", help="also write the rows as JSON")
    add_model_arguments(pr, skip=("hourglass_input", "padding_mode", "hourglass_bias"))
    return pr


def add_bench_parser(sub) -> argparse.ArgumentParser:
    b = sub.add_parser("bench", help="run a benchmark script (prints its figures and, last, its ratio)")
    b.add_argument("which", choices=BENCHMARKS)
    b.add_argument("--quick", action="store_true", help="a small, fast size (smoke test, not a measurement)")
    return b


def add_demo_parser(sub) -> argparse.ArgumentParser:
    d = sub.add_parser("demo", help="the quick demo: generate, train two contrasting cells, evaluate, draw")
    d.add_argument("--out", default="demo", metavar="DIR", help="demo directory (default demo)")
    d.add_argument("--steps", type=int, metavar="N", help="training steps per cell (default 300)")
    d.add_argument("--train-videos", type=int, metavar="N", help="training videos (default 200)")
    d.add_argument("--test-videos", type=int, metavar="N", help="test videos (default 20)")
    _add_quiet(d)
    return d


def add_predict_parser(sub) -> argparse.ArgumentParser:
    x = sub.add_parser("predict", help="a run's predicted pixel trajectories for a dataset's windows (.npz)")
    x.add_argument("run", help="a training run directory")
    x.add_argument("--data", required=True, metavar="DIR", help="dataset directory whose windows are predicted")
    x.add_argument("--out", required=True, metavar="FILE",
                   help="a .npz of boxes [W, T, N, 4] and centres [W, T, N, 2] px, true_boxes, video, start")
    x.add_argument("--steps", type=int, metavar="N", help="predicted steps per window (default: the run's eval_t_pred)")
    x.add_argument("--window-stride", type=int, metavar="K", help="every k-th window start (default: the run's)")
    return x


def add_export_parser(sub) -> argparse.ArgumentParser:
    x = sub.add_parser("export", help="write a dataset in another code base's layout (rpin: the published RPIN's SimB)")
    x.add_argument("dataset", help="a generated dataset directory")
    x.add_argument("out", help="output directory (rpin: OUT/<split>.hkl, OUT/<split>/<video>/, OUT/<split>/<video>.pkl)")
    x.add_argument("--format", required=True, choices=("rpin",),
                   help="rpin: the hickle file and box annotations RPIN's SimB loader reads (pip install -e .[rpin])")
    x.add_argument("--split", metavar="NAME", help="split name of the files (default: the dataset's split)")
    x.add_argument("--chunk-videos", type=int, metavar="N",
                   help="videos converted at a time; memory grows with it (default: ~64 MB of frames)")
    x.add_argument("--force", action="store_true", help="replace an earlier export of the split")
    return x
