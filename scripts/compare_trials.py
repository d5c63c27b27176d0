"""Two groups of finished trials on the same evaluation episodes: seed means, the rliable IQM
over training runs [stratified-bootstrap 95% interval over runs] and P(group A > group B) over
runs (paired by seed: the same seed's runs saw the same episodes), on CFE and return. For comparisons that no experiment table holds, such as one method under two configs
(its trials then live in two experiment directories, e.g. ``converged`` and
``converged-absolute``). Each trial's ``result.json`` carries its per-episode values; the trials
of a group are its seeds (one row each at ``--uavs``), paired with B's by seed.

    python scripts/compare_trials.py --uavs 20 A_TRIAL_DIR [...] -- B_TRIAL_DIR [...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ehcama.experiments.rlstats import improvement_interval, run_intervals
from ehcama.experiments.trial import read_result

METRICS = ("cfe", "return")


def scores(dirs: list[Path], uavs: int) -> tuple[dict[int, dict[str, list[float]]], str]:
    """``{seed: {metric: per-episode values}}`` of the trials' rows evaluated at ``uavs``."""
    by_seed, methods = {}, set()
    for trial in dirs:
        result = read_result(trial)
        rows = [r for r in (result or {"rows": []})["rows"] if r["eval_uavs"] == uavs and "per_episode" in r]
        if not rows:
            sys.exit(f"compare_trials: {trial} has no per-episode row at N = {uavs}")
        by_seed[rows[0]["seed"]] = rows[0]["per_episode"]
        methods.add(rows[0]["method"])
    return by_seed, "/".join(sorted(methods))


def main() -> None:
    argv = sys.argv[1:]
    if "--" not in argv:
        sys.exit("compare_trials: give group A's trial directories, then --, then group B's")
    cut = argv.index("--")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uavs", type=int, default=20)
    parser.add_argument("dirs", nargs="+", type=Path, help="group A's trial directories")
    args = parser.parse_args(argv[:cut])
    a_dirs, b_dirs = args.dirs, [Path(p) for p in argv[cut + 1 :]]
    if not b_dirs:
        sys.exit("compare_trials: give group B's trial directories after --")
    (a, name_a), (b, name_b) = scores(a_dirs, args.uavs), scores(b_dirs, args.uavs)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        sys.exit(f"compare_trials: no seed in both groups (A: {sorted(a)}, B: {sorted(b)})")
    print(f"N = {args.uavs}, seeds {seeds}: A = {name_a} ({a_dirs[0].parent.parent.name}), B = {name_b} ({b_dirs[0].parent.parent.name})")
    for metric in METRICS:
        ma = np.array([a[s][metric] for s in seeds])  # (runs, episodes)
        mb = np.array([b[s][metric] for s in seeds])
        ra, rb = ma.mean(axis=1, keepdims=True), mb.mean(axis=1, keepdims=True)  # a run's score: its episode mean
        iqm = run_intervals({"A": ra, "B": rb}, "iqm")
        p = improvement_interval(ra, rb, paired=True)
        f = ".3f" if metric == "cfe" else ".1f"
        means = {k: ", ".join(format(v, f) for v in m.mean(1)) for k, m in (("A", ma), ("B", mb))}
        cells = {k: f"{format(iqm[k][0], f)} [{format(iqm[k][1], f)}, {format(iqm[k][2], f)}]" for k in ("A", "B")}
        print(f"{metric}: seed means A {means['A']}, B {means['B']}; IQM A {cells['A']}, B {cells['B']}; "
              f"P(A > B) {p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}]")


if __name__ == "__main__":
    main()
