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
# replay (not an exact resume; train.log and eval.json say so), and the trials trained but still
# being evaluated (their eval.json and policy.pt). Their logs are copied as they are: the rows
# after the checkpoint, a row cut short among them, are dropped at the resume. Exits 1 when
# something could not be committed (the rest is). Runs `ehcama` from the PATH, or the command in $EHCAMA (`python -m ehcama.cli`).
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
status=0
while true; do
  if ((inflight)); then
    names=() flying=()
    read -r -a ehcama <<< "${EHCAMA:-ehcama}"
    if ! "${ehcama[@]}" checkpoint "$dir"; then
      echo "ehcama checkpoint $dir failed: the trials in flight are not committed (the finished ones are)" >&2
      status=1
    else
      for trial in "$dir"/trials/*; do
        [[ -e $trial/result.json ]] && continue  # finished: the pass below
        # training (with its portable checkpoint), or trained and being evaluated (eval.json, policy.pt)
        [[ -e $trial/run/portable.pt || -e $trial/run/eval.json ]] || continue
        [[ -n $(git status --porcelain -- "$trial") ]] || continue
        flying+=("$trial") names+=("$(basename "$trial")")
      done
      if ((${#names[@]})); then
        if git add -- "${flying[@]}" && git commit -q -m "$(basename "$dir") grid: trials in flight ${names[*]}, with their portable checkpoints" -- "${flying[@]}"; then
          echo "committed in flight: ${names[*]}"
        else
          status=1
        fi
      fi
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
exit "$status"
