#!/usr/bin/env bash
# Runs study cells one by one in the background and commits each finished cell's files, so an interruption loses at
# most the cell in progress (`simb study` resumes a killed cell from its last checkpoint and skips finished ones; its
# checkpoint is parked under a name git does not ignore, so the next sitting resumes it too: study_lib.sh).
#
#   bash scripts/study_queue.sh E1:0 E2:0 E1:1 ...        # EXPERIMENT:SEED items, run in this order
#   STUDY_FLAGS="--norm-numerics exact" STUDY_OUT=results/E1/exact bash scripts/study_queue.sh E1:0
#
# Each item runs every cell of the experiment at that seed with the cpu-sweep protocol, one torch thread (the other
# core stays free for other work), into results/<EXPERIMENT>/default/ unless STUDY_OUT says otherwise.
# STUDY_CELLS limits the cells (names as in the report). Commits touch only the study directory (git commit --
# PATH), so other work in the same checkout is left alone; SIMB_STUDY_NO_COMMIT=1 skips committing.
# SIMB_CODE=DIR runs the code of another checkout (e.g. `git worktree add --detach DIR COMMIT`), so a long study
# keeps one code version (each run's config.json records that commit) while this checkout is being edited; the
# reports are rebuilt with this checkout's code all the same (study_lib.sh's REPORT).
set -uo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/study_lib.sh
. scripts/study_lib.sh
THREADS=${STUDY_THREADS:-1}

cell_finished() {  # cell_finished OUT CELL SEED: whether the cell's run at that seed has its results.json (a study
  # folder holds one variant of each cell, so its name and seed decide)
  local found=("$1"/runs/"$2"-*-s"$3"/results.json)
  [ -f "${found[0]}" ]
}

for item in "$@"; do
  exp=${item%%:*}; seed=${item##*:}
  out=${STUDY_OUT:-results/${exp}/default}
  mkdir -p "$out/logs"
  if [ -n "${STUDY_CELLS:-}" ]; then cells=$STUDY_CELLS; else
    cells=$("${PYX[@]}" -c "from agents_free_training.study import experiment_cells; print(' '.join(c.name for c in experiment_cells('$exp')))")
  fi
  for cell in $cells; do
    log="$out/logs/$cell-s$seed.log"  # appended to: a later pass over a finished cell must not erase its training pass
    # A cell another stream (or an earlier pass) finished: skip it without starting Python, which costs ~30 s a cell
    # (imports, then the report rebuilt).
    if cell_finished "$out" "$cell" "$seed"; then
      echo "$(date '+%F %T') $exp $cell seed $seed: finished before, skipped" >>"$out/logs/queue.log"
      continue
    fi
    start=$(date +%s)
    unpark_checkpoints "$out" 2>>"$log"
    start_parking "$out"
    # shellcheck disable=SC2086
    "${SIMB[@]}" study --experiment "$exp" --cells "$cell" --seeds "$seed" --out "$out" --protocol cpu-sweep \
        --threads "$THREADS" --data-root data --quiet ${STUDY_FLAGS:-} >>"$log" 2>&1
    rc=$?
    stop_parking "$out"
    # A --cells run reports only its own cell: rebuild the experiment's whole report from every finished run.
    "${REPORT[@]}" --experiment "$exp" --out "$out" --report-only >/dev/null 2>>"$log"
    # Exit 0 is not proof the cell trained: `simb study` also exits 0 when another process holds the cell's run
    # ("running elsewhere"); only its results.json says it finished.
    if cell_finished "$out" "$cell" "$seed"; then outcome=finished; else outcome="no results yet (running elsewhere, or see ${log#"$out"/})"; fi
    line="exit $rc, $(( $(date +%s) - start )) s, $outcome"
    echo "$(date '+%F %T') $exp $cell seed $seed: $line" | tee -a "$out/logs/queue.log"
    commit "$out" "study $exp${STUDY_FLAGS:+ ($STUDY_FLAGS)}: $cell seed $seed ($line)"
  done
  commit "$out" "study $exp${STUDY_FLAGS:+ ($STUDY_FLAGS)}: pass over seed $seed done"  # the skipped cells' queue lines
done
