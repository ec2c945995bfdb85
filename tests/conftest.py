"""Shared fixtures: the repository root, the golden scenes beside it, and a quiet Warp."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT.parent / "shared" / "golden"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
if str(ROOT / "tests") not in sys.path:
    sys.path.insert(0, str(ROOT / "tests"))
# Tests use both cores through processes; keep torch from oversubscribing them inside each.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    if not GOLDEN.is_dir():
        pytest.skip(f"golden scenes not found at {GOLDEN}")
    return GOLDEN


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT
