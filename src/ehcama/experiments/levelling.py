"""Where a learning curve levels off: the criterion that chose the ``converged`` budget.

The curves are a run's periodic mean-action evaluations (``eval.csv``). Per method, the curve
of the seed-mean return is *levelled off at episode k* when the seed-means of the last
``window`` evaluations up to k (k among them) lie within ``tolerance`` of the task's scale of
each other and stay so to the end of the measured curve: ``max - min <= tolerance * (heuristic
return - random return)`` over every evaluation from the first of the window on, both reference
policies measured at the same N on the runs' final evaluation episodes (``eval.json``). The scale
is the task's, not the curve's own level, so that a curve near zero return (a method still at
its starting level) is judged by the same yardstick as one near the heuristic, as
heuristic-normalised scores do (Agarwal et al. 2021 normalise by reference scores for the same
reason). Requiring the band to hold to the end keeps a plateau on the way up, and a slow steady
rise, from counting; a curve levelled only at its last evaluation is reported as such, since
whether it stays level is not measured.

``ehcama curves DIR ...`` prints the table and writes a Markdown file and a figure of it.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

LEVEL_TOLERANCE = 0.05
"""Spread allowed among the last evaluations, as a fraction of heuristic minus random return."""
LEVEL_WINDOW = 3
"""Evaluations the spread is taken over."""


def run_dirs(paths: list[Path]) -> list[Path]:
    """Run directories among ``paths``: each a run directory, a trial directory (its ``run/``),
    or a directory holding either (an experiment's ``trials/``, a folder of runs)."""
    found: list[Path] = []
    for path in map(Path, paths):
        if (path / "config.json").is_file() and (path / "eval.csv").is_file():
            found.append(path)
        elif (path / "run" / "eval.csv").is_file():
            found.append(path / "run")
        elif path.is_dir():
            found += run_dirs(sorted(p for p in path.iterdir() if p.is_dir()))
    return found


def read_curves(paths: list[Path]) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """(curve rows {method, uavs, budget (the run's training episodes), seed, episode, wall,
    return, cfe}, mean return of the reference
    policies "random" and "heuristic" over the runs that have a final evaluation)."""
    rows: list[dict[str, Any]] = []
    refs: dict[str, list[float]] = defaultdict(list)
    for run in run_dirs(paths):
        cfg = json.loads((run / "config.json").read_text())["config"]
        walls = _walls(run)
        with open(run / "eval.csv", newline="") as handle:
            for r in csv.DictReader(handle):
                if r["mode"] == "mean":
                    episode = int(float(r["episode"]))
                    wall = max((w for e, w in walls if e <= episode), default=float("nan"))
                    rows.append({"method": cfg["method"], "uavs": cfg["env"]["num_uavs"], "budget": cfg["episodes"],
                                 "seed": cfg["seed"], "episode": episode,
                                 "wall": wall, "return": float(r["return"]), "cfe": float(r["cfe"])})  # fmt: skip
        if (run / "eval.json").is_file():
            results = json.loads((run / "eval.json").read_text())["results"]
            for name in ("random", "heuristic"):
                if name in results:
                    refs[name].append(float(results[name]["return"]["mean"]))
    if not rows:
        raise ValueError(f"no run directory with an eval.csv under {', '.join(map(str, paths))}")
    return rows, {k: float(np.mean(v)) for k, v in refs.items()}


def _walls(run: Path) -> list[tuple[int, float]]:
    """(episode, training wall seconds so far) of a run's ``metrics.csv`` (empty without one)."""
    if not (run / "metrics.csv").is_file():
        return []
    with open(run / "metrics.csv", newline="") as handle:
        return [(int(float(r["episode"])), float(r["wall"])) for r in csv.DictReader(handle) if r.get("wall")]


def levelled_at(values: list[float], scale: float, tolerance: float = LEVEL_TOLERANCE, window: int = LEVEL_WINDOW) -> int | None:
    """Index k of the first evaluation from which the curve ``values`` stays levelled off: every
    evaluation from ``k - window + 1`` to the end of the curve within ``tolerance * scale`` of
    each other (None: it never is). A band to the end, not a sliding window, so that a slow
    steady rise (each window flat, the curve not) does not count as levelled."""
    if scale <= 0:
        raise ValueError(f"the scale of the levelling criterion must be > 0, got {scale:g}")
    for k in range(window - 1, len(values)):
        band = values[k - window + 1 :]
        if max(band) - min(band) <= tolerance * scale:
            return k
    return None


def summarize(rows: list[dict[str, Any]], refs: dict[str, float], tolerance: float = LEVEL_TOLERANCE,
              window: int = LEVEL_WINDOW) -> list[dict[str, Any]]:  # fmt: skip
    """Per (method, N, training budget): the seed-mean curve over the episodes every seed reached,
    and where it levels off."""
    if "random" not in refs or "heuristic" not in refs:
        raise ValueError("the levelling criterion needs the reference returns: no run has a final evaluation (eval.json)")
    scale = refs["heuristic"] - refs["random"]
    groups: dict[tuple[str, int, int], dict[int, dict[int, dict[str, float]]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        groups[r["method"], int(r["uavs"]), int(r["budget"])][int(r["seed"])][r["episode"]] = r
    out = []
    for (method, uavs, budget), seeds in sorted(groups.items()):
        common = sorted(set.intersection(*(set(c) for c in seeds.values())))
        ret = [float(np.mean([seeds[s][e]["return"] for s in seeds])) for e in common]
        cfe = [float(np.mean([seeds[s][e]["cfe"] for s in seeds])) for e in common]
        wall = [float(np.mean([seeds[s][e]["wall"] for s in seeds])) for e in common]
        at = levelled_at(ret, scale, tolerance, window)
        out.append({"method": method, "uavs": uavs, "budget": budget, "seeds": sorted(seeds), "episodes": common, "return": ret, "cfe": cfe, "wall": wall,
                    "levelled_at": common[at] if at is not None else None, "scale": scale})  # fmt: skip
    return out


def markdown(summary: list[dict[str, Any]], refs: dict[str, float], tolerance: float = LEVEL_TOLERANCE,
             window: int = LEVEL_WINDOW) -> str:  # fmt: skip
    scale = refs["heuristic"] - refs["random"]
    lines = [
        f"Levelled off: the seed-mean return of the last {window} evaluations within {tolerance:g} x (heuristic - random) "
        f"= {tolerance:g} x ({refs['heuristic']:.1f} - {refs['random']:.1f}) = {tolerance * scale:.1f} of each other, "
        "together with every later evaluation (a band to the end of the curve).\n",
        "| method | N | trained for (episodes) | seeds | levelled off at (episodes) | seed-mean return at each evaluation (episodes: return) | CFE at each evaluation | training wall at the last (s) |",
        "|---|---:|---:|---|---:|---|---|---:|",
    ]
    for s in summary:
        pts = ", ".join(f"{e}: {v:.0f}" for e, v in zip(s["episodes"], s["return"], strict=True))
        cfes = ", ".join(f"{v:.3f}" for v in s["cfe"])
        lines.append(f"| {s['method']} | {s['uavs']} | {s['budget']} | {','.join(map(str, s['seeds']))} | "
                     f"{_verdict(s)} | {pts} | {cfes} | {s['wall'][-1]:.0f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _verdict(s: dict[str, Any]) -> str:
    if s["levelled_at"] is None:
        return "not within the curve"
    if s["levelled_at"] == s["episodes"][-1]:
        return f"{s['levelled_at']} (its last evaluation: whether it stays level is not measured)"
    return str(s["levelled_at"])


def figure(rows: list[dict[str, Any]], summary: list[dict[str, Any]], refs: dict[str, float], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ehcama.experiments.figures import COLOURS
    from ehcama.plots import save_figure

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    panels = ((axes[0], "episode", "return", "return (mean action)"), (axes[1], "episode", "cfe", "CFE (mean action)"),
              (axes[2], "wall", "return", "return (mean action)"))  # fmt: skip
    for ax, x, metric, label in panels:
        for s in summary:
            colour = COLOURS.get(s["method"])
            for seed in s["seeds"]:
                mine = sorted((r[x], r[metric]) for r in rows if (r["method"], r["uavs"], r["budget"], r["seed"]) == (s["method"], s["uavs"], s["budget"], seed))
                ax.plot(*zip(*mine, strict=True), color=colour, alpha=0.25, lw=0.8)
            xs = s["episodes"] if x == "episode" else s["wall"]
            ax.plot(xs, s[metric], color=colour, lw=2, marker=".", label=f"{s['method']} (N = {s['uavs']}, {s['budget']} episodes)", ls="-" if s["budget"] == min(b["budget"] for b in summary) else "--")
            if s["levelled_at"] is not None and x == "episode":
                ax.axvline(s["levelled_at"], color=colour, ls=":", lw=1)
        if metric == "return":
            for name, ls in (("heuristic", "--"), ("random", "-.")):
                ax.axhline(refs[name], color="0.4", ls=ls, lw=0.8, label=name)
        ax.set_xlabel("training episodes" if x == "episode" else "training wall time (s, log scale; seed mean)")
        if x == "wall":
            ax.set_xscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Learning curves (thin: seeds; thick: seed mean; dotted: where it levels off)")
    fig.tight_layout()
    return save_figure(fig, out)
