"""Checks 1-3 of scripts/gpu_check.sh (kernel bytes, env rollout, training steps on the device), as functions the
script runs and the tests import; each prints one 'check NAME: ok|FAILED ...' line.

    python -m agents_free_training.gpu_check cuda|cpu    exit 1 when a check failed, 2 on a bad mode

cpu mode runs every check at tiny sizes, so the checks cannot rot on machines without a GPU.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from typing import Iterable

import torch

from envs import BilliardsEnv, PassivePolicy
from kernels import PRESETS, BilliardSim, split_stream
from kernels.videos import render_videos

from .errors import StudyError
from .run_config import resolve_config
from .run_dir import build_model
from .seeds import random_input_seed
from .trainer import make_optimizer, train_step

MODES = ("cuda", "cpu")


def differences(a: dict, b: dict) -> list[str]:
    """'key: n of m elements differ (max |diff| d)' for every key whose bytes differ."""
    out = []
    for k in a:
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype:
            out.append(f"{k}: {tuple(x.shape)} {x.dtype} against {tuple(y.shape)} {y.dtype}")
        elif not torch.equal(x.view(torch.uint8) if x.dtype == torch.bool else x, y):
            diff = (x.double() - y.double()).abs()
            out.append(f"{k}: {int((diff > 0).sum())} of {diff.numel()} elements differ (max |diff| {float(diff.max()):.3g})")
    return out


def _leaves(rollout) -> dict:
    """A TensorDict's leaves under 'a/b' names."""
    return {k if isinstance(k, str) else "/".join(k): v for k, v in rollout.items(True, True)}


