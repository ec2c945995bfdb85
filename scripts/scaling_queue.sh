#!/usr/bin/env bash
# Runs scaling-study points one at a time in the background and commits each finished point's files, so an
# interruption loses at most the run in progress (`simb scaling` resumes a killed run from its last checkpoint and
# skips finished ones). While a run trains, its checkpoint is copied every PARK_EVERY seconds to a name git does not
# ignore (study_lib.sh's start_parking), so a sitting that stops mid-run hands its checkpoint to the next one, whose
# queue resumes from it: points longer than one sitting still finish.
#
#   bash scripts/scaling_queue.sh AXIS:CELLS:SEEDS[:POINTS] ...
#   bash scripts/scaling_queue.sh samples:visual-circular,random-circular:0,1:1000,2000,4000,8000,16000
#   SCALING_PRESET=simb-border bash scripts/scaling_queue.sh samples:visual-zeros,fixed_random-zeros:0,1:1000,2000,4000,8000
#   bash scripts/scaling_queue.sh scenes:visual-zeros,random-circular:0 width:visual-zeros:0
#
# AXIS is samples, scenes or width; CELLS are `simb scaling --cells` names (<input>-<mode>), SEEDS run seeds, POINTS
# the axis's values (samples: budgets in steps; scenes: training videos or env; width: factors), in the order run:
# smallest first, so each point is done, and committed, before the next one's longer runs start. Without POINTS an
# axis runs its defaults (samples 1000..16000, scenes 100,1000,10000,env, width 0.5,1,2). Within a point every cell
# and seed runs before the next point, every cell of a seed before the next seed (the cells' comparison lands before
# a second seed does). The cpu-sweep protocol, one torch thread (the other core stays free), into
# results/scaling/<preset>-<axis>/ unless SCALING_OUT says otherwise; SCALING_PRESET (default simb),
# SCALING_BUDGET (the scenes and width axes' run length, default 4000), SCALING_RUNS (runs/ folders whose runs count as
# points, e.g. results/curve/default/runs), SCALING_FLAGS (more `simb scaling` flags, e.g. "--protocol paper
# --device cuda" for the paper-scale study on a GPU). Commits touch only the study directory (git commit -- PATH);
# SIMB_STUDY_NO_COMMIT=1 skips committing. SIMB_CODE=DIR runs another checkout's code (scripts/study_queue.sh); the
# reports are rebuilt with this checkout's code all the same. SCALING_PLAN=1 trains nothing: it prints, per item,
# `simb scaling --plan`'s count of the runs and steps left and the hours they would take.
set -uo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/study_lib.sh
. scripts/study_lib.sh
THREADS=${SCALING_THREADS:-1}
PRESET=${SCALING_PRESET:-simb}
REPORT_SCALING=("$PY" -m agents_free_training.cli scaling)

default_points() {
  case $1 in
    samples) echo 1000,2000,4000,8000,16000 ;;
    scenes) echo 100,1000,10000,env ;;
    width) echo 0.5,1,2 ;;
    *) echo "scaling_queue: axis '$1': not one of samples, scenes, width" >&2; return 2 ;;
  esac
}

snapshot_files() {  # snapshot_files OUT DIR: copy OUT's top-level files (report, summary, pictures) into DIR
  local f
  for f in "$1"/*; do [ -f "$f" ] && cp -p "$f" "$2/"; done
  return 0
}

restore_files() {  # restore_files OUT DIR: undo what a pass changed among OUT's top-level files since
  # snapshot_files: each changed one gets its copy back, one made since is removed (only the pass, a few seconds
  # long, can have written them: no two streams share a study folder)
  local f
  for f in "$1"/*; do
    [ -f "$f" ] || continue
    if [ -f "$2/${f##*/}" ]; then cmp -s "$f" "$2/${f##*/}" || cp -p "$2/${f##*/}" "$f"; else rm -f "$f"; fi
  done
  for f in "$2"/*; do [ -f "$f" ] && [ ! -e "$1/${f##*/}" ] && cp -p "$f" "$1/"; done
  return 0
}

