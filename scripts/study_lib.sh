# Sourced by study_queue.sh and learning_curve.sh: how they run simb (this checkout, or the pinned SIMB_CODE one)
# and how they commit a results folder. Not meant to be run on its own.
PY=${PY:-.venv/bin/python}
PYX=("$PY")
if [ -n "${SIMB_CODE:-}" ]; then
  # -P: `python -m` would otherwise put this checkout first on sys.path, ahead of the pinned one.
  export PYTHONPATH=$(cd "$SIMB_CODE" && pwd)${PYTHONPATH:+:$PYTHONPATH}
  PYX=("$PY" -P)
fi
SIMB=("${PYX[@]}" -m agents_free_training.cli)
# Reports are a view of the finished runs, not part of training them: always this checkout's code, even when SIMB_CODE
# pins the training code (a pinned 7a612f6 crashes writing a report with two overflowed seeds of one cell, and an
# older report misses newer tables). `python -m` puts the current directory, this checkout, ahead of PYTHONPATH.
REPORT=("$PY" -m agents_free_training.cli study)

portable_logs() {  # portable_logs DIR: cut this checkout's absolute prefix from DIR's logs (warnings name source
  # files by absolute path), and write the Python installation's (a traceback through the standard library names
  # it) as <python>, so committed results name no machine (tests/test_results_portable.py)
  local base
  base=$("${PYX[@]}" -c 'import sys; print(sys.base_prefix)' 2>/dev/null)
  find "$1" -name '*.log' -type f -exec sed -i -e "s#$PWD/##g" ${base:+-e "s#$base/#<python>/#g"} {} + 2>/dev/null || true
}

unfinished() {  # unfinished DIR: exclude-pathspecs for the runs/ and jobs/ folders of DIR's runs with no results.json
  # yet: another stream may be training them right now, and a commit must not hold half a run
  local run
  while IFS= read -r run; do
    run=$(basename "$run")
    printf '%s\n' ":(exclude)$1/runs/$run" ":(exclude)$1/jobs/$run"
  done < <(unfinished_runs "$1")
}

# An unfinished run's checkpoint.pt is ignored by git, so a sitting that stops mid-run hands the next one (a fresh work
# tree, carrying over only files git does not ignore) a run with no checkpoint, to train again from step 0: a point
# longer than a sitting would never finish. The queues keep a copy of it under a name git does not ignore
# (checkpoint.parked.pt), refreshed every PARK_EVERY seconds (default 300) while a run trains; the next sitting's queue
# puts it back before training. commit() never takes one, and a finished run's copy is removed.
PARKED=checkpoint.parked.pt

unfinished_runs() {  # unfinished_runs DIR: DIR's run folders that have started (config.json) and not finished
  local run
  for run in "$1"/runs/*/; do
    # a run folder has its config.json from its first step; a folder of runs (runs/bf16/<run>) is not one
    [ -f "$run/config.json" ] && [ ! -f "$run/results.json" ] && printf '%s\n' "${run%/}"
  done
  return 0
}

park_checkpoints() {  # park_checkpoints DIR: copy each unfinished run's checkpoint.pt to $PARKED where it is newer.
  # The trainer replaces checkpoint.pt by a rename, so the copy reads one whole checkpoint; the copy is itself written
  # to an ignored temporary name and renamed, so a stop mid-copy leaves the last whole parked copy.
  local run
  while IFS= read -r run; do
    [ -f "$run/checkpoint.pt" ] && [ "$run/checkpoint.pt" -nt "$run/$PARKED" ] || continue
    # the temporary name is this shell's own: two queues on one study folder park the same runs
    # a copy that fails (a full disk) leaves no partial file behind
    cp -p "$run/checkpoint.pt" "$run/.$PARKED.$BASHPID.tmp" && mv -f "$run/.$PARKED.$BASHPID.tmp" "$run/$PARKED" ||
      rm -f "$run/.$PARKED.$BASHPID.tmp"
  done < <(unfinished_runs "$1")
}

unpark_checkpoints() {  # unpark_checkpoints DIR: give each unfinished run without a checkpoint.pt its parked copy back,
  # and drop the parked copies of runs that have finished
  local run
  while IFS= read -r run; do
    [ -f "$run/$PARKED" ] && [ ! -f "$run/checkpoint.pt" ] || continue
    if cp -p "$run/$PARKED" "$run/.checkpoint.pt.$BASHPID.tmp" && mv -f "$run/.checkpoint.pt.$BASHPID.tmp" "$run/checkpoint.pt"; then
      echo "study: $run: resumes from its parked checkpoint" >&2
    else
      rm -f "$run/.checkpoint.pt.$BASHPID.tmp"
    fi
  done < <(unfinished_runs "$1")
  for run in "$1"/runs/*/; do
    [ -f "$run/results.json" ] && rm -f "$run/$PARKED"
  done
  return 0
}

