#!/usr/bin/env bash
# The study's learning curve: random x circular against visual x circular, cpu-sweep protocol at longer
# schedules (one seed; evaluation as in cpu-sweep), each run committed when it finishes. The 400-step points are the
# E1 cells of the same seed (results/E1/default). Each run has its own full schedule (warm-up, cosine decay and the
# tau ramp all follow --steps), so a point is "trained for S steps", not an intermediate checkpoint of a longer run.
#
#   bash scripts/learning_curve.sh [STEPS...]          # default 1400 4000
#   CURVE_INPUTS=visual bash scripts/learning_curve.sh 1400   # one row only
#
# A run that has its results.json already is skipped: `simb train` on a finished run folder whose checkpoint is not
# kept (checkpoints are not in git) would train it again from step 0 and overwrite its committed results.
set -uo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/study_lib.sh
. scripts/study_lib.sh
OUT=${CURVE_OUT:-results/curve/default}
SEED=${CURVE_SEED:-0}
steps_list=${*:-1400 4000}
mkdir -p "$OUT/logs"
for steps in $steps_list; do
  for input in ${CURVE_INPUTS:-random visual}; do
    name="simb-$input-circular-p1-bias-steps$steps-s$SEED"
    if [ -f "$OUT/runs/$name/results.json" ]; then
      echo "$(date '+%F %T') $name: finished before, skipped" | tee -a "$OUT/logs/curve.log"
      continue
    fi
    start=$(date +%s)
    "${SIMB[@]}" train --protocol cpu-sweep --hourglass-input "$input" --padding-mode circular --steps "$steps" \
        --seed "$SEED" --threads 1 --data-root data --run-dir "$OUT/runs/$name" --eval --quiet >"$OUT/logs/$name.log" 2>&1
    rc=$?
    echo "$(date '+%F %T') $name: exit $rc, $(( $(date +%s) - start )) s" | tee -a "$OUT/logs/curve.log"
    commit "$OUT" "learning curve: $name (exit $rc, $(( $(date +%s) - start )) s)"
  done
done