for item in "$@"; do
  IFS=: read -r axis cells seeds points <<<"$item"
  if [ -z "${axis:-}" ] || [ -z "${cells:-}" ] || [ -z "${seeds:-}" ]; then
    echo "scaling_queue: item '$item': give AXIS:CELLS:SEEDS[:POINTS]" >&2
    exit 2
  fi
  points=${points:-$(default_points "$axis")} || exit 2
  out=${SCALING_OUT:-results/scaling/$PRESET-$axis}
  case $axis in
    samples) point_flag=--budgets; budget=() ;;
    scenes) point_flag=--scenes; budget=(--budget "${SCALING_BUDGET:-4000}") ;;
    *) point_flag=--widths; budget=(--budget "${SCALING_BUDGET:-4000}") ;;
  esac
  runs=()
  [ -n "${SCALING_RUNS:-}" ] && read -r -a runs <<<"--runs $SCALING_RUNS"
  if [ "${SCALING_PLAN:-0}" = 1 ]; then
    # shellcheck disable=SC2086
    plan=$("${REPORT_SCALING[@]}" --axis "$axis" --cells "$cells" --seeds "$seeds" "$point_flag" "$points" \
        "${budget[@]}" --preset "$PRESET" --out "$out" --protocol cpu-sweep --threads "$THREADS" --data-root data \
        "${runs[@]}" ${SCALING_FLAGS:-} --plan 2>&1) || { echo "$item: $plan" >&2; exit 2; }
    echo "$PRESET $item: $(tail -n 2 <<<"$plan" | tr '\n' ' ' | sed 's/ $//')"
    continue
  fi
  mkdir -p "$out/logs"
  for point in ${points//,/ }; do
    for seed in ${seeds//,/ }; do
      for cell in ${cells//,/ }; do
        log="$out/logs/$cell-$axis-$point-s$seed.log"  # appended to: a later pass keeps the training pass's log
        start=$(date +%s)
        had_log=$([ -f "$log" ] && stat -c %s "$log" || echo none)
        before=$(mktemp -d) && snapshot_files "$out" "$before"
        unpark_checkpoints "$out" 2>>"$log"
        start_parking "$out"
        # shellcheck disable=SC2086
        "${SIMB[@]}" scaling --axis "$axis" --cells "$cell" --seeds "$seed" "$point_flag" "$point" "${budget[@]}" \
            --preset "$PRESET" --out "$out" --protocol cpu-sweep --threads "$THREADS" --data-root data --quiet \
            "${runs[@]}" ${SCALING_FLAGS:-} >>"$log" 2>&1
        rc=$?
        stop_parking "$out"
        if [ "$rc" = 0 ] && [[ $(tail -n 1 "$log") =~ :\ 0\ trained,\ [0-9]+\ done\ before,\ 0\ running\ elsewhere,\ 0\ failed$ ]]; then
          # Finished in an earlier pass, nothing copied in: nothing changed, so the log is put back as it was and
          # there is no report to rebuild, no queue.log line and no commit (a later sitting skips its points in
          # seconds, without a commit per point of float noise from another CPU's report).
          if [ "$had_log" = none ]; then rm -f "$log"; else truncate -s "$had_log" "$log"; fi
          # simb (SIMB_CODE's, which may predate reports of the whole study) wrote the report of this one point
          # over the study's: put the study's back
          restore_files "$out" "$before"
          rm -rf "$before"
          echo "$(date '+%F %T') $axis $cell point $point seed $seed: done before"
          continue
        fi
        rm -rf "$before"
        # One point's call reports only what it ran: rebuild the whole study's report from every finished run.
        "${REPORT_SCALING[@]}" --axis "$axis" --out "$out" --report-only "${runs[@]}" >/dev/null 2>>"$log"
        line="exit $rc, $(( $(date +%s) - start )) s, $(tail -n 1 "$log")"
        echo "$(date '+%F %T') $axis $cell point $point seed $seed: $line" | tee -a "$out/logs/queue.log"
        commit "$out" "scaling $axis ($PRESET${SCALING_FLAGS:+, $SCALING_FLAGS}): $cell point $point seed $seed (exit $rc)"
      done
    done
  done
done
