"""Give finished trials that have no ``policy.pt`` the policy of a retrained copy, once the copy
is shown to be the same run.

Trials that finished before runs wrote ``policy.pt``, and whose checkpoints were lost, keep only
their result files: evaluating them at a new N (transfer) needs the policy again. Retrain them
into a scratch experiment directory with the same preset and options (the trial keys, derived
from the config, are then the same), e.g.::

    ehcama experiment scalability --preset converged --out SCRATCH --uavs 20 --methods ehcama --seeds 0,1,2

then run this script. For each trial of ``SCRATCH/trials`` whose counterpart in ``OUT/trials``
lacks ``policy.pt``, the two are compared, wall times aside: the training run of ``spec.json``
(method, N, seed, config), ``run/eval.csv`` and ``run/metrics.csv`` (the per-episode log of
losses and metrics) and every ``evals/n*.json`` that both have (``result.json``'s rows and
curve are made from these). Only a copy identical in all of them gives
its ``policy.pt`` (written atomically, under the trial's lock); a copy that differs is named
with the first difference and nothing is written. Training is deterministic on one CPU thread
(README, Reliability), so a retrain on a machine of the same kind reproduces a trial to the last
digit; a difference says the run is not the same one (another machine, another code), and the
trial should then be retrained in place instead (delete its directory).

    python scripts/restore_policies.py SCRATCH OUT     (exit 1 if a copy differs)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ehcama.agent import POLICY_FILE
from ehcama.experiments.trial import read_result, trial_lock
from ehcama.io import atomic_write_bytes
from ehcama.locks import DirectoryInUse
from ehcama.plots import read_csv


def without_walls(obj: Any) -> Any:
    """``obj`` with every dict key that names a wall time (``*wall*``) removed, recursively."""
    if isinstance(obj, dict):
        return {k: without_walls(v) for k, v in obj.items() if "wall" not in k}
    if isinstance(obj, list):
        return [without_walls(v) for v in obj]
    return obj


def first_difference(copy: Path, trial: Path) -> str | None:
    """The first file (and row) in which the two trial directories differ, wall times aside;
    None when they are the same run."""
    if not (copy / "spec.json").is_file() or not (trial / "spec.json").is_file():
        return "spec.json (missing)"
    training = ("method", "uavs", "seed", "config")  # what was trained (evals: what was last asked)
    ours, theirs = ({k: json.loads((d / "spec.json").read_text()).get(k) for k in training} for d in (copy, trial))
    if ours != theirs:
        return "spec.json (another training run)"
    for name in ("run/eval.csv", "run/metrics.csv"):
        if not (copy / name).is_file() or not (trial / name).is_file():
            return f"{name} (missing)"
        a, b = (without_walls(read_csv(d / name)) for d in (copy, trial))
        if len(a) != len(b):
            return f"{name} ({len(a)} rows against {len(b)})"
        for row, (x, y) in enumerate(zip(a, b, strict=True), start=1):
            if x != y:
                return f"{name} row {row}"
    for path in sorted((trial / "evals").glob("n*.json")):
        other = copy / "evals" / path.name
        if other.is_file() and without_walls(json.loads(other.read_text())) != without_walls(json.loads(path.read_text())):
            return f"evals/{path.name}"
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scratch", type=Path, help="experiment directory of the retrained copies")
    parser.add_argument("out", type=Path, help="experiment directory whose trials lack policy.pt")
    args = parser.parse_args()
    for path, what in ((args.scratch, "scratch"), (args.out, "out")):
        if not (path / "trials").is_dir():
            sys.exit(f"restore_policies: {what} {path} has no trials/ directory (give an experiment's --out)")
    differ = 0
    for copy in sorted((args.scratch / "trials").iterdir()):
        trial = args.out / "trials" / copy.name
        if not (copy / "run" / POLICY_FILE).is_file() or not trial.is_dir() or (trial / "run" / POLICY_FILE).is_file():
            continue  # unfinished copy, no such trial, or the trial has its policy
        if read_result(copy) is None or read_result(trial) is None:
            continue  # either is still unfinished
        try:
            with trial_lock(trial, wait=10):  # a few seconds: scripts/commit_trials.sh holds it while it commits
                difference = first_difference(copy, trial)
                if difference is None:
                    atomic_write_bytes(trial / "run" / POLICY_FILE, (copy / "run" / POLICY_FILE).read_bytes())
        except DirectoryInUse as exc:
            print(f"{copy.name}: skipped, {exc}")
            continue
        if difference is None:
            print(f"{copy.name}: policy.pt restored (the copy is the same run, wall times aside)")
        else:
            differ += 1
            print(f"{copy.name}: NOT restored, the copy differs in {difference}")
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
