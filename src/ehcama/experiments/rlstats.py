"""Few-seed statistics of the field (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical
Precipice"; Gorsane et al. 2022, the cooperative MARL evaluation protocol), through ``rliable``.

A *score matrix* of one method at one team size is ``(seeds, episodes)``: row ``s`` holds the
metric of every evaluation episode of the run trained with seed ``s``. Episode ``k`` of seed
``s`` is the same episode for every method (the evaluation seeds follow the training seed), so
the columns play the part of rliable's *tasks*: the stratified bootstrap resamples the seeds
(runs) of each column independently, and the probability of improvement compares the methods
episode by episode and averages over the episodes.

- :func:`iqm_intervals`: interquartile mean over seeds and episodes, with stratified-bootstrap
  95% intervals.
- :func:`improvement_probabilities`: ``P(X > Y)`` for a reference method X against each other
  method Y (Mann-Whitney over seeds, averaged over episodes), with stratified-bootstrap 95%
  intervals. 0.5 means no difference; an interval above 0.5 means X is better.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import numpy as np

DEFAULT_REPS = 2_000
"""Bootstrap replications (rliable's examples use 2,000 for the probability of improvement)."""


def _rliable():  # imported on use: rliable pulls arch, statsmodels and pandas
    from rliable import library

    return library


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """rliable's stratified bootstrap draws its indices from NumPy's global RNG (whatever
    ``random_state`` says), so the global RNG is seeded for the call and restored after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _check(key: object, scores: np.ndarray) -> np.ndarray:
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[0] < 1 or scores.shape[1] < 1:
        raise ValueError(f"score matrix of {key!r} must be (seeds, episodes) with both >= 1, got shape {scores.shape}")
    if not np.isfinite(scores).all():
        raise ValueError(f"score matrix of {key!r} holds non-finite values")
    return scores


def interquartile_mean(scores: np.ndarray) -> float:
    """The interquartile mean (25% trimmed mean) of every entry of ``scores``: rliable's
    ``aggregate_iqm``, which is ``scipy.stats.trim_mean(scores, 0.25, axis=None)``, computed with
    the same NumPy operations (the same partition and mean), so the value is the same to the
    last bit (``tests/test_rlstats.py`` compares them). Written out because the bootstrap calls
    it once per replication and cell, and scipy's argument and NaN-policy wrapper cost about
    0.4 ms a call: 14 s of the 22 s that a smoke grid's tables took to write."""
    a = np.ravel(scores)
    cut = int(0.25 * a.size)
    kept = np.partition(a, (cut, a.size - cut - 1))[cut : a.size - cut]
    return float(np.mean(kept))


def iqm_intervals(
    scores: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{key: (IQM, low, high)}`` of each ``(seeds, episodes)`` score matrix.

    Args:
        scores: score matrices by key (e.g. ``"ehcama@20"``).
        reps: bootstrap replications.
        seed: seed of the bootstrap (the same seed gives the same intervals).
    """
    library = _rliable()
    checked = {k: _check(k, v) for k, v in scores.items()}
    with _seeded(seed):
        point, interval = library.get_interval_estimates(checked, lambda x: np.array([interquartile_mean(x)]), reps=reps)
    return {k: (float(point[k][0]), float(interval[k][0][0]), float(interval[k][1][0])) for k in checked}


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """``P(X > Y)`` averaged over episodes (columns): rliable's ``probability_of_improvement``
    (the Mann-Whitney U statistic over the runs of each column, over ``n_x * n_y``, ties counting
    one half) computed for all columns at once. rliable loops over the columns in Python with one
    scipy call each, which made a bootstrap of 100 episodes take minutes per pair; the values are
    the same (``tests/test_rlstats.py`` compares them)."""
    x, y = np.asarray(scores_x)[:, None, :], np.asarray(scores_y)[None, :, :]
    per_column = (x > y).mean(axis=(0, 1)) + 0.5 * (x == y).mean(axis=(0, 1))
    return float(per_column.mean())


def improvement_probabilities(
    reference: np.ndarray, others: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{name: (P(reference > other), low, high)}`` for each other method's score matrix.

    The matrices must have the same number of episodes (columns: episode k of each seed is the
    same episode for every method); the numbers of seeds may differ.
    """
    library = _rliable()
    ref = _check("reference", reference)
    pairs = {}
    for name, other in others.items():
        other = _check(name, other)
        if other.shape[1] != ref.shape[1]:
            raise ValueError(
                f"score matrix of {name!r} has {other.shape[1]} episodes, the reference {ref.shape[1]}: "
                "the methods must be evaluated on the same episodes"
            )
        pairs[name] = [ref, other]
    if not pairs:
        return {}
    with _seeded(seed):
        point, interval = library.get_interval_estimates(pairs, probability_of_improvement, reps=reps)
    return {k: (float(point[k]), float(np.ravel(interval[k])[0]), float(np.ravel(interval[k])[1])) for k in pairs}
