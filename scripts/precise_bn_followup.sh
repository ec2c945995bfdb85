#!/usr/bin/env bash
# The precise-BatchNorm follow-up: evaluates finished study runs again with BatchNorm statistics
# recomputed from N training batches, in a copy of each run, so the study's own results.json stays as trained.
#
#   SIMB_CODE=.study-code bash scripts/precise_bn_followup.sh E1 results/E1/default results/E1/precise-bn \
#       50 simb-ones-zeros-p1-bias-batch-cpu-sweep-s0 ...       # EXPERIMENT SRC DST BATCHES RUN... (names under SRC/runs)
#
# BATCHES 0 keeps the running statistics: the copy is evaluated again as trained, by this checkout's evaluator when
# SIMB_CODE is unset (e.g. for P1 by ball class, which the pinned study code does not compute).
#
# Each copy (config, metrics, checkpoint) goes to DST/runs/<run>; its results.json is what `simb eval --precise-bn-
# batches N` writes there; DST/report.md (EXPERIMENT's tables, these runs only) is rebuilt from every evaluated
# copy. A copy already evaluated with N batches is skipped, so a killed follow-up resumes. Commits touch only DST
# (as study_queue.sh does).
set -uo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/study_lib.sh
. scripts/study_lib.sh
if [ $# -lt 5 ]; then
  echo "usage: $0 EXPERIMENT SRC_STUDY DST_STUDY BATCHES RUN..." >&2; exit 2
fi
exp=$1 src=$2 dst=$3 batches=$4; shift 4
case $batches in ''|*[!0-9]*) echo "BATCHES=$batches: must be an integer >= 0 (0: the running statistics)" >&2; exit 2;; esac
# what the log line and the commit message call this evaluation
if [ "$batches" = 0 ]; then what="evaluated again, running statistics" label="evaluated again"
else what="precise BN ($batches batches)" label="precise-BN follow-up"; fi
mkdir -p "$dst/runs" "$dst/logs"
for run in "$@"; do
  from="$src/runs/$run" to="$dst/runs/$run"
  if [ ! -f "$from/checkpoint.pt" ] || [ ! -f "$from/results.json" ]; then
    echo "$from: not a finished run (no checkpoint.pt or results.json); skipped" | tee -a "$dst/logs/followup.log" >&2
    continue
  fi
  # The path goes in as an argument, not into the code: a directory name with a quote cannot break the check.
  if [ -f "$to/results.json" ] && "${PYX[@]}" -c 'import json, sys
sys.exit(json.load(open(sys.argv[1]))["eval"].get("precise_bn_batches") != int(sys.argv[2]))' \
      "$to/results.json" "$batches" 2>/dev/null; then
    continue  # evaluated before with these batches
  fi
  mkdir -p "$to"
  cp "$from/config.json" "$from/metrics.jsonl" "$to/"
  cp "$from/checkpoint.pt" "$to/checkpoint.pt.part" && mv "$to/checkpoint.pt.part" "$to/checkpoint.pt"
  start=$(date +%s)
  "${SIMB[@]}" eval "$to" --precise-bn-batches "$batches" --quiet >>"$dst/logs/$run.log" 2>&1
  rc=$?
  "${REPORT[@]}" --experiment "$exp" --out "$dst" --report-only >/dev/null 2>>"$dst/logs/$run.log"
  echo "$(date '+%F %T') $run: $what exit $rc, $(( $(date +%s) - start )) s" | tee -a "$dst/logs/followup.log"
  commit "$dst" "$label: $run ($batches batches, exit $rc)"
done
