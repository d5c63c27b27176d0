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
rise, from counting; requiring at least ``window`` evaluations from k on keeps the last few
evaluations of a curve from being called level by chance (a level must be confirmed).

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


SETTINGS_IGNORED: tuple[str, ...] = ("seed", "episodes", "preset", "eval_every", "eval_episodes", "final_eval_episodes",
                                     "checkpoint_every", "checkpoint_replay", "threads", "device", "gif")  # fmt: skip
"""Config fields that do not make two runs different methods (a curve is grouped by the rest)."""


def _flat(cfg: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in cfg.items() if k != "env" and k not in SETTINGS_IGNORED}
    out.update({f"env.{k}": v for k, v in cfg.get("env", {}).items()})
    return out


def _load(run: Path) -> tuple[dict[str, Any], list[dict[str, str]], dict[str, Any] | None]:
    """(config, eval.csv rows, eval.json results or None) of a run, or one line naming the file."""
    path = run / "config.json"
    try:
        cfg = json.loads(path.read_text())["config"]
        path = run / "eval.csv"
        with open(path, newline="") as handle:
            evals = [r for r in csv.DictReader(handle) if r["mode"] == "mean"]
        path = run / "eval.json"
        results = json.loads(path.read_text())["results"] if path.is_file() else None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot read {path}: {type(exc).__name__}: {exc}") from None
    return cfg, evals, results


def read_curves(paths: list[Path]) -> tuple[list[dict[str, Any]], dict[int, dict[str, float]]]:
    """(curve rows {method, uavs, budget (the run's training episodes), settings (the config
    apart from seed, budget and bookkeeping, as JSON), seed, episode, wall, return, cfe}, per N
    the mean return of the reference policies "random" and "heuristic" over the runs at that N
    that have a final evaluation)."""
    rows: list[dict[str, Any]] = []
    refs: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for run in run_dirs(paths):
        cfg, evals, results = _load(run)
        walls = _walls(run)
        n, settings = int(cfg["env"]["num_uavs"]), json.dumps(_flat(cfg), sort_keys=True)
        for r in evals:
            episode = int(float(r["episode"]))
            wall = max((w for e, w in walls if e <= episode), default=float("nan"))
            rows.append({"method": cfg["method"], "uavs": n, "budget": int(cfg["episodes"]), "settings": settings,
                         "seed": int(cfg["seed"]), "episode": episode, "wall": wall, "return": float(r["return"]),
                         "cfe": float(r["cfe"])})  # fmt: skip
        for name in ("random", "heuristic"):
            if results is not None and name in results:
                refs[n][name].append(float(results[name]["return"]["mean"]))
    if not rows:
        raise ValueError(f"no run directory with an eval.csv under {', '.join(map(str, paths))}")
    return rows, {n: {k: float(np.mean(v)) for k, v in by.items()} for n, by in refs.items()}


def _walls(run: Path) -> list[tuple[int, float]]:
    """(episode, training wall seconds so far) of a run's ``metrics.csv`` (empty without one)."""
    if not (run / "metrics.csv").is_file():
        return []
    with open(run / "metrics.csv", newline="") as handle:
        return [(int(float(r["episode"])), float(r["wall"])) for r in csv.DictReader(handle) if r.get("wall")]


def levelled_at(values: list[float], scale: float, tolerance: float = LEVEL_TOLERANCE, window: int = LEVEL_WINDOW) -> int | None:
    """Index k of the first evaluation from which the curve ``values`` stays levelled off: every
    evaluation from ``k - window + 1`` to the end of the curve within ``tolerance * scale`` of
    each other, and at least ``window`` evaluations from k on, so that the level is confirmed by
    a window of evaluations after it (None: it never is). A band to the end, not a sliding
    window, so that a slow steady rise (each window flat, the curve not) does not count."""
    if scale <= 0:
        raise ValueError(f"the scale of the levelling criterion must be > 0, got {scale:g}")
    for k in range(window - 1, len(values) - window + 1):  # at least `window` evaluations from k on
        band = values[k - window + 1 :]
        if max(band) - min(band) <= tolerance * scale:
            return k
    return None


