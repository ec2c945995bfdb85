#!/usr/bin/env bash
# Issue 10's precision check: cpu-sweep cells visual+zeros and fixed_random+circular, fp32 and bf16, seeds 0 and 1,
# one after another (fp32/bf16 pairs first, so a cut-short series still compares like with like).
# CODE is a clean clone of the repository at the commit under test (the shared working tree changes under us);
# config.json records that commit. Each finished run's config.json, metrics.jsonl and results.json are committed
# here; checkpoints stay out of git.
#   usage: run_all.sh CODE_DIR
set -u
CODE=$(cd "$1" && pwd)
REPO=$(cd "$(dirname "$0")/../.." && pwd)
OUT=$REPO/results/precision-cpu-sweep
DATA=$REPO/data/issue10-precision
. "$REPO/.venv/bin/activate"
# Threads that sleep at OpenMP barriers instead of spinning: on this shared 2-core machine spinning torch threads
# made a 2-thread step 3-10x slower than 1 thread (bench notes in issue 10); the arithmetic is the same either way.
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
# Torch threads per run. oneDNN's bf16 convolution backward waits at a spinning barrier of its own (not OpenMP's):
# with 2 threads on this shared machine one bf16 step took 13.6 s of convolution backward instead of ~0.25 s, so the
# runs after the first use 1 thread (the first, fp32 visual+zeros seed 0, ran with 2). Threads change only the
# order of sums, not what is learned.
THREADS=${THREADS:-1}
cd "$CODE"
for seed in 0 1; do
  for cell in "visual zeros" "fixed_random circular"; do
    set -- $cell
    for prec in fp32 bf16; do
      name=$(python -c "from agents_free_training.run_config import resolve_config as r; from agents_free_training.run_dir import run_name
print(run_name(r({'protocol': 'cpu-sweep', 'seed': $seed, 'model': {'hourglass_input': '$1', 'padding_mode': '$2'}})))")
      dir=$OUT/runs/$prec/$name
      if [ -f "$dir/results.json" ]; then continue; fi
      t0=$(date +%s)
      python -m agents_free_training.cli train --protocol cpu-sweep --hourglass-input "$1" --padding-mode "$2" \
        --precision "$prec" --seed "$seed" --threads "$THREADS" --data-root "$DATA" --run-dir "$dir" --quiet > "$OUT/$prec-$name.log" 2>&1
      rc=$?
      t1=$(date +%s)
      printf '%s\t%s\t%s\t%s\t%s\n' "$prec/$name" "$rc" "$((t1 - t0))" "$(date -Is -d @$t0)" "$(cat /proc/loadavg)" >> "$OUT/wall_times.tsv"
      files=""
      for f in "$dir/config.json" "$dir/metrics.jsonl" "$dir/results.json" "$OUT/wall_times.tsv" "$OUT/$prec-$name.log"; do
        [ -e "$f" ] && files="$files ${f#$REPO/}"
      done
      ( cd "$REPO"
        for try in $(seq 60); do
          [ -e .git/index.lock ] && { sleep 5; continue; }
          git add $files && git commit -q -m "precision-cpu-sweep: $prec/$name (exit $rc, $((t1 - t0)) s wall)" -- $files && break
          sleep 5
        done )
    done
  done
done
