"""Few-seed statistics whose unit is the training run (Agarwal et al. 2021, "Deep RL at the
Edge of the Statistical Precipice"; Gorsane et al. 2022, the cooperative MARL evaluation
protocol), through ``rliable``.

A claim about a *method* is a claim about what a new training run of it would give, so the
uncertainty that matters is the spread between independent training runs (seeds). A run's
score is its mean over its evaluation episodes; a *score matrix* is ``(runs, tasks)``, where a
task is one team size N (or one transfer target), as rliable uses Atari games. Within a task the
stratified bootstrap resamples runs; across tasks the scores must be normalised first
(:func:`normalised`).

- :func:`run_intervals`: mean or interquartile mean over runs (and tasks), with the
  stratified-bootstrap 95% interval over runs (rliable's ``get_interval_estimates``).
- :func:`improvement_interval`: ``P(X > Y)``, rliable's probability of improvement (the
  Mann-Whitney statistic over the runs of each task, averaged over tasks), with its 95%
  interval. ``paired=True`` resamples the same runs of both methods (rliable's
  ``StratifiedBootstrap`` over both matrices at once): used when run ``s`` of each method was
  evaluated on the same episodes, which keeps what the shared episodes make common to both.
  Otherwise each method's runs are resampled independently (``StratifiedIndependentBootstrap``).
- :func:`evaluation_noise_interval`: the interval of a seed mean when only the evaluation
  episodes are resampled and the training runs held fixed. It measures how much the number
  would move with other evaluation episodes, not what another training run would give; the
  tables show it as a second, labelled column.
- :func:`learned`: the rule that counts a run as having left the untrained level.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Literal

import numpy as np

DEFAULT_REPS = 2_000
"""Bootstrap replications (rliable's examples use 2,000 for the probability of improvement)."""

CONFIDENCE = 0.95

Statistic = Literal["mean", "iqm"]
STATISTICS: tuple[str, ...] = ("mean", "iqm")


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


_MEMO: dict[tuple, tuple] = {}
"""Intervals already computed in this process, by their inputs: each bootstrap is seeded, so the
same inputs give the same interval, and a report asks for the same comparison several times
(a claim's table and the next claim's share pairs)."""


def _memo(kind: str, arrays: tuple[np.ndarray, ...], *args: object) -> tuple[tuple, tuple | None]:
    key = (kind, *((a.shape, a.tobytes()) for a in arrays), *args)
    return key, _MEMO.get(key)


def _check(key: object, scores: np.ndarray, what: str = "(runs, tasks)") -> np.ndarray:
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[0] < 1 or scores.shape[1] < 1:
        raise ValueError(f"score matrix of {key!r} must be {what} with both >= 1, got shape {scores.shape}")
    if not np.isfinite(scores).all():
        raise ValueError(f"score matrix of {key!r} holds non-finite values")
    return scores


def interquartile_mean(scores: np.ndarray) -> float:
    """The interquartile mean (25% trimmed mean) of every entry of ``scores``: rliable's
    ``aggregate_iqm``, which is ``scipy.stats.trim_mean(scores, 0.25, axis=None)``, computed with
    the same NumPy operations (the same partition and mean), so the value is the same to the
    last bit (``tests/test_rlstats.py`` compares them). Written out because the bootstrap calls
    it once per replication, and scipy's argument and NaN-policy wrapper cost about 0.4 ms a
    call, most of a report's time."""
    a = np.ravel(scores)
    cut = int(0.25 * a.size)
    kept = np.partition(a, (cut, a.size - cut - 1))[cut : a.size - cut]
    return float(np.mean(kept))


def _statistic(name: Statistic):
    if name not in STATISTICS:
        raise ValueError(f"statistic must be one of {', '.join(STATISTICS)}, got {name!r}")
    # rliable's aggregate_mean: the mean over tasks of each task's mean over runs
    return interquartile_mean if name == "iqm" else (lambda x: float(np.mean(np.mean(x, axis=0))))


def _stratified_indices(shape: tuple[int, int], reps: int) -> tuple[np.ndarray, np.ndarray]:
    """The indices rliable's ``StratifiedBootstrap`` draws for ``reps`` replications of a
    ``(runs, tasks)`` matrix, all at once: rliable calls ``np.random.choice(runs, shape)`` once
    per replication, and one call of shape ``(reps, *shape)`` gives the same numbers in the same
    order (``tests/test_rlstats.py`` checks the intervals against rliable's to the last bit).
    Returns the run indices and the task indices that go with them, each ``(reps, runs, tasks)``."""
    runs = np.random.choice(shape[0], (reps, *shape), replace=True)
    return runs, np.broadcast_to(np.arange(shape[1]), runs.shape)


def _percentile_interval(replicates: np.ndarray) -> tuple[float, float]:
    """arch's percentile interval (what rliable's ``conf_int`` returns) of the replicates."""
    alpha = (1.0 - CONFIDENCE) / 2
    low, high = np.percentile(replicates, [100 * alpha, 100 * (1.0 - alpha)])
    return float(low), float(high)


def _batched(statistic: Statistic, resampled: np.ndarray) -> np.ndarray:
    """The statistic of each replication of ``(reps, runs, tasks)``, vectorised over reps."""
    if statistic == "mean":
        return resampled.mean(axis=1).mean(axis=1)
    flat = resampled.reshape(resampled.shape[0], -1)
    cut = int(0.25 * flat.shape[1])
    kept = np.partition(flat, (cut, flat.shape[1] - cut - 1), axis=1)[:, cut : flat.shape[1] - cut]
    return kept.mean(axis=1)


def _batched_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`probability_of_improvement` of each replication of ``(reps, runs, tasks)`` pairs."""
    a, b = x[:, :, None, :], y[:, None, :, :]
    per_task = (a > b).mean(axis=(1, 2)) + 0.5 * (a == b).mean(axis=(1, 2))
    return per_task.mean(axis=1)


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """``P(X > Y)`` averaged over tasks (columns): rliable's ``probability_of_improvement`` (the
    Mann-Whitney U statistic over the runs of each column, over ``n_x * n_y``, ties counting one
    half) computed for all columns at once. rliable loops over the columns in Python with one
    scipy call each, which a bootstrap of 2,000 replications per pair pays 2,000 times; the
    values are the same (``tests/test_rlstats.py`` compares them)."""
    x, y = np.asarray(scores_x)[:, None, :], np.asarray(scores_y)[None, :, :]
    per_column = (x > y).mean(axis=(0, 1)) + 0.5 * (x == y).mean(axis=(0, 1))
    return float(per_column.mean())


def run_intervals(
    scores: Mapping[str, np.ndarray], statistic: Statistic = "iqm", reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{key: (statistic, low, high)}`` of each ``(runs, tasks)`` score matrix: the mean or the
    IQM over all its entries, with the stratified-bootstrap 95% interval over runs (within each
    task). One run gives a zero-width interval: the caller says so instead of showing it.

    Args:
        scores: score matrices by key; row ``r`` is training run ``r``, column ``t`` task ``t``.
        statistic: ``"mean"`` or ``"iqm"``.
        reps: bootstrap replications.
        seed: seed of the bootstrap (the same seed gives the same intervals).
    """
    func = _statistic(statistic)
    checked = {k: _check(k, v) for k, v in scores.items()}
    out = {}
    for k, v in checked.items():  # one call each, so that a memoised matrix gives what it gave alone
        memo_key, hit = _memo("run", (v,), statistic, reps, seed)
        if hit is None:
            # rliable's get_interval_estimates, vectorised over the replications (the same draws:
            # see _stratified_indices); its per-replication loop took a minute per report
            with _seeded(seed):
                runs, tasks = _stratified_indices(v.shape, reps)
            hit = _MEMO[memo_key] = (func(v), *_percentile_interval(_batched(statistic, v[runs, tasks])))
        out[k] = hit
    return out


