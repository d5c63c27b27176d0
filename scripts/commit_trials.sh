#!/usr/bin/env bash
# Commit the small result files of every finished trial of an experiment directory inside the
# repository (a trial is finished once its result.json exists; its checkpoints, TensorBoard
# logs and Ray's files are ignored by .gitignore), with the experiment's result files and the
# reference policies' evaluations, so that a grid that runs for hours loses at most its trials
# in flight. A trial whose lock is held (being trained, or evaluated at more team sizes by a
# later experiment: its result.json is then from before) is left for a later pass, so that a
# commit never holds half of its files. Usage: scripts/commit_trials.sh DIR [--loop SECONDS]
set -uo pipefail  # no -e: one failed git call (a busy index) must not end the loop
usage="usage: scripts/commit_trials.sh DIR [--loop SECONDS]"
[[ $# -eq 1 || ($# -eq 3 && $2 == --loop) ]] || { echo "$usage" >&2; exit 2; }
every=${3:-0}
[[ $every =~ ^[0-9]+$ ]] || { echo "--loop takes a whole number of seconds, got '$every'" >&2; exit 2; }
[[ -d $1 ]] || { echo "DIR must be an experiment directory, got '$1'" >&2; exit 2; }
dir=$(realpath "$1")
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)" || exit 2
shopt -s nullglob
# held: the trial's flock(2) lock (ehcama.locks) is taken by another process right now. flock(1)
# takes it for an instant with -n, so it never waits for (or delays) the owner beyond that
# instant; without flock(1) (not Linux) every trial counts as free, as before.
held() { [[ -e $1/.lock ]] && command -v flock >/dev/null && ! flock -n "$1/.lock" true; }
while true; do
  added=() paths=()
  for result in "$dir"/trials/*/result.json; do
    trial=$(dirname "$result")
    held "$trial" && continue
    if [[ -n $(git status --porcelain -- "$trial") ]]; then
      added+=("$(basename "$trial")") paths+=("$trial")
    fi
  done
  if ((${#added[@]})); then
    paths+=("$dir"/*.csv "$dir"/*.md "$dir"/*.json "$dir"/*.png "$dir"/reference[s])  # a glob: absent, it expands to nothing
    # exactly these paths: a trial still running (no result.json yet) is never committed
    git add -- "${paths[@]}" && git commit -q -m "$(basename "$dir") grid: finished trials ${added[*]}" -- "${paths[@]}" \
      && echo "committed ${added[*]}"
  fi
  ((every > 0)) || break
  sleep "$every"
done
