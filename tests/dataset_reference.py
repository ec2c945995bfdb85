"""The byte-identity reference of generated datasets: sha256 of every array for fixed (preset, seed, split).

Run as a script, it prints the digests of a tiny dataset of each preset (3 videos of 6 frames in chunks of 2, so a
chunk boundary falls inside the dataset); tests/test_dataset_reference.py compares today's code with the digests
recorded there.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile

import numpy as np
from tensordict import TensorDict

from kernels import PRESETS
from envs.datasets.format import KEYS
from envs.datasets.write import generate_dataset

CASES = (("simb", 7, "train"), ("simb-border", 3, "test"), ("simb-split", 11, "val"))
"""(preset, seed, split) of each reference dataset: every preset, every split."""


def dataset_digests(tmp: str) -> dict[str, dict[str, str]]:
    """'preset/seed/split' -> {key: sha256 of the array's dtype, shape and C-order bytes} for each case."""
    out = {}
    for name, seed, split in CASES:
        root = generate_dataset(f"{tmp}/{name}", PRESETS[name], name, split, videos=3, frames=6, seed=seed,
                                chunk_size=2, progress=False)
        data = TensorDict.load_memmap(root)
        digests = {}
        for key in KEYS:
            a = np.ascontiguousarray(data[key].numpy())
            digests[key] = hashlib.sha256(f"{a.dtype}:{a.shape}".encode() + a.tobytes()).hexdigest()
        out[f"{name}/{seed}/{split}"] = digests
    return out


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        json.dump(dataset_digests(tmp), sys.stdout, indent=1)
