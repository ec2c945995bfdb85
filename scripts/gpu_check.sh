#!/usr/bin/env bash
# The checks that need a GPU, in one run (under 10 minutes on one H100):
#   1. kernels: every preset's CUDA output (pixels, boxes, position, velocity, masks, borders, bar, float64 state)
#      byte for byte against the CPU's, a few scenes and frames each, and the simulator's speed on CUDA;
#   2. env: a BilliardsEnv rollout on CUDA (shapes, device, finite values), compared with the same rollout on the CPU;
#   3. training: train_step on CUDA in fp32 and bf16 (finite losses, weights updated, samples/s);
#   4. benchmarks: each of benchmarks/*.py at its small (--quick) size, their figures printed.
# Prints a summary last and exits 0 when every check passed, 1 when one failed, 3 on a machine without CUDA (after
# running nothing heavy), 2 on a bad argument. With $OUT set, everything printed is also written to $OUT/gpu_check.log.
#
#   scripts/gpu_check.sh                 on a CUDA machine
#   scripts/gpu_check.sh --cpu           the same checks on the CPU at tiny sizes (the second run is the one-pass
#                                        CPU renderer against the fill-then-render path CUDA takes); tests run this
#   scripts/gpu_check.sh --bench=a,b     only these benchmarks (generate, env, train, norm, cell; "none" for none)
#   scripts/gpu_check.sh --fetch-wheels  here, with internet: download into .whl/ the wheels a device machine lacks
#
# Python: $GPU_CHECK_PYTHON if set; else .venv when it has every package (and CUDA, on a CUDA run); else, where .whl/
# holds wheels (a device machine has no internet: fetch them first, carry .whl), a fresh venv in $GPU_CHECK_VENV
# (default /tmp/simb-gpu-check-venv) that sees the machine's own torch and takes the rest from .whl/; else
# scripts/setup.sh (internet) builds .venv from zero.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

MODE=cuda
BENCH=generate,env,train,norm,cell
FETCH=0
for arg in "$@"; do
  case $arg in
    --cpu) MODE=cpu ;;
    --bench=*) BENCH=${arg#--bench=} ;;
    --fetch-wheels) FETCH=1 ;;
    -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu_check: unknown argument '$arg'; allowed: --cpu, --bench=LIST, --fetch-wheels, --help" >&2; exit 2 ;;
  esac
