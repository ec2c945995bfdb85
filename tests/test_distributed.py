"""One run on K processes (gloo, CPU): the global batch's BatchNorm, exact resume, a refusing rank 0, bad --nproc.

The K-process runs fork ranks from this process (torchrun's environment variables, env:// rendezvous) and call
`simb train` in each, so no rank pays for importing torch again; the kill test runs the real `simb train --nproc 2`.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import torch

from agents_free_training import distributed
from agents_free_training.batches import StepBatches, ensure_dataset
from agents_free_training.cli import main
from agents_free_training.objective import lr_at
from agents_free_training.run_config import resolve_config
from agents_free_training.run_dir import build_model
from envs.dir_lock import DirLock

SMALL = dict(stem_channels=8, hourglass_planes=8, hourglass_depth=2, feature_channels=8, state_channels=8)


def flags(model: dict) -> list[str]:
    return [x for k, v in model.items() for x in ("--" + k.replace("_", "-"), str(v))]


SMALL_MODEL = flags(SMALL)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("data"))
    ensure_dataset(resolve_config({"protocol": "tiny", "data_root": root}), "train", progress=False)
    return root


def train_args(data_root, run_dir, *extra) -> list[str]:
    return ["train", "--protocol", "tiny", "--data-root", data_root, "--run-dir", str(run_dir), "--threads", "1",
            "--quiet", "--no-eval", "--log-every", "1", *SMALL_MODEL, *map(str, extra)]


def _rank(rank: int, size: int, port: int, argv: list[str]) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(size), LOCAL_WORLD_SIZE=str(size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    sys.exit(main(argv))


def fork_ranks(argv: list[str], size: int = 2, timeout: float = 240) -> list[int]:
    """Run `simb <argv>` as ranks 0..size-1 of one run (forked, as torchrun's workers would see it); exit codes."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [multiprocessing.get_context("fork").Process(target=_rank, args=(r, size, port, argv)) for r in range(size)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout)
    for p in procs:
        if p.is_alive():
            p.kill()
    return [p.exitcode for p in procs]


def checkpoint(run_dir) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)