def summarize(rows: list[dict[str, Any]], refs: dict[int, dict[str, float]], tolerance: float = LEVEL_TOLERANCE,
              window: int = LEVEL_WINDOW) -> list[dict[str, Any]]:  # fmt: skip
    """Per (method, N, training budget, settings): the seed-mean curve over the episodes every
    seed reached, and where it levels off (``label`` names the settings that tell apart two
    groups of one method)."""
    groups: dict[tuple[str, int, int, str], dict[int, dict[int, dict[str, Any]]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        groups[r["method"], int(r["uavs"]), int(r["budget"]), r["settings"]][int(r["seed"])][r["episode"]] = r
    out = []
    for (method, uavs, budget, settings), seeds in sorted(groups.items()):
        if "random" not in refs.get(uavs, {}) or "heuristic" not in refs.get(uavs, {}):
            raise ValueError(f"the levelling criterion needs the reference returns at N = {uavs}: no run there has a final evaluation (eval.json)")
        scale = refs[uavs]["heuristic"] - refs[uavs]["random"]
        common = sorted(set.intersection(*(set(c) for c in seeds.values())))
        if not common:
            raise ValueError(f"{method} at N = {uavs}: its seeds {sorted(seeds)} share no evaluation episode (different eval_every?)")
        ret = [float(np.mean([seeds[s][e]["return"] for s in seeds])) for e in common]
        cfe = [float(np.mean([seeds[s][e]["cfe"] for s in seeds])) for e in common]
        wall = [float(np.mean([seeds[s][e]["wall"] for s in seeds])) for e in common]
        at = levelled_at(ret, scale, tolerance, window)
        out.append({"method": method, "uavs": uavs, "budget": budget, "settings": settings, "seeds": sorted(seeds),
                    "episodes": common, "return": ret, "cfe": cfe, "wall": wall,
                    "levelled_at": common[at] if at is not None else None, "scale": scale})  # fmt: skip
    for s in out:  # name what tells a group apart from the other groups of its method
        mine, others = json.loads(s["settings"]), [json.loads(o["settings"]) for o in out if o["method"] == s["method"] and o is not s]
        differ = sorted(k for k in mine if any(o.get(k) != mine[k] for o in others))
        s["label"] = s["method"] + (f" ({', '.join(f'{k}={mine[k]}' for k in differ)})" if differ else "")
    return out


def markdown(summary: list[dict[str, Any]], refs: dict[int, dict[str, float]], tolerance: float = LEVEL_TOLERANCE,
             window: int = LEVEL_WINDOW) -> str:  # fmt: skip
    scales = "; ".join(f"N = {n}: {tolerance:g} x ({r['heuristic']:.1f} - {r['random']:.1f}) = {tolerance * (r['heuristic'] - r['random']):.1f}"
                       for n, r in sorted(refs.items()) if any(s["uavs"] == n for s in summary))  # fmt: skip
    lines = [
        f"Levelled off at evaluation k: the seed-mean return of every evaluation from the {window - 1} before k to the end "
        f"of the curve within {tolerance:g} x (heuristic - random) of each other ({scales}; the reference policies' "
        f"returns on the runs' final evaluation episodes), with at least {window} evaluations from k on.\n",
        "| method | N | trained for (episodes) | seeds | levelled off at (episodes) | seed-mean return at each evaluation (episodes: return) | CFE at each evaluation | training wall at the last (s) |",
        "|---|---:|---:|---|---:|---|---|---:|",
    ]
    for s in summary:
        pts = ", ".join(f"{e}: {v:.0f}" for e, v in zip(s["episodes"], s["return"], strict=True))
        cfes = ", ".join(f"{v:.3f}" for v in s["cfe"])
        lines.append(f"| {s['label']} | {s['uavs']} | {s['budget']} | {','.join(map(str, s['seeds']))} | "
                     f"{s['levelled_at'] or 'not within the curve'} | {pts} | {cfes} | {s['wall'][-1]:.0f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], summary: list[dict[str, Any]], refs: dict[int, dict[str, float]], out: Path) -> Path:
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
                mine = sorted((r[x], r[metric]) for r in rows
                              if (r["method"], r["uavs"], r["budget"], r["settings"], r["seed"]) == (s["method"], s["uavs"], s["budget"], s["settings"], seed))  # fmt: skip
                ax.plot(*zip(*mine, strict=True), color=colour, alpha=0.25, lw=0.8)
            xs = s["episodes"] if x == "episode" else s["wall"]
            ax.plot(xs, s[metric], color=colour, lw=2, marker=".", label=f"{s['label']}, N = {s['uavs']}, {s['budget']} episodes",
                    ls="-" if s["label"] == s["method"] and s["budget"] == min(b["budget"] for b in summary) else "--")  # fmt: skip
            if s["levelled_at"] is not None and x == "episode":
                ax.axvline(s["levelled_at"], color=colour, ls=":", lw=1)
        if metric == "return":
            for n in sorted({s["uavs"] for s in summary}):
                for name, ls in (("heuristic", "--"), ("random", "-.")):
                    ax.axhline(refs[n][name], color="0.4", ls=ls, lw=0.8, label=f"{name} (N = {n})")
        ax.set_xlabel("training episodes" if x == "episode" else "training wall time (s, log scale; seed mean)")
        if x == "wall":
            ax.set_xscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Learning curves (thin: seeds; thick: seed mean; dotted: where it levels off)")
    fig.tight_layout()
    return save_figure(fig, out)
