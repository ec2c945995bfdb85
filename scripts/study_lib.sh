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
  for run in "$1"/runs/*/; do
    # a run folder has its config.json from its first step; a folder of runs (runs/bf16/<run>) is not one
    [ -f "$run/config.json" ] && [ ! -f "$run/results.json" ] || continue
    run=$(basename "$run")
    printf '%s\n' ":(exclude)$1/runs/$run" ":(exclude)$1/jobs/$run"
  done
}

commit() {  # commit PATH MESSAGE: PATH's finished work (unfinished runs left out); retried while another git process
  # holds the index
  portable_logs "$1"
  [ "${SIMB_STUDY_NO_COMMIT:-0}" = 1 ] && return 0
  local spec
  for _ in 1 2 3 4 5 6 7 8 9 10; do
    mapfile -t spec < <(unfinished "$1")
    spec=("$1" "${spec[@]}")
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
    cp "$tree/head/$readme" "$readme" && cp "$tree/head/$fig" "$fig"
    if ! git diff --quiet -- "$readme" "$fig"; then
      git commit -q -m "results/README.md regenerated after: $1" -- "$readme" "$fig" >/dev/null 2>&1 ||
        echo "study: could not commit the regenerated $readme (left uncommitted)" >&2
    fi
  else
    echo "study: could not regenerate $readme: $(tail -n 1 "$tree/err" 2>/dev/null)" >&2
  fi
  [ -n "${tree:-}" ] && { git worktree remove --force "$tree/head" >/dev/null 2>&1; rm -rf "$tree"; }
  exec {fd}>&-
}
