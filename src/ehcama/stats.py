"""Summary statistics for results tables: means with 95% bootstrap intervals."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Mean and percentile-bootstrap interval ``(mean, low, high)`` of a sample.

    A single value gives a zero-width interval; an empty sample raises.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    mean = float(x.mean())
    if x.size == 1:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return mean, float(low), float(high)


def summarize(per_episode: Mapping[str, Sequence[float] | np.ndarray], seed: int = 0) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "low", "high"}}`` for each metric of a per-episode table."""
    out = {}
    for key, values in per_episode.items():
        mean, low, high = bootstrap_ci(values, seed=seed)
        out[key] = {"mean": mean, "low": low, "high": high}
    return out