class Checks:
    """The checks of one mode; `failed` names those that failed so far."""

    def __init__(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}: must be one of {', '.join(MODES)}")
        self.cuda = mode == "cuda"
        self.device = "cuda" if self.cuda else "cpu"
        self.failed: list[str] = []

    def say(self, *a) -> None:
        print(*a, flush=True)

    def verdict(self, name: str, problems: list[str], info: str = "") -> None:
        if problems:
            self.failed.append(name)
            self.say(f"check {name}: FAILED: {'; '.join(problems)}")
        else:
            self.say(f"check {name}: ok{': ' + info if info else ''}")

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def header(self) -> None:
        self.say(f"torch {torch.__version__}, device {torch.cuda.get_device_name(0) if self.cuda else 'cpu'}")

    # 1. kernels: the same bytes on CUDA as on the CPU -------------------------------------------------------------
    def _simulate(self, cfg, device, scenes, frames, one_pass=None, seed=7) -> dict:
        sim = BilliardSim(cfg, scenes, device=device, frames=frames, outputs=("pixels", "ball_mask"), one_pass=one_pass)
        sim.reset(seed, split_stream("test"), torch.arange(scenes))
        fb = sim.run()
        self.sync()
        out = {k: getattr(fb, k) for k in ("pixels", "boxes", "position", "velocity", "ball_mask")}
        out.update(env_mask=sim.env_mask, borders=sim.borders, bar_center=sim.bar_center,
                   state_position=sim.state_position, state_velocity=sim.state_velocity, failed=sim.failed_scenes())
        return {k: torch.as_tensor(v).detach().cpu().clone() for k, v in out.items()}

    def kernels(self, presets: Iterable[str] | None = None) -> None:
        scenes, frames = (48, 16) if self.cuda else (2, 3)
        for name in presets or PRESETS:
            cfg = PRESETS[name]
            t0 = time.perf_counter()
            try:
                ref = self._simulate(cfg, "cpu", scenes, frames)
                # On the CPU the second run takes the fill-then-render path every other device takes.
                got = self._simulate(cfg, self.device, scenes, frames, one_pass=None if self.cuda else False)
                problems = differences(ref, got)
                if len(ref["failed"]):
                    problems.append(f"{len(ref['failed'])} scene(s) could not be placed")
                B, T = (512, 40) if self.cuda else (2, 2)
                self._simulate(cfg, self.device, B, T)  # warm (kernels loaded, memory allocated)
                t1 = time.perf_counter()
                self._simulate(cfg, self.device, B, T)
                speed = B * T / (time.perf_counter() - t1)
                info = (f"{scenes} scenes x {frames} frames, {self.device} bytes == cpu bytes on every key; "
                        f"{speed:,.0f} scene-frames/s on {self.device} at {B} x {T} incl. copies "
                        f"({time.perf_counter() - t0:.1f} s)")
            except Exception as e:  # noqa: BLE001 - reported as a failed check, the others still run
                problems, info = [f"{type(e).__name__}: {e}"], ""
            self.verdict(f"kernels[{name}]", problems, info)

    # 2. env on the device -------------------------------------------------------------------------------------------
    def env(self) -> None:
        B, T = (256, 20) if self.cuda else (2, 3)

        def rollout(device):
            env = BilliardsEnv("simb", num_scenes=B, seed=0, max_steps=T, pixels=True, masks=True, device=device)
            r = env.rollout(T, policy=PassivePolicy(env), break_when_any_done=False)
            self.sync()
            return r

        dev = self.device
        try:
            t0 = time.perf_counter()
            r = rollout(dev)
            problems = []
            if tuple(r.batch_size) != (B, T):
                problems.append(f"rollout batch size {tuple(r.batch_size)}, expected {(B, T)}")
            leaves = _leaves(r)
            for k, v in leaves.items():
                if v.device.type != torch.device(dev).type:
                    problems.append(f"{k} on {v.device}, expected {dev}")
                if v.is_floating_point() and not torch.isfinite(v).all():
                    problems.append(f"{k} has non-finite values")
            cpu = _leaves(rollout("cpu"))
            same = [k for k in leaves if k in cpu and torch.equal(leaves[k].cpu(), cpu[k])]
            differ = differences({k: leaves[k].cpu() for k in leaves if k in cpu and k not in same}, cpu)
            t1 = time.perf_counter()
            rollout(dev)
            speed = B * T / (time.perf_counter() - t1)
            info = (f"rollout of {B} scenes x {T} steps on {dev}; {len(same)} of {len(leaves)} keys equal to the cpu "
                    f"rollout{' (differ: ' + '; '.join(differ) + ')' if differ else ''}; {speed:,.0f} frames/s on {dev} "
                    f"({time.perf_counter() - t0:.1f} s)")
            problems += [f"differs from the cpu rollout: {d}" for d in differ]
        except Exception as e:  # noqa: BLE001
            problems, info = [f"{type(e).__name__}: {e}"], ""
        self.verdict("env", problems, info)

    # 3. a training step on the device, fp32 and bf16 ----------------------------------------------------------------
    def train(self, precisions: Iterable[str] = ("fp32", "bf16")) -> None:
        dev = self.device
        steps, warmup = (10, 3) if self.cuda else (2, 1)
        with tempfile.TemporaryDirectory() as tmp:
            knobs = {"protocol": "cpu", "batch_size": 64, "t_pred": 20} if self.cuda else {"protocol": "tiny", "batch_size": 2}
            batch = None
            for precision in precisions:
                name = f"train[{precision}]"
                try:
                    cfg = resolve_config({**knobs, "device": dev, "precision": precision, "threads": 1, "data_root": tmp})
                except StudyError as e:
                    if self.cuda:
                        self.verdict(name, [str(e)])
                    else:
                        self.say(f"check {name}: skipped on this CPU ({e})")
                    continue
                try:
                    t0 = time.perf_counter()
                    if batch is None:
                        v = render_videos(PRESETS[cfg.preset], 0, "train", 0, cfg.batch_size, cfg.t_ref + cfg.t_pred)
                        batch = v["pixels"], v["boxes"]
                    model = build_model(cfg).to(dev).train()
                    model.reseed_random_input(random_input_seed(cfg.seed, "train"))
                    opt = make_optimizer(model, cfg)
                    before = [p.detach().clone() for p in model.parameters()]
                    losses, problems = [], []
                    for step in range(warmup + steps):
                        if step == warmup:
                            self.sync()
                            t1 = time.perf_counter()
                        rep = train_step(model, opt, cfg, step, *batch)
                        losses.append(rep.loss)
                        if not rep.stepped or rep.nonfinite_grad_params:
                            problems.append(f"step {step}: loss {rep.loss}, not stepped or non-finite gradients "
                                            f"{rep.nonfinite_grad_params[:3]}")
                            break
                    self.sync()
                    speed = steps * cfg.batch_size / (time.perf_counter() - t1) if not problems else 0.0
                    if not all(math.isfinite(x) for x in losses):
                        problems.append(f"non-finite loss: {losses}")
                    if all(torch.equal(a, b.detach()) for a, b in zip(before, model.parameters())):
                        problems.append("no weight changed")
                    info = (f"{len(losses)} steps of batch {cfg.batch_size} (t_pred {cfg.t_pred}) on {dev}, loss "
                            f"{losses[0]:.4g} -> {losses[-1]:.4g}; {speed:,.1f} samples/s over the last {steps} "
                            f"({time.perf_counter() - t0:.1f} s)")
                except Exception as e:  # noqa: BLE001
                    problems, info = [f"{type(e).__name__}: {e}"], ""
                self.verdict(name, problems, info)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] not in MODES:
        print(f"gpu_check: mode {' '.join(args) or '(none)'}: give one of {', '.join(MODES)}", file=sys.stderr)
        return 2
    checks = Checks(args[0])
    checks.header()
    checks.kernels()
    checks.env()
    checks.train()
    return 1 if checks.failed else 0


if __name__ == "__main__":
    sys.exit(main())
