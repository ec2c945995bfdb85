#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment in .venv with the pinned packages; idempotent.
# Quiet: one line per step; pip's own output goes to .venv/setup.log and is shown in full only when a step fails.
#   bash scripts/setup.sh             the core packages (requirements.lock)
#   bash scripts/setup.sh --cluster   also the optional cluster extra, Ray (requirements-cluster.lock; tests use it)
#   bash scripts/setup.sh --rpin      also the optional rpin extra, h5py and hickle (requirements-rpin.lock), for
#                                     `simb export --format rpin`
#   bash scripts/setup.sh --tensorboard   also TensorBoard (requirements-tensorboard.lock), for `--logger tensorboard`
set -euo pipefail
cluster=0
rpin=0
tensorboard=0
for arg in "$@"; do
  case $arg in
    --cluster) cluster=1 ;;
    --rpin) rpin=1 ;;
    --tensorboard) tensorboard=1 ;;
    *) echo "setup: unknown argument '$arg' (allowed: --cluster, --rpin, --tensorboard)" >&2; exit 2 ;;
  esac
done
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' 2>/dev/null; then
  for cand in python3.11 /root/.pyenv/versions/3.11*/bin/python3; do
    if command -v "$cand" >/dev/null 2>&1; then PY=$cand; break; fi
  done
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version)"
  "$PY" -m venv .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate
log=.venv/setup.log
step() {  # step "what" command...: run quietly, show the log in full if it fails
  local what=$1; shift
  if ! "$@" >"$log" 2>&1; then
    echo "setup: $what failed; its output:" >&2
    cat "$log" >&2
    exit 1
  fi
}
stamp=.venv/.simb-requirements
if [ ! -f "$stamp" ] || ! cmp -s requirements.lock "$stamp"; then
  echo "setup: installing pinned packages (torch and torchvision come from this machine's disk; log in $log)"
  step "installing pinned packages" python -m pip install -q --disable-pip-version-check -r requirements.lock
  cp requirements.lock "$stamp"
fi
install_extra() {  # install_extra NAME WHAT [pip args...]: the extra's lock file, once per change of that file
  local lock=requirements-$1.lock stamp=.venv/.simb-requirements-$1
  if [ ! -f "$stamp" ] || ! cmp -s "$lock" "$stamp"; then
    echo "setup: installing the $1 extra ($2; log in $log)"
    step "installing the $1 extra" python -m pip install -q --disable-pip-version-check -r "$lock" "${@:3}"
    cp "$lock" "$stamp"
  fi
}
[ "$cluster" = 1 ] && install_extra cluster "Ray, about 80 MB download, 250 MB installed"
# -c: an extra must not move a pinned core package (numpy above all).
[ "$rpin" = 1 ] && install_extra rpin "h5py, hickle" -c requirements.lock
[ "$tensorboard" = 1 ] && install_extra tensorboard "TensorBoard, about 55 MB installed" -c requirements.lock
step "installing simb (editable)" python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
echo "setup: .venv ready"
