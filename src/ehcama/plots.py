"""Figures from result files only (never from a live run)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ehcama.io import atomic_write  # noqa: E402


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def learning_curve(run_dir: Path, out: Path | None = None) -> Path:
    """Return and CFE of training episodes and evaluations against training episodes.

    Reads ``metrics.csv`` and ``eval.csv`` of a run directory; writes ``learning_curve.png``.
    """
    run_dir = Path(run_dir)
    out = out or run_dir / "learning_curve.png"
    train = read_csv(run_dir / "metrics.csv") if (run_dir / "metrics.csv").exists() else []
    evals = read_csv(run_dir / "eval.csv") if (run_dir / "eval.csv").exists() else []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, label in ((axes[0], "return", "mean return per UAV"), (axes[1], "cfe", "CFE")):
        if train:
            ax.plot([float(r["episode"]) for r in train], [float(r[key]) for r in train],
                    color="0.6", lw=0.8, label="training episodes")  # fmt: skip
        for mode, colour in (("mean", "tab:blue"), ("sample", "tab:orange")):
            rows = [r for r in evals if r["mode"] == mode]
            if rows:
                ax.plot([float(r["episode"]) for r in rows], [float(r[key]) for r in rows], "o-",
                        color=colour, label=f"evaluation ({mode} action)")  # fmt: skip
        ax.set_xlabel("training episodes")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def save_figure(fig: Any, out: Path, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG atomically and close it."""
    try:
        atomic_write(Path(out), lambda handle: fig.savefig(handle, format="png", dpi=dpi))
    finally:
        plt.close(fig)
    return Path(out)
