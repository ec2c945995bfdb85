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
"$PY" -m agents_free_training.gpu_check "$MODE"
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
