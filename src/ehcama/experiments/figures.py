"""Figures 4, 5 and 6 from the result files only (``ehcama plot DIR`` redraws them).

- ``scalability.png``: CFE, coverage, fairness and energy against N, one line per method, with a
  band for the 95% bootstrap interval over seeds.
- ``transfer.png``: the same four panels against the evaluated N (log scale): solid lines are
  the policies trained at the source N and run unchanged, dashed markers the ones trained at
  that N, grey lines the reference policies at every N (``transfer_references.csv``, when it is
  there), the yardstick where no policy was trained at that N.
- ``ablation.png``: CFE of the periodic evaluations against training episodes, one line per
  method, band over seeds.
- ``scalability_cost.png``: what a score costs: CFE and return of every run trained and evaluated
  at one N (20 where the grid has it) against its training wall time, one point per seed and
  the mean over seeds with its 95% bootstrap interval in both directions.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ehcama.experiments.peers import is_peer  # noqa: E402
from ehcama.experiments.results import group_stats, read_rows  # noqa: E402
from ehcama.experiments.results import label as method_label  # noqa: E402
from ehcama.plots import save_figure  # noqa: E402

PANELS: tuple[tuple[str, str], ...] = (("cfe", "CFE"), ("coverage", "coverage C"), ("fairness", "fairness F"), ("energy", "energy E"))
COLOURS: dict[str, str] = {
    "ehcama": "tab:red", "dhcama": "tab:blue", "ddpg": "tab:green", "sac": "tab:purple", "hama": "tab:orange",
    "maddpg": "tab:brown", "variant-a": "tab:pink", "variant-b": "tab:cyan",
    "benchmarl-mappo": "tab:olive", "benchmarl-ippo": "tab:gray", "benchmarl-masac": "black",
    "heuristic (reference)": "0.35", "random (reference)": "0.6",
}  # fmt: skip
REFERENCE_STYLE: dict[str, dict[str, Any]] = {"heuristic (reference)": {"ls": "--"}, "random (reference)": {"ls": ":"}}


def _methods(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["method"] for r in rows))


def _line(ax: Any, stats: list[dict[str, Any]], x: str, metric: str, method: str, **style: Any) -> None:
    stats = sorted(stats, key=lambda s: s[x])
    xs = [s[x] for s in stats]
    ax.plot(xs, [s[metric][0] for s in stats], color=COLOURS.get(method), **style)
    ax.fill_between(xs, [s[metric][1] for s in stats], [s[metric][2] for s in stats], color=COLOURS.get(method), alpha=0.15, lw=0)


def scalability_figure(csv_path: Path, out: Path) -> Path:
    rows = read_rows(csv_path)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    stats = group_stats(rows, ("method", "eval_uavs"))
    for ax, (metric, label) in zip(axes.flat, PANELS, strict=True):
        for method in _methods(rows):
            peer = {"ls": ":", "marker": "s"} if is_peer(method) else {"marker": "o"}  # peers: dotted
            _line(ax, [s for s in stats if s["method"] == method], "eval_uavs", metric, method, label=method_label(method), **peer)
        ax.set_xlabel("number of UAVs N")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Scalability: trained and evaluated at N (mean over seeds, 95% bootstrap band)")
    fig.tight_layout()
    return save_figure(fig, out)


def transfer_source(rows: list[dict[str, Any]]) -> float:
    """The trained N of the transferred policies: the one evaluated at the most team sizes."""
    counts = Counter(r["trained_uavs"] for r in rows if r["trained_uavs"] != r["eval_uavs"])
    if not counts:
        raise ValueError("the transfer results hold no policy evaluated at another team size")
    return counts.most_common(1)[0][0]


def transfer_figure(csv_path: Path, out: Path) -> Path:
    rows = read_rows(csv_path)
    source = transfer_source(rows)
    moved = group_stats([r for r in rows if r["trained_uavs"] == source], ("method", "eval_uavs"))
    native = group_stats([r for r in rows if r["trained_uavs"] == r["eval_uavs"]], ("method", "eval_uavs"))
    ref_path = csv_path.with_name(f"{csv_path.stem}_references.csv")
    ref_rows = [r for r in read_rows(ref_path) if r["trained_uavs"] == source] if ref_path.is_file() else []
    refs = group_stats(ref_rows, ("method", "eval_uavs"))
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    for ax, (metric, label) in zip(axes.flat, PANELS, strict=True):
        for method in _methods(rows):
            _line(ax, [s for s in moved if s["method"] == method], "eval_uavs", metric, method, marker="o",
                  label=f"{method} trained at {int(source)}")  # fmt: skip
            _line(ax, [s for s in native if s["method"] == method], "eval_uavs", metric, method, marker="s",
                  ls="--", mfc="none", label=f"{method} trained at N")  # fmt: skip
        for policy, style in REFERENCE_STYLE.items():
            if any(s["method"] == policy for s in refs):
                _line(ax, [s for s in refs if s["method"] == policy], "eval_uavs", metric, policy, label=policy, lw=1.2, **style)
        ax.axvline(source, color="0.5", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("number of UAVs N (evaluated)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Zero-shot transfer from N = {int(source)} (mean over seeds, 95% bootstrap band)")
    fig.tight_layout()
    return save_figure(fig, out)


def ablation_figure(csv_path: Path, out: Path) -> Path:
    rows = read_rows(csv_path)
    stats = group_stats(rows, ("method", "episode"), ("cfe",))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method in _methods(rows):
        _line(ax, [s for s in stats if s["method"] == method], "episode", "cfe", method, marker=".", label=method)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("CFE (evaluation, mean action)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    seeds = len({r["seed"] for r in rows})
    ax.set_title(f"Ablation: learning curves ({seeds} seeds, 95% bootstrap band)")
    fig.tight_layout()
    return save_figure(fig, out)


def cost_figure(csv_path: Path, out: Path, uavs: int = 20) -> Path:
    rows = [r for r in read_rows(csv_path) if r["trained_uavs"] == r["eval_uavs"]]
    sizes = sorted({int(r["eval_uavs"]) for r in rows})
    if not sizes:
        raise ValueError(f"{csv_path} holds no run evaluated at the N it was trained at")
    n = uavs if uavs in sizes else min(sizes, key=lambda s: abs(s - uavs))
    rows = [r for r in rows if int(r["eval_uavs"]) == n]
    stats = group_stats(rows, ("method",), ("train_wall_s", "cfe", "return"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, (metric, label) in zip(axes, (("cfe", "CFE"), ("return", "return (mean per UAV)")), strict=True):
        for method in _methods(rows):
            mine = [r for r in rows if r["method"] == method]
            style = {"marker": "s", "mfc": "none"} if is_peer(method) else {"marker": "o"}
            ax.scatter([r["train_wall_s"] for r in mine], [r[metric] for r in mine], color=COLOURS.get(method), alpha=0.35,
                       marker=style["marker"], s=18)  # fmt: skip
            st = next(s for s in stats if s["method"] == method)
            (wx, wlo, whi), (my, mlo, mhi) = st["train_wall_s"], st[metric]
            ax.errorbar([wx], [my], xerr=[[wx - wlo], [whi - wx]], yerr=[[my - mlo], [mhi - my]], color=COLOURS.get(method),
                        capsize=3, label=method_label(method), **style)  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("training wall time per run (s, log scale)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Score against training wall time at N = {n} (points: seeds; bars: mean and 95% bootstrap interval)")
    fig.tight_layout()
    return save_figure(fig, out)


FIGURES = {
    "scalability": ("scalability.csv", scalability_figure),
    "scalability_cost": ("scalability.csv", cost_figure),
    "transfer": ("transfer.csv", transfer_figure),
    "ablation": ("ablation_curves.csv", ablation_figure),
}


def draw(out_dir: Path, experiments: tuple[str, ...] | None = None) -> list[Path]:
    """Redraw the figure of every experiment whose result file is in ``out_dir``."""
    out_dir = Path(out_dir)
    drawn = []
    for name, (source, fn) in FIGURES.items():
        if experiments is not None and name.split("_")[0] not in experiments:
            continue
        path = out_dir / source
        if path.is_file() and path.stat().st_size > 0 and len(read_rows(path)) > 0:
            drawn.append(fn(path, out_dir / f"{name}.png"))
    return drawn
