"""Committed study results are portable and self-describing: no machine paths, and each run names its code, packages,
protocol, precision, numerics, wall time and machine."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from agents_free_training.run_config import config_json, resolve_config

ROOT = Path(__file__).resolve().parents[1]


def test_a_study_given_absolute_paths_writes_none(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    out, data = work / "studies" / "E4", work / "data"  # absolute, inside the working directory
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "agents_free_training.cli", "study", "--experiment", "E4", "--protocol",
                        "tiny", "--steps", "2", "--seeds", "0", "--cells", "simb-border-zeros-zeros-p1-bias",
                        "--threads", "1", "--out", str(out), "--data-root", str(data), "--quiet"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    written = [p for p in out.rglob("*") if p.is_file() and p.suffix in (".json", ".jsonl", ".md", ".csv", ".txt")]
    assert {p.name for p in written} >= {"config.json", "results.json", "metrics.jsonl", "report.md", "summary.json"}
    for p in written:
        assert str(tmp_path) not in p.read_text(), f"{p.relative_to(out)} names the machine path {tmp_path}"
    run = next((out / "runs").iterdir())
    meta = json.loads((run / "config.json").read_text())
    assert meta["config"]["data_root"] == "data"
    assert meta["argv"][meta["argv"].index("--data-root") + 1] == "data"  # spelled as the config spells it
    assert len(meta["git_commit"].removesuffix("-dirty")) == 40 and meta["packages"]["torch"].startswith("2.")
    assert {"cores", "cpu", "bf16_support"} <= set(meta["machine"]) and meta["machine"]["cores"] >= 1
    assert meta["config"]["precision"] in ("fp32", "bf16")  # auto is resolved before it is recorded
    assert meta["config"]["protocol"] == "tiny" and meta["config"]["model"]["norm_numerics"] == "native"
    results = json.loads((run / "results.json").read_text())["eval"]
    assert results["train_wall_time_s"] > 0 and results["eval_time_s"] > 0


def test_a_location_spelled_absolute_or_relative_is_one_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rel = resolve_config({"protocol": "tiny", "data_root": "data"})
    absolute = resolve_config({"protocol": "tiny", "data_root": str(tmp_path / "data")})
    outside = resolve_config({"protocol": "tiny", "data_root": "/elsewhere/data"})
    assert json.loads(config_json(absolute))["data_root"] == json.loads(config_json(rel))["data_root"] == "data"
    assert json.loads(config_json(outside))["data_root"] == "/elsewhere/data"  # outside: kept as given


MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|tmp|root|home|check|Users|mnt|scratch|var|opt)/")


def test_committed_results_name_no_machine_path():
    """Every committed file under results/ (configs, metrics, results, reports, the queue's logs): no absolute path
    of the machine that made it (a data root or a log line written absolute would tie the file to that machine)."""
    listed = subprocess.run(["git", "ls-files", "-z", "results"], cwd=ROOT, capture_output=True, check=True).stdout
    files = [ROOT / name for name in listed.decode().split("\0") if name and not name.endswith(".png")]
    assert files, "no committed results found"
    named = [f"{p.relative_to(ROOT)}: {m.group(0)}..." for p in files if p.is_file()
             for m in [MACHINE_PATH.search(p.read_text(errors="replace"))] if m]
    assert not named, named[:10]
