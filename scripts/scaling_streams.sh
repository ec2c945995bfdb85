#!/usr/bin/env bash
# Starts the scaling study's runs (issue 34) as two background streams, one per core, each a scaling_queue.sh that
# commits every finished point; the same command continues them in a later sitting (finished points are skipped in
# seconds, a parked checkpoint is resumed). In the issue's order of priority:
#   stream 1: SimB, samples axis: visual x circular and random x circular to 16,000 steps, then visual x zeros,
#             random x zeros and fixed_random x circular to 8,000 (two seeds);
#   stream 2: SimB-Border, samples axis: visual x zeros and fixed_random x zeros to 8,000 steps (two seeds); then
#             SimB's distinct-scenes axis (100, 1,000, 10,000 videos and live scenes; visual x zeros and
#             random x circular) and width axis (0.5x, 1x, 2x; visual x zeros), seed 0, 4,000 steps.
#
#   bash scripts/scaling_streams.sh            # start both (a stream already running is left alone)
#   bash scripts/scaling_streams.sh --dry-run  # print each stream's queue commands, start nothing
#   bash scripts/scaling_streams.sh --plan     # each queue item's runs and steps left, and the hours they would take
#
# Training runs the code pinned in .scaling-code (SCALING_CODE_COMMIT, made as a git worktree when missing), so every
# point of a curve is trained by one code. Each stream's output goes to <git dir>/scaling-streams/stream<N>.out, out
# of the work tree; the points' own logs are committed under results/scaling/*/logs.
set -uo pipefail
cd "$(dirname "$0")/.."
SCALING_CODE_COMMIT=${SCALING_CODE_COMMIT:-197f5bb}
DRY=0 PLAN=0
case "${1:-}" in
  "") ;;
  --dry-run) DRY=1 ;;
  --plan) PLAN=1 ;;
  *) echo "scaling_streams: '$1': the options are --dry-run and --plan" >&2; exit 2 ;;
esac

# curve/by-ball-4000: curve/default's 4,000-step seed-0 runs evaluated again with P1 by ball class (the same numbers)
SIMB_RUNS="results/curve/default/runs results/curve/s1/runs results/E1/default/runs results/curve/by-ball-4000/runs"
# a stream's queue calls, one per line: PRESET|SCALING_RUNS|ITEM ...
STREAM1=("simb|$SIMB_RUNS|samples:visual-circular,random-circular:0,1:2000,4000,8000,16000"
         # visual x zeros at 4,000 steps, seed 0, is also the scenes axis's 1,000-video point (stream 2): whichever
         # stream gets there first trains it, and the other copies it in
         "simb|$SIMB_RUNS results/scaling/simb-scenes/runs|samples:visual-zeros,random-zeros,fixed_random-circular:0,1:1000,2000,4000,8000")
STREAM2=("simb-border|results/E4/default/runs|samples:visual-zeros,fixed_random-zeros:0,1:1000,2000,4000,8000"
         "simb|$SIMB_RUNS results/scaling/simb-samples/runs|scenes:visual-zeros,random-circular:0"
         # width's 1x point is the scenes axis's 1,000-video visual x zeros run: copied in, not trained twice
         "simb|$SIMB_RUNS results/scaling/simb-samples/runs results/scaling/simb-scenes/runs|width:visual-zeros:0")

queue_lines() {  # queue_lines CALL...: the shell commands a stream runs, one a line
  local call preset runs items
  for call in "$@"; do
    IFS='|' read -r preset runs items <<<"$call"
    echo "SCALING_PRESET=$preset SCALING_RUNS=\"$runs\" SIMB_CODE=.scaling-code bash scripts/scaling_queue.sh $items"
  done
}

if [ "$DRY" = 1 ]; then
  echo "# stream 1"; queue_lines "${STREAM1[@]}"
  echo "# stream 2"; queue_lines "${STREAM2[@]}"
  exit 0
fi
make_given_runs() {  # a study's runs/ folder given to a queue before that study has run a point: made empty, as
  # `simb scaling --runs` refuses a folder that does not exist
  local call runs dir
  for call in "${STREAM1[@]}" "${STREAM2[@]}"; do
    IFS='|' read -r _ runs _ <<<"$call"
    for dir in $runs; do
      case $dir in results/scaling/*) mkdir -p "$dir" ;; esac
    done
  done
}
if [ "$PLAN" = 1 ]; then  # with this checkout's code: the plan is the same with the pinned one
  make_given_runs
  echo "# stream 1"; SCALING_PLAN=1 bash -c "$(queue_lines "${STREAM1[@]}" | sed 's/ SIMB_CODE=[^ ]*//')" || exit
  echo "# stream 2"; SCALING_PLAN=1 bash -c "$(queue_lines "${STREAM2[@]}" | sed 's/ SIMB_CODE=[^ ]*//')" || exit
  exit 0
fi

if [ ! -d .scaling-code ]; then
  git worktree prune
  git worktree add -q --detach .scaling-code "$SCALING_CODE_COMMIT" ||
    { echo "scaling_streams: could not check out $SCALING_CODE_COMMIT into .scaling-code" >&2; exit 1; }
fi
# Every point of a curve is trained by one code: a .scaling-code left at another commit would quietly mix two.
want=$(git rev-parse -q --verify "$SCALING_CODE_COMMIT^{commit}") have=$(git -C .scaling-code rev-parse -q --verify HEAD)
if [ -z "$want" ] || [ "$want" != "$have" ]; then
  echo "scaling_streams: .scaling-code is at ${have:-no commit}, not SCALING_CODE_COMMIT=$SCALING_CODE_COMMIT" \
       "(${want:-not a commit here}): check it out there (git -C .scaling-code checkout --detach $SCALING_CODE_COMMIT)" >&2
  exit 1
fi
logs="$(git rev-parse --git-common-dir)/scaling-streams"
mkdir -p "$logs"
make_given_runs

start_stream() {  # start_stream N CALL...: the stream's queue calls one after another, in the background, unless
  # stream N already runs (its lock is held for as long as it does)
  local n=$1; shift
  local lock="$logs/stream$n.lock" lines
  if ! flock -n "$lock" true; then
    echo "scaling_streams: stream $n is already running: left alone"
    return 0
  fi
  lines=$(queue_lines "$@")
  # The subshell holds the lock for as long as the stream runs; its output goes to the stream's log, so a caller
  # reading this script's output is not held open by it. The queues get the lock's descriptor closed.
  (
    flock -n 9 || exit 0  # another start took it since the check above
    bash -c "$lines" 9>&-
  ) 9>"$lock" </dev/null >>"$logs/stream$n.out" 2>&1 &
  echo "scaling_streams: stream $n started (output: $logs/stream$n.out)"
}

# A queue started by hand (not by this script, so holding no stream's lock) would run beside a new stream and take
# the next points out of order: refused while one runs, unless every stream is already running.
streams_running=0
for n in 1 2; do flock -n "$logs/stream$n.lock" true || streams_running=$((streams_running + 1)); done
hand=""
for pid in $(pgrep -f "scaling_queue\.sh"); do  # this checkout's queues only: each runs in its root
  [ "$(readlink "/proc/$pid/cwd" 2>/dev/null)" = "$(pwd -P)" ] && hand+="$pid "
done
if [ "$streams_running" = 0 ] && [ -n "$hand" ]; then
  echo "scaling_streams: scaling_queue.sh runs already, started otherwise (pids $hand): let it finish or stop it" \
       "between points, then start the streams" >&2
  exit 1
fi
start_stream 1 "${STREAM1[@]}"
start_stream 2 "${STREAM2[@]}"
