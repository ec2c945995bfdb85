"""A tiny run's checkpoint and evaluation are bit-identical to the ones the hand-written schedule and BatchNorm code
gave (digests recorded from main at 6354978 with torch 2.14.1 on CPU, before the torch scheduler and update_bn).

torch and oneDNN pick their CPU kernels by instruction set, and a float sum taken in another order differs in its
last bits, so the digests are of one instruction-set level (torch.backends.cpu.get_cpu_capability()): the same code
gives other digests on a CPU with AVX-512 than on one with AVX2 only."""

from __future__ import annotations

import pytest
import torch

from bit_reference import recorded_for_this_cpu, tiny_run_digests

REFERENCE = {
    "AVX512": {  # an AMD EPYC with AVX-512
        "model": "4a681a29897f212db26bc6a3a047ef935f6affb7182df3968b81368df64e8564",
        "optimizer": "c9ee0d6368e0814c8dc91cc2caa525907ab3d25ed94439bc8bb680e0cba50492",
        "eval": "cf8b4ff6991b120054f7d8ccb1cfb9bc473839dade1ffd816caa9d72cbda9f6b",
        "P1": "603.7008762359619",
    },
    "AVX2": {  # an AMD EPYC with AVX2, no AVX-512
        "model": "c2542049c65a4553f0f3940eeb767c8b490fcbe5f2752c38fa0122a8a9c9a316",
        "optimizer": "f78f8082a4403a0caaedacd7105c3429508d7af6fd52a92f4ff550b7f56ada08",
        "eval": "dc04c7927ae3d781f49d0c70950b5de302465eb12996c3cda0f73d5602060af7",
        "P1": "603.7006974220276",
    },
}
"""Per instruction-set level, `python tests/bit_reference.py` run on the code of 6354978 (the last commit with the
hand-written schedule; the script is from the commit after it): twice on the first machine, the same; the AVX2 digests
from a worktree of 6354978 with that script, on a CPU whose torch capability is AVX2."""


@pytest.mark.skipif(torch.__version__.split("+")[0] != "2.14.1", reason="the reference digests are of torch 2.14.1")
def test_tiny_run_is_bit_identical_to_the_reference(tmp_path):
    expected = recorded_for_this_cpu(REFERENCE, "running tests/bit_reference.py on the code of 6354978")
    assert tiny_run_digests(str(tmp_path)) == expected