start_parking() {  # start_parking DIR: park DIR's checkpoints every PARK_EVERY seconds in the background; the loop's
  # pid goes to PARKING_PID (stop_parking ends it)
  # $$ is the queue's shell: a queue killed outright does not leave the loop behind. Its output goes nowhere: a
  # sleep left running would otherwise hold the queue's stdout open after the queue ended (a caller reading it waits)
  ( while sleep "${PARK_EVERY:-300}" && kill -0 $$ 2>/dev/null; do park_checkpoints "$1"; done ) </dev/null >/dev/null 2>&1 &
  PARKING_PID=$!
}

stop_parking() {  # stop_parking DIR: end the parking loop, park once more (a run stopped on error keeps its last
  # checkpoint), and drop finished runs' copies
  # its sleep first (a killed sleep ends the loop), then the loop
  [ -n "${PARKING_PID:-}" ] && { pkill -P "$PARKING_PID" 2>/dev/null; kill "$PARKING_PID" 2>/dev/null; wait "$PARKING_PID" 2>/dev/null; }
  PARKING_PID=
  park_checkpoints "$1"
  unpark_checkpoints "$1"
}

commit() {  # commit PATH MESSAGE: PATH's finished work (unfinished runs left out); retried while another git process
  # holds the index
  portable_logs "$1"
  [ "${SIMB_STUDY_NO_COMMIT:-0}" = 1 ] && return 0
  local spec
  for _ in 1 2 3 4 5 6 7 8 9 10; do
    mapfile -t spec < <(unfinished "$1")
    spec=("$1" "${spec[@]}" ":(exclude,glob)$1/**/$PARKED")
    # a commit with nothing to commit prints the whole `git status` on stdout: silenced, as the check below decides
    if git add -- "${spec[@]}" 2>/dev/null && git commit -q -m "$2" -- "${spec[@]}" >/dev/null 2>&1; then
      refresh_findings "$2"
      return 0
    fi
    git diff --cached --quiet -- "${spec[@]}" && git diff --quiet -- "${spec[@]}" &&
      [ -z "$(git ls-files -o --exclude-standard -- "${spec[@]}")" ] && return 0
    sleep 5
  done
  echo "study: could not commit $1 (left uncommitted)" >&2
}

refresh_findings() {  # refresh_findings WHAT: after a results commit, rebuild results/README.md's generated tables and
  # index and its overview figure from the committed results alone (a checkout of HEAD, so exactly what a fresh
  # clone's tests check), and commit them if they changed. A results commit without it leaves a head whose
  # test_findings fails. Left alone while README.md or the figure has uncommitted changes: someone is writing its prose,
  # and they regenerate it when they commit. Serialised across streams (flock), so the last refresh sees the last commit.
  local readme=results/README.md fig=results/study_overview.png tree fd
  [ -f "$readme" ] || return 0
  exec {fd}>"$(git rev-parse --git-common-dir)/simb-findings.lock" || return 0
  flock "$fd" || { exec {fd}>&-; return 0; }
  if ! git diff --quiet HEAD -- "$readme" "$fig" 2>/dev/null; then
    echo "study: $readme has uncommitted changes: its tables were not regenerated (run python -m agents_free_training.findings)" >&2
  elif tree=$(mktemp -d) && git worktree add -q --detach "$tree/head" HEAD >/dev/null 2>&1 &&
      "$PY" -m agents_free_training.findings --root "$tree/head/results" >/dev/null 2>"$tree/err"; then
    # Checked again just before the copy: a hand edit saved while the tables were being rebuilt (a few seconds) was
    # overwritten by the copy of HEAD's text.
    if ! git diff --quiet HEAD -- "$readme" "$fig" 2>/dev/null; then
      echo "study: $readme was edited while its tables were rebuilt: left as it is (run python -m agents_free_training.findings)" >&2
    elif cp "$tree/head/$readme" "$readme" && cp "$tree/head/$fig" "$fig" && ! git diff --quiet -- "$readme" "$fig"; then
      git commit -q -m "results/README.md regenerated after: $1" -- "$readme" "$fig" >/dev/null 2>&1 ||
        echo "study: could not commit the regenerated $readme (left uncommitted)" >&2
    fi
  else
    echo "study: could not regenerate $readme: $(tail -n 1 "$tree/err" 2>/dev/null)" >&2
  fi
  [ -n "${tree:-}" ] && { git worktree remove --force "$tree/head" >/dev/null 2>&1; rm -rf "$tree"; }
  exec {fd}>&-
}
