#!/usr/bin/env bash
# The controlled symmetry-breaking runs: constant-input cells trained with the backbone norms' initial shift set
# (--norm-shift-init), one cell at a time through study_queue.sh (so each finished cell is committed as it finishes),
# and for every variant the precise-BatchNorm evaluation beside the running one: a constant map's running variance is
# ~0, so eval-mode BatchNorm with running statistics can blow a trained model up, under exact numerics and native alike
# (E1/precise-bn is the same reading of the native runs without the shift).
#
#   SIMB_CODE=.study-code bash scripts/symmetry_queue.sh VARIANT:EXPERIMENT:SEED:CELL ...
#
# VARIANT is one of the names below; results go to results/<EXPERIMENT>/<VARIANT>/ and
# results/<EXPERIMENT>/<VARIANT>-precise-bn/ (50 training batches, scripts/precise_bn_followup.sh).
set -uo pipefail
cd "$(dirname "$0")/.."

variant_flags() {  # variant_flags VARIANT: the study flags of a variant
  case $1 in
    exact-shift-1e-2) echo "--norm-numerics exact --norm-shift-init 0.01" ;;
    exact-shift-1e-1) echo "--norm-numerics exact --norm-shift-init 0.1" ;;
    backbone-exact-shift-1e-2) echo "--norm-numerics exact --norm-shift-init 0.01 --padding-scope backbone" ;;
    native-shift-1e-2) echo "--norm-shift-init 0.01" ;;
    *) return 1 ;;
  esac
}

for item in "$@"; do
  IFS=: read -r variant exp seed cell <<<"$item"
  if ! flags=$(variant_flags "$variant") || [ -z "$cell" ]; then
    echo "symmetry_queue: item '$item': needs VARIANT:EXPERIMENT:SEED:CELL with VARIANT one of exact-shift-1e-2, exact-shift-1e-1, backbone-exact-shift-1e-2, native-shift-1e-2" >&2
    exit 2
  fi
  out=results/$exp/$variant
  STUDY_FLAGS=$flags STUDY_OUT=$out STUDY_CELLS=$cell bash scripts/study_queue.sh "$exp:$seed"
  for run in "$out"/runs/"$cell"-*-s"$seed"; do
    [ -f "$run/results.json" ] && bash scripts/precise_bn_followup.sh "$exp" "$out" "$out-precise-bn" 50 "$(basename "$run")"
  done
done
