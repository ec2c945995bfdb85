"""scripts/gpu_check.sh and its checks module: its CPU mode runs every check at tiny sizes, so the script cannot rot on
machines without a GPU; without CUDA and without --cpu it says so in one line and runs nothing."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kernels import PRESETS

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"


def has_gpu() -> bool:
    smi = shutil.which("nvidia-smi")
    listed = smi and "GPU" in subprocess.run([smi, "-L"], capture_output=True, text=True).stdout
    return bool(listed) or any(Path("/dev").glob("nvidia[0-9]*"))


def run(*args, env=None, timeout=600):
    full = {**os.environ, "GPU_CHECK_PYTHON": sys.executable, **(env or {})}
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=full, timeout=timeout)


def test_cpu_mode_runs_every_check_and_logs_it(tmp_path):
    r = run("--cpu", "--bench=norm", env={"OUT": str(tmp_path / "out")})
    assert r.returncode == 0, r.stdout + r.stderr
    for name in PRESETS:
        assert f"check kernels[{name}]: ok: 2 scenes x 3 frames, cpu bytes == cpu bytes on every key" in r.stdout, r.stdout
    assert "check env: ok: rollout of 2 scenes x 3 steps on cpu" in r.stdout, r.stdout
    assert "check train[fp32]: ok" in r.stdout, r.stdout
    assert "check train[bf16]: ok" in r.stdout or "check train[bf16]: skipped on this CPU" in r.stdout, r.stdout
    assert "exact_to_native_time=" in r.stdout and "check bench[norm]: ok" in r.stdout, r.stdout
    assert r.stdout.strip().splitlines()[-1].startswith("gpu_check: all checks passed in cpu mode")
    log = (tmp_path / "out" / "gpu_check.log").read_text()
    assert log.splitlines() == r.stdout.splitlines()  # everything printed is in the log


@pytest.mark.skipif(has_gpu(), reason="this machine has a GPU")
def test_without_cuda_it_says_so_in_one_line_and_runs_nothing(tmp_path):
    t0 = time.monotonic()
    r = run(env={"OUT": str(tmp_path / "out"), "GPU_CHECK_PYTHON": "/nonexistent/python"})
    assert r.returncode == 3 and r.stderr == ""
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpu_check: no CUDA GPU on this machine") and "--cpu" in lines[0]
    assert time.monotonic() - t0 < 10  # no venv set up, no Python started
    assert (tmp_path / "out" / "gpu_check.log").read_text().strip() == lines[0]


@pytest.mark.parametrize("args,needle", [(["--gpu"], "unknown argument '--gpu'"),
                                         (["--cpu", "--bench=nope"], "--bench='nope': no benchmark 'nope'")])
def test_bad_arguments_are_one_line(args, needle):
    r = run(*args)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "allowed" in lines[0], lines


def test_a_python_that_cannot_run_the_checks_is_one_line(tmp_path):
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'ModuleNotFoundError: No module named warp' >&2\nexit 1\n")
    fake.chmod(0o755)
    r = run("--cpu", "--bench=none", env={"GPU_CHECK_PYTHON": str(fake)})
    assert r.returncode == 1
    assert r.stdout.strip().splitlines()[-1] == f"gpu_check: {fake} cannot run the checks: ModuleNotFoundError: No module named warp"


def test_the_checks_module_reports_a_failed_check_and_keeps_going(capsys, monkeypatch):
    from agents_free_training import gpu_check

    checks = gpu_check.Checks("cpu")
    checks.kernels(presets=["simb"])
    # A device whose bytes differ must fail its check by name, and the next check still runs.
    real = checks._simulate
    monkeypatch.setattr(checks, "_simulate", lambda cfg, device, *a, **k: {
        key: (value + 1 if key == "position" and k.get("one_pass") is False else value)
        for key, value in real(cfg, device, *a, **k).items()})
    checks.kernels(presets=["simb-border"])
    checks.env()
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("check kernels[simb]: ok: 2 scenes x 3 frames, cpu bytes == cpu bytes on every key")
    assert lines[1].startswith("check kernels[simb-border]: FAILED: position: ") and "elements differ" in lines[1]
    assert lines[2].startswith("check env: ok: rollout of 2 scenes x 3 steps on cpu")
    assert checks.failed == ["kernels[simb-border]"]


@pytest.mark.parametrize("argv", [[], ["gpu"], ["cpu", "cuda"]])
def test_the_checks_module_refuses_a_bad_mode_in_one_line(argv, capsys):
    from agents_free_training import gpu_check

    assert gpu_check.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "give one of cuda, cpu" in err[0]
