#!/usr/bin/env bash
# Commit the small result files of every finished trial of an experiment directory inside the
# repository (a trial is finished once its result.json exists; its checkpoints, TensorBoard
# logs and Ray's files are ignored by .gitignore), with the experiment's result files and the
# reference policies' evaluations, so that a grid that runs for hours loses at most its trials
# in flight. A trial whose lock is held (being trained, or evaluated at more team sizes by a
# later experiment: its result.json is then from before) is left for a later pass, and the
# others' locks are held until they are committed, so that a commit never holds half of a
# trial's files; the experiment's result files are also committed alone when they have changed
# since.
#
# --in-flight (one pass, at the end of a session): also the trials still training, each with its
# last checkpoint without the replay (`ehcama checkpoint`: run/portable.pt, a few MiB), so that the
# same experiment command continues them on another machine, from that checkpoint with a refilled
# replay (not an exact resume; train.log and eval.json say so). Their logs are copied as they
# are: a row cut short while it was written is dropped at the resume, as are the rows after the
# checkpoint. Runs `ehcama` from the PATH, or the command in $EHCAMA (`python -m ehcama.cli`).
# Usage: scripts/commit_trials.sh DIR [--loop SECONDS | --in-flight]
set -uo pipefail  # no -e: one failed git call (a busy index) must not end the loop
usage="usage: scripts/commit_trials.sh DIR [--loop SECONDS | --in-flight]"
[[ $# -eq 1 || ($# -eq 3 && $2 == --loop) || ($# -eq 2 && $2 == --in-flight) ]] || { echo "$usage" >&2; exit 2; }
inflight=0
[[ ${2:-} == --in-flight ]] && inflight=1 && set -- "$1"
every=${3:-0}
[[ $every =~ ^[0-9]+$ ]] || { echo "--loop takes a whole number of seconds, got '$every'" >&2; exit 2; }
[[ -d $1 ]] || { echo "DIR must be an experiment directory, got '$1'" >&2; exit 2; }
dir=$(realpath "$1")
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)" || exit 2
shopt -s nullglob
# take: hold the trial's flock(2) lock (ehcama.locks) until this pass has committed, so that no
# experiment writes the trial between the check and the commit (an owner waits up to 120 s for
# the lock; a pass takes seconds). Fails when another process holds it now: the trial waits for a
# later pass. Without flock(1) (not Linux) every trial counts as free, unlocked, as before.
locks=()
take() {
  [[ -e $1/.lock ]] && command -v flock >/dev/null || return 0
  local fd rc
  exec {fd}<"$1/.lock" || return 1
  flock -n -E 75 "$fd"
  rc=$?
  if ((rc == 0)); then locks+=("$fd"); return 0; fi
  exec {fd}<&-
  ((rc == 75)) || echo "cannot lock $1/.lock (flock exit $rc): left for a later pass" >&2
  return 1
}
release() { local fd; for fd in "${locks[@]}"; do exec {fd}<&-; done; locks=(); }
while true; do
  if ((inflight)); then
    names=() flying=()
    read -r -a ehcama <<< "${EHCAMA:-ehcama}"
    "${ehcama[@]}" checkpoint "$dir" || { echo "ehcama checkpoint $dir failed: nothing committed" >&2; exit 1; }
    for trial in "$dir"/trials/*; do
      [[ -e $trial/result.json || ! -e $trial/run/portable.pt ]] && continue  # finished, or no checkpoint yet
      for name in spec.json run/config.json run/metrics.csv run/eval.csv run/train.log run/portable.pt; do
        [[ -e $trial/$name ]] && flying+=("$trial/$name")
      done
      names+=("$(basename "$trial")")
    done
    if ((${#names[@]})); then
      git add -- "${flying[@]}" && git commit -q -m "$(basename "$dir") grid: trials in flight ${names[*]}, with their portable checkpoints" -- "${flying[@]}" \
        && echo "committed in flight: ${names[*]}"
    fi
  fi
  added=() paths=()
  for result in "$dir"/trials/*/result.json; do
    trial=$(dirname "$result")
    [[ -n $(git status --porcelain -- "$trial") ]] || continue
    take "$trial" || continue  # being written (trained, or evaluated at more N): a later pass
    added+=("$(basename "$trial")") paths+=("$trial")
  done
  results=("$dir"/*.csv "$dir"/*.md "$dir"/*.json "$dir"/*.png "$dir"/reference[s])  # a glob: absent, it expands to nothing
  if ((${#added[@]})); then
    paths+=("${results[@]}")
    # exactly these paths: a trial still running (no result.json yet) is never committed
    git add -- "${paths[@]}" && git commit -q -m "$(basename "$dir") grid: finished trials ${added[*]}" -- "${paths[@]}" \
      && echo "committed ${added[*]}"
  elif ((${#results[@]})) && [[ -n $(git status --porcelain -- "${results[@]}") ]]; then
    # the result files alone, rewritten since (the driver rewrites them just after a trial lands,
    # perhaps after this loop committed the trial; or a --no-train); each is written atomically
    git add -- "${results[@]}" && git commit -q -m "$(basename "$dir") grid: result files rewritten" -- "${results[@]}" \
      && echo "committed the result files"
  fi
  release
  ((every > 0)) || break
  sleep "$every"
done
