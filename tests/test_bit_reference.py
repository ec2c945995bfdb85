"""A tiny run's checkpoint and evaluation are bit-identical to the ones the hand-written schedule and BatchNorm code
gave (digests recorded from main at 6354978 with torch 2.14.1 on CPU, before the torch scheduler and update_bn)."""

from __future__ import annotations

import pytest
import torch

from bit_reference import tiny_run_digests

REFERENCE = {
    "model": "4a681a29897f212db26bc6a3a047ef935f6affb7182df3968b81368df64e8564",
    "optimizer": "c9ee0d6368e0814c8dc91cc2caa525907ab3d25ed94439bc8bb680e0cba50492",
    "eval": "cf8b4ff6991b120054f7d8ccb1cfb9bc473839dade1ffd816caa9d72cbda9f6b",
    "P1": "603.7008762359619",
}
"""`python tests/bit_reference.py` at 6354978 (the last commit with the hand-written schedule), run twice: the same."""


@pytest.mark.skipif(torch.__version__.split("+")[0] != "2.14.1", reason="the reference digests are of torch 2.14.1")
def test_tiny_run_is_bit_identical_to_the_reference(tmp_path):
    assert tiny_run_digests(str(tmp_path)) == REFERENCE
