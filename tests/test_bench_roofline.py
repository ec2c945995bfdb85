"""The roofline benchmark runs as `simb bench roofline --quick` and ends with its figure."""

from __future__ import annotations

import re
import subprocess
import sys


def test_roofline_quick_prints_the_cell_floor_last():
    r = subprocess.run([sys.executable, "-m", "agents_free_training.cli", "bench", "roofline", "--quick"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    step = re.search(r"one training step \(batch 8, T_pred 4, forward \+ backward\) ([0-9.]+) GFLOP", lines[0])
    assert step and float(step.group(1)) > 0, lines[0]
    floor = re.fullmatch(r"cell_minutes_floor=([0-9.]+)", lines[-1])
    assert floor and float(floor.group(1)) > 0, lines[-1]
