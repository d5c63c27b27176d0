#!/usr/bin/env bash
# Commit the small result files of every finished trial of an experiment directory inside the
# repository (a trial is finished once its result.json exists; its checkpoints, TensorBoard
# logs and Ray's files are ignored by .gitignore), one commit per call, so that a grid that runs
# for hours loses at most its trials in flight. Usage: scripts/commit_trials.sh DIR [--loop SECONDS]
set -uo pipefail  # no -e: one failed git call (a busy index) must not end the loop
dir=${1:?usage: scripts/commit_trials.sh DIR [--loop SECONDS]}
every=${3:-0}
[[ ${2:-} == --loop ]] || every=0
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
while true; do
  added=()
  for result in "$dir"/trials/*/result.json; do
    [[ -f $result ]] || continue
    trial=$(dirname "$result")
    if [[ -n $(git status --porcelain -- "$trial") ]]; then
      git add -- "$trial"
      added+=("$(basename "$trial")")
    fi
  done
  if ((${#added[@]})); then
    git add -- "$dir"/*.csv "$dir"/*.md "$dir"/*.json "$dir"/*.png 2>/dev/null || true
    git commit -q -m "$(basename "$dir") grid: finished trials ${added[*]}" -- "$dir"
    echo "committed ${added[*]}"
  fi
  ((every > 0)) || break
  sleep "$every"
done
