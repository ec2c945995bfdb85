"""The bit-identity reference of a tiny run: sha256 of its checkpoint's tensors and of its evaluation's numbers.

Run as a script, it prints the digests of a 4-step tiny run (warm-up and cosine steps, a resume at step 2, precise
BatchNorm in the evaluation); tests/test_bit_reference.py compares today's code with the digests recorded there.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile

import torch

from agents_free_training.evaluate import evaluate_run
from agents_free_training.run_config import resolve_config
from agents_free_training.trainer import Trainer

EVAL_KEYS = ("P1", "P2", "S1", "S2", "P1_constant", "P2_constant", "P1_by_ball", "windows", "precise_bn_layers")
"""The evaluation's numbers that the digest covers (times and paths vary from run to run)."""


def tensor_digest(tree) -> str:
    """sha256 over a state dict's tensors (names, dtypes, shapes and bytes) and plain values, in key order."""
    h = hashlib.sha256()

    def walk(prefix: str, v) -> None:
        if isinstance(v, dict):
            for k in sorted(v, key=str):
                walk(f"{prefix}.{k}", v[k])
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)
        elif isinstance(v, torch.Tensor):
            t = v.detach().cpu().reshape(-1).clone()  # [numel], stride 1: its bytes in C order
            h.update(f"{prefix}:{v.dtype}:{tuple(v.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            h.update(f"{prefix}={v!r}".encode())

    walk("", tree)
    return h.hexdigest()


def recorded_for_this_cpu(table: dict, how_to_record: str):
    """table's entry for torch's CPU capability (torch picks its kernels by instruction set, so a digest is of one
    level); skips the calling test, saying how to record one, where this level has none."""
    import pytest

    level = torch.backends.cpu.get_cpu_capability()
    if level not in table:
        pytest.skip(f"no digest recorded for torch's CPU capability {level!r} (have {', '.join(table)}): record one "
                    f"by {how_to_record}")
    return table[level]


def tiny_run_digests(tmp: str) -> dict[str, str]:
    """A 4-step tiny run (warm-up 2: steps 0-1 warm up, 2-3 decay) killed in step 2 and resumed from its step-2
    checkpoint, then evaluated with 2 precise-BatchNorm batches: digests of the checkpoint and the evaluation."""
    import agents_free_training.trainer as train_mod

    cfg = resolve_config({"protocol": "tiny", "data_root": f"{tmp}/data", "threads": 1, "steps": 4,
                          "warmup_steps": 2, "checkpoint_every": 2, "log_every": 1, "precise_bn_batches": 2,
                          "data_workers": 0})
    run = f"{tmp}/run"
    real, calls = train_mod.prediction_loss, {"n": 0}

    def dies_in_step_2(*a):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a)

    train_mod.prediction_loss = dies_in_step_2
    try:
        Trainer(cfg, run, progress=False).run()
    except KeyboardInterrupt:
        pass
    finally:
        train_mod.prediction_loss = real
    assert torch.load(f"{run}/checkpoint.pt", weights_only=False)["step"] == 2
    Trainer(cfg, run, progress=False).run()
    ckpt = torch.load(f"{run}/checkpoint.pt", weights_only=False)
    results = evaluate_run(run, progress=False)
    return {"model": tensor_digest(ckpt["model"]), "optimizer": tensor_digest(ckpt["optimizer"]["state"]),
            "eval": hashlib.sha256(json.dumps({k: results[k] for k in EVAL_KEYS}, sort_keys=True).encode()).hexdigest(),
            "P1": repr(results["P1"])}

if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        json.dump(tiny_run_digests(tmp), sys.stdout, indent=1)
        print()