def improvement_interval(
    scores_x: np.ndarray, scores_y: np.ndarray, paired: bool, reps: int = DEFAULT_REPS, seed: int = 0
) -> tuple[float, float, float]:
    """``(P(X > Y), low, high)`` over runs, averaged over tasks, with its 95% interval.

    Args:
        scores_x: ``(runs_x, tasks)`` scores of X.
        scores_y: ``(runs_y, tasks)`` scores of Y, the same tasks in the same order.
        paired: row ``r`` of both is the same seed, evaluated on the same episodes (then both
            must have the same runs): the bootstrap draws the same rows of both.
        reps: bootstrap replications.
        seed: seed of the bootstrap.

    Raises:
        ValueError: the matrices do not have the same tasks, or (paired) the same runs.
    """
    x, y = _check("X", scores_x), _check("Y", scores_y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"X has {x.shape[1]} tasks and Y {y.shape[1]}: the methods must be compared on the same tasks")
    if paired and x.shape != y.shape:
        raise ValueError(f"paired runs need the same shape, got {x.shape} and {y.shape}")
    memo_key, hit = _memo("p", (x, y), paired, reps, seed)
    if hit is not None:
        return hit  # type: ignore[return-value]
    point = probability_of_improvement(x, y)
    with _seeded(seed):
        if paired:  # rliable's StratifiedBootstrap(x, y), vectorised: one draw of runs for both
            runs, tasks = _stratified_indices(x.shape, reps)
            low, high = _percentile_interval(_batched_improvement(x[runs, tasks], y[runs, tasks]))
        else:  # each method's runs drawn on their own, in turn: rliable's own bootstrap
            interval = _rliable().get_interval_estimates({"p": [x, y]}, probability_of_improvement, reps=reps,
                                                         confidence_interval_size=CONFIDENCE)[1]["p"]  # fmt: skip
            low, high = np.ravel(interval)[:2]
    _MEMO[memo_key] = (point, float(low), float(high))
    return point, float(low), float(high)