done
[ "$BENCH" = none ] && BENCH=
for b in ${BENCH//,/ }; do
  if [ ! -f "benchmarks/bench_$b.py" ]; then
    echo "gpu_check: --bench='$BENCH': no benchmark '$b'; allowed: generate, env, train, norm, cell, none" >&2
    exit 2
  fi
done

# --- wheels for a machine without internet (run here) ------------------------------------------------------------
if [ "$FETCH" = 1 ]; then
  # The device image has Python 3.12 and its own CUDA torch; these are what simb needs beside it (torchrl's and
  # tensordict's own needs included), at the versions requirements.lock pins where it pins them.
  pin() { grep -E "^$1==" requirements.lock || echo "$1==$2"; }
  wheels=${GPU_CHECK_WHEELS:-"$(pin warp-lang 1.19.0) $(pin tensordict 0.15.7) $(pin torchrl 0.15.0) pyvers==0.2.3 hoptorch==0.1.4"}
  mkdir -p .whl
  grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >>.git/info/exclude
  py=python3; [ -x .venv/bin/python ] && py=.venv/bin/python
  # shellcheck disable=SC2086
  "$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any -d .whl $wheels || exit 1
  echo "gpu_check: wheels in .whl/ ($(du -sh .whl | cut -f1)): $(cd .whl && ls | tr '\n' ' ')"
  echo "gpu_check: carry .whl to the device machine and run scripts/gpu_check.sh there"
  if [ "$(du -sm .whl | cut -f1)" -gt 64 ]; then
    # warp-lang's wheel alone is ~149 MB (its warp.so ~299 MB): more than a transfer limited to 64 MiB can carry.
    echo "gpu_check: note: .whl/ is over 64 MiB; where the tree that travels to the GPU machine is limited to that, warp-lang must reach it another way"
  fi
  exit 0
fi

# --- log ---------------------------------------------------------------------------------------------------------
if [ -n "${OUT:-}" ]; then
  mkdir -p "$OUT" || { echo "gpu_check: OUT='$OUT': cannot create it" >&2; exit 2; }
  LOG=$OUT/gpu_check.log
  : >"$LOG"
  exec 3>&1 4>&2 > >(tee -a "$LOG") 2>&1
  tee_pid=$!
  # At exit, close the pipe into tee and wait for it, so the last lines reach the terminal before the script ends.
  trap 'exec 1>&3 2>&4; wait "$tee_pid" 2>/dev/null' EXIT
fi
t_start=$(date +%s)
elapsed() { echo "$(( $(date +%s) - t_start )) s"; }

# --- a GPU at all? (nothing heavy before this) -------------------------------------------------------------------
if [ "$MODE" = cuda ]; then
  if ! { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L 2>/dev/null | grep -q '^GPU'; } \
     && ! ls /dev/nvidia[0-9]* >/dev/null 2>&1; then
    echo "gpu_check: no CUDA GPU on this machine (nvidia-smi lists none, no /dev/nvidia*); nothing was run (--cpu runs the same checks on the CPU at tiny sizes)"
    exit 3
  fi
  echo "gpu_check: $(nvidia-smi -L 2>/dev/null | head -1 || echo 'a CUDA device')"
fi
echo "gpu_check: mode $MODE, benchmarks: ${BENCH:-none}${LOG:+, log $LOG}; $(uname -m), $(nproc) CPUs"

# --- python ------------------------------------------------------------------------------------------------------
NEEDS='import torch, warp, tensordict, torchrl, numpy, tqdm, matplotlib, PIL'
[ "$MODE" = cuda ] && NEEDS="$NEEDS; assert torch.cuda.is_available(), 'torch sees no CUDA device'"
works() { "$1" -c "$NEEDS" >/dev/null 2>&1; }
PY=
if [ -n "${GPU_CHECK_PYTHON:-}" ]; then
  PY=$GPU_CHECK_PYTHON
elif [ -x .venv/bin/python ] && works .venv/bin/python; then
  PY=.venv/bin/python
elif ls .whl/*.whl >/dev/null 2>&1; then
  VENV=${GPU_CHECK_VENV:-/tmp/simb-gpu-check-venv}
  base=${PYTHON:-python3}
  echo "gpu_check: setting up $VENV from $($base --version 2>&1) and .whl/ ($(ls .whl/*.whl | wc -l) wheels)"
  rm -rf "$VENV"
  "$base" -m venv "$VENV" || { echo "gpu_check: cannot create a venv with $base"; exit 1; }
  # The machine's own packages (its CUDA torch above all) stay visible, after the venv's own.
  site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  "$base" -c 'import site, sys; print("\n".join(p for p in site.getsitepackages() + [site.getusersitepackages()]))' >"$site/machine-packages.pth"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-index --no-deps --no-compile .whl/*.whl \
    || { echo "gpu_check: installing the wheels of .whl/ failed"; exit 1; }
  PY=$VENV/bin/python
else
  echo "gpu_check: no usable .venv and no .whl/: scripts/setup.sh builds .venv (needs internet)"
  scripts/setup.sh || { echo "gpu_check: scripts/setup.sh failed; on a machine without internet carry the wheels of --fetch-wheels"; exit 1; }
  PY=.venv/bin/python
fi
if ! out=$("$PY" -c "$NEEDS" 2>&1); then
  echo "gpu_check: $PY cannot run the checks: $(echo "$out" | tail -1)"
  exit 1
fi
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( $(nproc) < 8 ? $(nproc) : 8 ))}
echo "gpu_check: python $("$PY" -c 'import sys, torch, warp, tensordict, torchrl; print(sys.version.split()[0], "torch", torch.__version__, "warp", warp.config.version, "tensordict", tensordict.__version__, "torchrl", torchrl.__version__)' 2>/dev/null) ($(elapsed))"

failed=()

# --- checks 1-3 --------------------------------------------------------------------------------------------------
"$PY" - "$MODE" <<'PYEOF'
"""Checks 1-3 of scripts/gpu_check.sh; prints 'check NAME: ok|FAILED ...' lines, exits 1 when one failed."""
import math
import sys
import tempfile
import time

import torch

MODE = sys.argv[1]
DEV = "cuda" if MODE == "cuda" else "cpu"
CUDA = MODE == "cuda"
failed = []


def say(*a):
    print(*a, flush=True)


def verdict(name, problems, info=""):
    if problems:
        failed.append(name)
        say(f"check {name}: FAILED: {'; '.join(problems)}")
    else:
        say(f"check {name}: ok{': ' + info if info else ''}")


def sync():
    if CUDA:
        torch.cuda.synchronize()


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


say(f"torch {torch.__version__}, device {torch.cuda.get_device_name(0) if CUDA else 'cpu'}")

# 1. kernels: the same bytes on CUDA as on the CPU -------------------------------------------------------------------
from kernels import PRESETS, BilliardSim, split_stream  # noqa: E402

SCENES, FRAMES = (48, 16) if CUDA else (2, 3)


def simulate(cfg, device, scenes, frames, one_pass=None, seed=7):
    sim = BilliardSim(cfg, scenes, device=device, frames=frames, outputs=("pixels", "ball_mask"), one_pass=one_pass)
    sim.reset(seed, split_stream("test"), torch.arange(scenes))
    fb = sim.run()
    sync()
    out = {k: getattr(fb, k) for k in ("pixels", "boxes", "position", "velocity", "ball_mask")}
    out.update(env_mask=sim.env_mask, borders=sim.borders, bar_center=sim.bar_center,
               state_position=sim.state_position, state_velocity=sim.state_velocity, failed=sim.failed_scenes())
    return {k: torch.as_tensor(v).detach().cpu().clone() for k, v in out.items()}


for name, cfg in PRESETS.items():
    t0 = time.perf_counter()
    try:
        ref = simulate(cfg, "cpu", SCENES, FRAMES)
        # On the CPU the second run takes the fill-then-render path every other device takes.
        got = simulate(cfg, DEV, SCENES, FRAMES, one_pass=None if CUDA else False)
        problems = differences(ref, got)
        if len(ref["failed"]):
            problems.append(f"{len(ref['failed'])} scene(s) could not be placed")
        B, T = (512, 40) if CUDA else (2, 2)
        simulate(cfg, DEV, B, T)  # warm (kernels loaded, memory allocated)
        t1 = time.perf_counter()
        simulate(cfg, DEV, B, T)
        speed = B * T / (time.perf_counter() - t1)
        info = (f"{SCENES} scenes x {FRAMES} frames, {DEV} bytes == cpu bytes on every key; {speed:,.0f} scene-frames/s "
                f"on {DEV} at {B} x {T} incl. copies ({time.perf_counter() - t0:.1f} s)")
    except Exception as e:  # noqa: BLE001 - reported as a failed check, the others still run
        problems, info = [f"{type(e).__name__}: {e}"], ""
    verdict(f"kernels[{name}]", problems, info)

# 2. env on the device -----------------------------------------------------------------------------------------------
from envs import BilliardsEnv, PassivePolicy  # noqa: E402

B, T = (256, 20) if CUDA else (2, 3)


def rollout(device):
    env = BilliardsEnv("simb", num_scenes=B, seed=0, max_steps=T, pixels=True, masks=True, device=device)
    r = env.rollout(T, policy=PassivePolicy(env), break_when_any_done=False)
    sync()
    return r


try:
    t0 = time.perf_counter()
    r = rollout(DEV)
    problems = []
    if tuple(r.batch_size) != (B, T):
        problems.append(f"rollout batch size {tuple(r.batch_size)}, expected {(B, T)}")
    leaves = {k if isinstance(k, str) else "/".join(k): v for k, v in r.items(True, True)}
    for k, v in leaves.items():
        if v.device.type != torch.device(DEV).type:
            problems.append(f"{k} on {v.device}, expected {DEV}")
        if v.is_floating_point() and not torch.isfinite(v).all():
            problems.append(f"{k} has non-finite values")
    cpu = {k if isinstance(k, str) else "/".join(k): v for k, v in rollout("cpu").items(True, True)}
    same = [k for k in leaves if k in cpu and torch.equal(leaves[k].cpu(), cpu[k])]
    differ = differences({k: leaves[k].cpu() for k in leaves if k in cpu and k not in same}, cpu)
    t1 = time.perf_counter()
    rollout(DEV)
    speed = B * T / (time.perf_counter() - t1)
    info = (f"rollout of {B} scenes x {T} steps on {DEV}; {len(same)} of {len(leaves)} keys equal to the cpu rollout"
            f"{' (differ: ' + '; '.join(differ) + ')' if differ else ''}; {speed:,.0f} frames/s on {DEV} "
            f"({time.perf_counter() - t0:.1f} s)")
    problems += [f"differs from the cpu rollout: {d}" for d in differ]
except Exception as e:  # noqa: BLE001
    problems, info = [f"{type(e).__name__}: {e}"], ""
verdict("env", problems, info)

# 3. a training step on the device, fp32 and bf16 ----------------------------------------------------------------
from agents_free_training.errors import StudyError  # noqa: E402
from agents_free_training.run_config import resolve_config  # noqa: E402
from agents_free_training.run_dir import build_model  # noqa: E402
from agents_free_training.seeds import random_input_seed  # noqa: E402
from agents_free_training.trainer import make_optimizer, train_step  # noqa: E402
from kernels.generate import render_videos  # noqa: E402

STEPS, WARMUP = (10, 3) if CUDA else (2, 1)
with tempfile.TemporaryDirectory() as tmp:
    knobs = {"protocol": "cpu", "batch_size": 64, "t_pred": 20} if CUDA else {"protocol": "tiny", "batch_size": 2}
    batch = None
    for precision in ("fp32", "bf16"):
        name = f"train[{precision}]"
        try:
            cfg = resolve_config({**knobs, "device": DEV, "precision": precision, "threads": 1, "data_root": tmp})
        except StudyError as e:
            if CUDA:
                verdict(name, [str(e)])
            else:
                say(f"check {name}: skipped on this CPU ({e})")
            continue
        try:
            t0 = time.perf_counter()
            if batch is None:
                v = render_videos(PRESETS[cfg.preset], 0, "train", 0, cfg.batch_size, cfg.t_ref + cfg.t_pred)
                batch = v["pixels"], v["boxes"]
            model = build_model(cfg).to(DEV).train()
            model.reseed_random_input(random_input_seed(cfg.seed, "train"))
            opt = make_optimizer(model, cfg)
            before = [p.detach().clone() for p in model.parameters()]
            losses, problems = [], []
            for step in range(WARMUP + STEPS):
                if step == WARMUP:
                    sync()
                    t1 = time.perf_counter()
                rep = train_step(model, opt, cfg, step, *batch)
                losses.append(rep.loss)
                if not rep.stepped or rep.nonfinite_grad_params:
                    problems.append(f"step {step}: loss {rep.loss}, not stepped or non-finite gradients {rep.nonfinite_grad_params[:3]}")
                    break
            sync()
            speed = STEPS * cfg.batch_size / (time.perf_counter() - t1) if not problems else 0.0
            if not all(math.isfinite(x) for x in losses):
                problems.append(f"non-finite loss: {losses}")
            if all(torch.equal(a, b.detach()) for a, b in zip(before, model.parameters())):
                problems.append("no weight changed")
            info = (f"{len(losses)} steps of batch {cfg.batch_size} (t_pred {cfg.t_pred}) on {DEV}, loss {losses[0]:.4g} "
                    f"-> {losses[-1]:.4g}; {speed:,.1f} samples/s over the last {STEPS} ({time.perf_counter() - t0:.1f} s)")
        except Exception as e:  # noqa: BLE001
            problems, info = [f"{type(e).__name__}: {e}"], ""
        verdict(name, problems, info)

sys.exit(1 if failed else 0)
PYEOF
[ $? = 0 ] || failed+=("kernels/env/train (see the FAILED lines above)")
echo "gpu_check: checks 1-3 done ($(elapsed))"

# --- 4. benchmarks ----------------------------------------------------------------------------------------------
bench_flags() {  # small sizes: --quick on a GPU machine, tinier still with --cpu
  case $MODE:$1 in
    cuda:norm) echo "--steps 4 --warmup 1" ;;
    cuda:*) echo "--quick" ;;
    cpu:generate) echo "--scenes 4 --frames 3 --repeats 1 --ref-scenes 1 --ref-frames 2 --no-workers" ;;
    cpu:env) echo "--scenes 2 --steps 3 --repeats 1 --no-collector" ;;
    cpu:norm) echo "--steps 1 --warmup 0 --batch 2 --threads 1" ;;
    cpu:train) echo "--quick --threads 1" ;;
    cpu:cell) echo "--quick --threads 1" ;;
  esac
}
for b in ${BENCH//,/ }; do
  flags=$(bench_flags "$b")
  echo "--- benchmark $b ($flags)"
  # shellcheck disable=SC2086
  timeout "${GPU_CHECK_BENCH_TIMEOUT:-240}" "$PY" "benchmarks/bench_$b.py" $flags
  rc=$?
  if [ $rc = 0 ]; then
    echo "check bench[$b]: ok ($(elapsed))"
  else
    echo "check bench[$b]: FAILED (exit $rc$([ $rc = 124 ] && echo ', over its time limit'))"
    failed+=("bench[$b]")
  fi
done

# --- summary -----------------------------------------------------------------------------------------------------
if [ ${#failed[@]} = 0 ]; then
  echo "gpu_check: all checks passed in $MODE mode ($(elapsed))"
  exit 0
fi
echo "gpu_check: FAILED: ${failed[*]} ($(elapsed))"
exit 1
