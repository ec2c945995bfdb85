"""`simb --help` and a mistyped flag must answer without loading torch, warp or the rest of the heavy stack."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "warp", "torchrl", "tensordict", "numpy", "matplotlib", "ray", "torchvision", "tqdm")

PROBE = """
import sys
from agents_free_training.cli import main
code = main(sys.argv[1:])
heavy = sorted(m for m in {heavy!r} if m in sys.modules)
print("HEAVY=" + ",".join(heavy))
sys.exit(code)
"""


def run_cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PROBE.format(heavy=HEAVY), *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("argv, named", [
    (["--help"], None), (["train", "--help"], None), (["study", "--help"], None), (["generate", "--help"], None),
    (["probe", "--help"], None), (["train", "--no-such-flag"], "--no-such-flag"),
    (["study", "--experiment", "E9"], "E9"), (["generate", "--preset", "pool", "--out", "x"], "pool"),
])
def test_help_and_flag_errors_load_nothing_heavy(argv, named):
    r = run_cli(*argv)
    assert "HEAVY=\n" in r.stdout, f"{argv}: imported {r.stdout.split('HEAVY=')[-1].strip()}"
    if named is None:
        assert r.returncode == 0 and "usage: simb" in r.stdout, r.stderr
    else:  # one line on stderr that names the bad value
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and named in r.stderr, r.stderr


def test_choice_lists_are_the_ones_the_library_checks():
    """The parser's lists (import-light modules) are the very objects the acting modules validate against."""
    from agents_free_training import cli_choices as choices, probe, run_logger, study, study_executors
    from envs.datasets import executors, options as dataset_choices

    assert study.EXPERIMENTS is choices.EXPERIMENTS
    assert study_executors.EXECUTORS is choices.STUDY_EXECUTORS
    assert run_logger.LOGGERS is choices.LOGGERS
    assert probe.PROBE_SOURCES is choices.PROBE_SOURCES and probe.NORM_STATISTICS is choices.NORM_STATISTICS
    assert executors.EXECUTORS is dataset_choices.GENERATE_EXECUTORS


def test_kernels_package_still_exports_the_simulator():
    import kernels
    from kernels import BilliardSim, simulator

    assert BilliardSim is simulator.BilliardSim and kernels.OUTPUTS is simulator.OUTPUTS
    with pytest.raises(AttributeError, match="no_such_name"):
        kernels.no_such_name  # noqa: B018


def test_simb_version_prints_the_package_version(capsys):
    from importlib.metadata import version

    from agents_free_training.cli import main

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"simb {version('simb')}\n"


@pytest.mark.parametrize("command, default_protocol", [("train", "cpu"), ("study", "cpu"), ("curve", "cpu-sweep")])
def test_every_config_flags_help_shows_the_value_it_gets_when_not_given(command, default_protocol):
    """The config flags default to unset and the protocol fills them, so --help showed no defaults at all: each
    flag's help names the value of the default protocol and, where the protocols differ, each one's."""
    import dataclasses

    from agents_free_training.cli.config_flags import MODEL_DEST_PREFIX, MODEL_FIELDS_SET_BY_RUN
    from agents_free_training.cli.parsers import build_parser
    from agents_free_training.model_config import ModelConfig
    from agents_free_training.run_config import PROTOCOLS, resolve_config

    def shown(v):
        return ("yes" if v else "no") if isinstance(v, bool) else "none" if v is None else \
            f"{v:g}" if isinstance(v, float) else str(v)

    helps = {a.dest: a.help for a in build_parser()[1][command]._actions}
    configs = {p: resolve_config({"protocol": p}) for p in PROTOCOLS}
    for f in dataclasses.fields(configs["cpu"]):
        if f.name == "model":
            continue
        by = {p: shown(getattr(c, f.name)) for p, c in configs.items()}
        if f.name == "protocol":
            assert helps[f.name].endswith(f"(default: {default_protocol})"), helps[f.name]
        elif len(set(by.values())) == 1:
            assert f"(default: {by['cpu']}" in helps[f.name], (f.name, helps[f.name])
        else:
            assert f"(default: {default_protocol} {by[default_protocol]}; by --protocol: " in helps[f.name], helps[f.name]
            assert all(f"{p} {v}" in helps[f.name] for p, v in by.items()), (f.name, helps[f.name])
    for f in dataclasses.fields(ModelConfig):
        if f.name not in MODEL_FIELDS_SET_BY_RUN:
            assert f"(default: {shown(f.default)})" in helps[MODEL_DEST_PREFIX + f.name], f.name