def performance_profile(scores: np.ndarray, taus: np.ndarray, reps: int = DEFAULT_REPS,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """rliable's score distribution of a ``(runs, tasks)`` matrix: the fraction of its entries
    above each tau, with the stratified-bootstrap 95% band over runs (``create_performance_profile``,
    vectorised over the replications like :func:`run_intervals`). Returns (profile, low, high)."""
    v = _check("profile", scores)
    taus = np.asarray(taus, dtype=np.float64)
    with _seeded(seed):
        runs, tasks = _stratified_indices(v.shape, reps)
    resampled = v[runs, tasks].reshape(reps, -1)
    curves = (resampled[:, :, None] > taus).mean(axis=1)  # (reps, taus)
    alpha = (1.0 - CONFIDENCE) / 2
    low, high = np.percentile(curves, [100 * alpha, 100 * (1.0 - alpha)], axis=0)
    return (v.ravel()[:, None] > taus).mean(axis=0), low, high


def evaluation_noise_interval(per_episode: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)`` of a ``(runs, episodes)`` matrix: its mean over runs of each run's
    episode mean, with the interval of a bootstrap that resamples the episodes of each run and
    keeps the runs (rliable's stratified bootstrap with the runs as strata). The evaluation noise
    alone: it says nothing of what another training run would give."""
    scores = _check("per-episode values", per_episode, "(runs, episodes)")
    library = _rliable()
    # every run weighs the same, whatever its number of episodes: the mean of the run means
    with _seeded(seed):
        point, interval = library.get_interval_estimates(
            {"e": scores.T}, lambda x: np.array([float(np.mean(np.mean(x, axis=0)))]), reps=reps,
            confidence_interval_size=CONFIDENCE)  # fmt: skip
    return float(point["e"][0]), float(interval["e"][0][0]), float(interval["e"][1][0])


def normalised(score: np.ndarray | float, random: np.ndarray | float, heuristic: np.ndarray | float) -> np.ndarray:
    """``(score - random) / (heuristic - random)``: 0 at the random policy, 1 at the heuristic,
    so that scores of different team sizes (tasks) can be pooled (as rliable normalises Atari
    games by human and random scores)."""
    score, random, heuristic = (np.asarray(v, dtype=np.float64) for v in (score, random, heuristic))
    gap = heuristic - random
    if np.any(gap == 0):
        raise ValueError("the heuristic and random references score the same: the scores cannot be normalised")
    return (score - random) / gap


LEARNED_RULE = ("a run has learned when its mean evaluation return is above the random policy's mean return "
                "on the same episodes")  # fmt: skip
"""The rule of :func:`learned`, as the results pages state it."""

LEARNED_RULE_SHORT = "runs whose mean evaluation return is above the random policy's on the same episodes"


def learned(run_return: float, random_return: float) -> bool:
    """Whether a run left the untrained level (:data:`LEARNED_RULE`). An untrained actor, or one
    whose actions saturate so that the swarm piles into a corner, scores far below uniform random
    actions (about -200 against +17 at N = 20), so the random policy on the run's own episodes is
    the line: a run above it has learned something of the task."""
    return bool(run_return > random_return)
