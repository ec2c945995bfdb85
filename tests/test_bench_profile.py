"""The profile benchmark runs (--quick: tiny sizes), names every group and ends with the matrix share."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

from bench_profile import GROUPS, group_of  # noqa: E402


def test_profiler_events_fall_into_the_issue_groups():
    names = {"aten::mm": "matrix", "aten::convolution_backward": "matrix", "aten::mkldnn_convolution": "matrix",
             "aten::native_batch_norm_backward": "norms", "aten::add_": "elementwise",
             "aten::threshold_backward": "elementwise", "aten::index_add_": "gather/scatter",
             "torchvision::_roi_align_backward": "gather/scatter", "aten::cat": "concat/copies",
             "aten::fill_": "concat/copies", "aten::_foreach_addcdiv_": "optimiser", "aten::sum": "other",
             "aten::max_pool2d_with_indices": "other", "train_step": "other"}
    assert {name: group_of(name) for name in names} == names
    assert set(names.values()) == set(GROUPS)


def test_profile_quick_prints_the_groups_and_the_matrix_share_last():
    r = subprocess.run([sys.executable, str(BENCHMARKS / "bench_profile.py"), "--quick"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    for group in GROUPS:
        assert re.search(rf"^  {re.escape(group)} +[0-9.]+ ms +[0-9.]+%$", out, re.M), (group, out)
    share = re.fullmatch(r"matrix_share=([0-9.]+)", out.strip().splitlines()[-1])
    assert share and 0 < float(share.group(1)) < 1, out