def losses(run_dir) -> list[float]:
    return [json.loads(line)["loss"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------------------------------
def test_the_shards_of_a_step_are_the_single_process_batch_in_order(data_root):
    cfg = resolve_config({"protocol": "tiny", "data_root": data_root, "batch_size": 8, "data_workers": 0})
    root = ensure_dataset(cfg, "train", progress=False)
    whole = list(StepBatches(cfg, root, 3))
    parts = [list(StepBatches(cfg, root, 3, shard=(r, 4))) for r in range(4)]
    for k, (step, pixels, boxes) in enumerate(whole):
        assert [p[k][0] for p in parts] == [step] * 4
        assert torch.equal(torch.cat([p[k][1] for p in parts]), pixels)  # flips included
        assert torch.equal(torch.cat([p[k][2] for p in parts]), boxes)


VARIANTS = {
    "batch-native-visual": {},
    "batch-exact-random": {"norm_numerics": "exact", "hourglass_input": "random"},
    "group-native-visual": {"norm": "group"},
}


def differences(one: dict, two: dict, init: dict) -> tuple[float, float, float]:
    """(running statistics: max |a - b| / max |a| over buffers, parameters: max |a - b|, and |a - b| / |a - init|
    over all parameters); every other entry (counters, fixed maps, the random stream) must be equal."""
    stats_rel, param_max, moved, apart = 0.0, 0.0, 0.0, 0.0
    for k in one:
        a, b = one[k], two[k]
        if not isinstance(a, torch.Tensor):  # the random maps' generator: at the same stream position
            assert a["seed"] == b["seed"] and torch.equal(a["state"], b["state"]), k
        elif not a.is_floating_point() or k.endswith("fixed_input"):
            assert torch.equal(a, b), k
        elif "running_" in k:
            stats_rel = max(stats_rel, ((a - b).abs().max() / a.abs().max()).item())
        else:
            param_max = max(param_max, (a - b).abs().max().item())
            moved += (a - init[k]).double().square().sum().item()
            apart += (a - b).double().square().sum().item()
    return stats_rel, param_max, (apart / moved) ** 0.5


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_two_ranks_of_batch_8_train_like_one_process_of_batch_16(variant, tmp_path, data_root):
    """2 x 8 against 1 x 16 for 2 steps: the same losses, running statistics and parameters, up to float rounding.

    Step 1 starts from the same weights, so its loss differs only by summation order (float32, ~1e-7 relative).
    After that, parameters differ by what Adam makes of rounding noise: an entry whose gradient is noise (a conv
    bias right before a BatchNorm has zero gradient in exact arithmetic) moves by +-lr per step in any
    implementation, so elementwise only |d| <= 2 sum_t lr_t holds. Overall the parameters agree to 1e-2 of how far
    they moved, and the running statistics to 1e-4, except for BatchNorm on visual input, whose near-constant
    background channels amplify rounding: there the two-rank run must stay within twice what one process changes
    by when only its norms' rounding changes (native -> exact numerics, same mathematics).
    """
    model = {**SMALL, **VARIANTS[variant]}
    extra = ["--steps", 2, "--warmup-steps", 0, "--batch-size", 16, "--data-workers", 0]
    assert main(train_args(data_root, tmp_path / "one", *extra, *flags(VARIANTS[variant]))) == 0
    assert fork_ranks(train_args(data_root, tmp_path / "two", *extra, *flags(VARIANTS[variant]))) == [0, 0]
    cfg = resolve_config({"protocol": "tiny", "steps": 2, "warmup_steps": 0, "model": model})
    init = build_model(cfg).state_dict()
    one, two = checkpoint(tmp_path / "one")["model"], checkpoint(tmp_path / "two")["model"]
    assert one.keys() == two.keys()
    stats_rel, param_max, rel_norm = differences(one, two, init)
    la, lb = losses(tmp_path / "one"), losses(tmp_path / "two")
    assert len(la) == len(lb) == 2
    loss_rel = [abs(x - y) / x for x, y in zip(la, lb)]
    lr_sum = sum(lr_at(cfg, s) for s in range(2))
    print(f"{variant}: loss rel diff {loss_rel[0]:.2g}, {loss_rel[1]:.2g}; running stats max rel {stats_rel:.2g}; "
          f"params max abs {param_max:.2g} (2 sum lr = {2 * lr_sum:.2g}), |d| / |moved| {rel_norm:.2g}")
    assert loss_rel[0] <= 1e-6 and loss_rel[1] <= 1e-4, (la, lb)
    assert param_max <= 2 * lr_sum
    if variant != "batch-native-visual":
        assert stats_rel <= 1e-4 and rel_norm <= 1e-2
        return
    assert main(train_args(data_root, tmp_path / "exact", *extra, "--norm-numerics", "exact")) == 0
    floor_stats, _, floor_norm = differences(one, checkpoint(tmp_path / "exact")["model"], init)
    print(f"{variant}: one process, native -> exact numerics: running stats {floor_stats:.2g}, "
          f"|d| / |moved| {floor_norm:.2g}")
    assert stats_rel <= 2 * floor_stats and rel_norm <= 2 * floor_norm


def test_a_killed_two_process_run_resumes_to_the_same_parameters(tmp_path, data_root):
    """`simb train --nproc 2`, its whole process group SIGKILLed after a checkpoint, resumed by the same command,
    ends bit-identical to an uninterrupted 2-process run (same sharding, same reduction order)."""
    extra = ["--steps", 12, "--checkpoint-every", 3, "--batch-size", 8, "--hourglass-input", "random"]
    assert fork_ranks(train_args(data_root, tmp_path / "full", *extra)) == [0, 0]
    cmd = [sys.executable, "-m", "agents_free_training.cli", *train_args(data_root, tmp_path / "part", *extra),
           "--nproc", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    ckpt = tmp_path / "part" / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline and not ckpt.exists() and p.poll() is None:
        time.sleep(0.05)
    holder = json.loads((tmp_path / "part" / ".simb.lock").read_text())["pid"]
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    while time.time() < deadline:  # rank 0 (in a session of its own) dies with its launcher
        try:
            os.kill(holder, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    step = checkpoint(tmp_path / "part")["step"]
    assert 3 <= step < 12, step
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "12 steps" in r.stdout
    a, b = checkpoint(tmp_path / "full")["model"], checkpoint(tmp_path / "part")["model"]
    for k in a:
        same = torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else torch.equal(a[k]["state"], b[k]["state"])
        assert same, k
    assert [json.loads(x)["step"] for x in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()] == \
        list(range(1, 13))
    meta = json.loads((tmp_path / "part" / "config.json").read_text())
    assert meta["processes"] == 2 and meta["resumes"][0]["step"] == step and meta["resumes"][0]["processes"] == 2


def test_a_refusing_rank_0_stops_every_rank_with_its_status(tmp_path, data_root, capfd):
    run = tmp_path / "run"
    run.mkdir()
    with DirLock(run, "training"):
        codes = fork_ranks(train_args(data_root, run, "--steps", 2), timeout=120)
    assert codes == [2, 2]
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("simb train: error: ") and "in use by another simb process" in err[0]
    assert not (run / "config.json").exists()


@pytest.mark.parametrize("flags, message", [
    (["--nproc", "0"], "simb train: error: --nproc 0: must be an integer >= 1"),
    (["--nproc", "-2"], "simb train: error: --nproc -2: must be an integer >= 1"),
    (["--nproc", "3", "--batch-size", "16"],
     "simb train: error: --nproc 3: must divide the batch size 16 (each process takes batch/nproc windows of every "
     "step); allowed: 1, 2, 4, 8, 16"),
    (["--nproc", "2", "--device", "cuda:1"],
     "simb train: error: --device 'cuda:1': with nproc=2 process r uses cuda:LOCAL_RANK; give cuda"),
    (["--nproc", "2", "--device", "cuda"] if not torch.cuda.is_available() else ["--nproc", "999", "--batch-size", "999", "--device", "cuda"],
     None),
])
def test_bad_nproc_values_get_one_line_and_exit_2(flags, message, tmp_path, data_root, capsys):
    code = main(train_args(data_root, tmp_path / "run", *flags))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    if message is None:
        assert "GPUs for device cuda (one per process), this machine has" in err
    else:
        assert err == message + "\n"
    assert not (tmp_path / "run").exists()


def test_bad_torchrun_environments_are_refused_before_joining(tmp_path, data_root, capsys, monkeypatch):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert main(train_args(data_root, tmp_path / "run", "--batch-size", "16")) == 2
    assert capsys.readouterr().err == ("simb train: error: WORLD_SIZE=3: must divide the batch size 16 (each process "
                                       "takes batch/WORLD_SIZE windows of every step); allowed: 1, 2, 4, 8, 16\n")
    assert main(train_args(data_root, tmp_path / "run", "--nproc", "2")) == 2
    assert "--nproc 2: this process was started by torchrun with WORLD_SIZE=3" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_bf16_is_refused_on_several_processes():
    cfg = resolve_config({"protocol": "tiny"})
    cfg.precision = "bf16"  # whatever this CPU supports: the synchronized norms are fp32 only
    with pytest.raises(distributed.StudyError, match=r"^precision='bf16': nproc=2 trains in fp32 only"):
        distributed.check_processes(cfg, 2)
    assert distributed.check_processes(cfg, 1) == 1
