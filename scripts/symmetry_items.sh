#!/usr/bin/env bash
# Prints every VARIANT:EXPERIMENT:SEED:CELL item of the symmetry-breaking runs (scripts/symmetry_queue.sh) for the
# seeds given, in the order they are best run: the controls, then E1 and E2 at shift 0.01 under exact numerics,
# padding scope backbone, shift 0.1, and E1 under native numerics with the shift. Finished cells are skipped by the
# queue, so the whole list can be given again after any interruption:
#
#   SIMB_CODE=.study-code bash scripts/symmetry_queue.sh $(bash scripts/symmetry_items.sh 0 1)
set -euo pipefail
[ $# -ge 1 ] || { echo "symmetry_items: give the seeds, e.g. 0 1" >&2; exit 2; }
constant_row() {  # constant_row VARIANT EXPERIMENT SEED BIAS [SKIP_ZEROS_ZEROS]
  for input in zeros ones; do
    for mode in zeros reflect replicate circular; do
      # at padding scope backbone, zeros x zeros builds the hourglass-scope network: its run is the same one
      [ "${5:-}" = skip ] && [ "$input-$mode" = zeros-zeros ] && continue
      echo "$1:$2:$3:simb-$input-$mode-p1-$4"
    done
  done
}
for seed in "$@"; do
  case $seed in ''|*[!0-9]*) echo "symmetry_items: seed '$seed': must be a whole number >= 0" >&2; exit 2 ;; esac
  echo "native-shift-1e-2:E1:$seed:simb-visual-zeros-p1-bias native-shift-1e-2:E1:$seed:simb-fixed_random-circular-p1-bias"
  constant_row exact-shift-1e-2 E1 "$seed" bias
  constant_row exact-shift-1e-2 E2 "$seed" nobias
  constant_row backbone-exact-shift-1e-2 E1 "$seed" bias skip
  constant_row exact-shift-1e-1 E1 "$seed" bias
  constant_row native-shift-1e-2 E1 "$seed" bias
done | tr '\n' ' '
echo
