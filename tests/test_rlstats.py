"""The few-seed statistics (rliable): IQM with stratified-bootstrap intervals and the
probability of improvement, against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ehcama.experiments.rlstats import (
    improvement_probabilities,
    interquartile_mean,
    iqm_intervals,
    probability_of_improvement,
)


def test_iqm_is_the_mean_of_the_middle_half_over_seeds_and_episodes():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(5, 40))
    scores[0, :4] = 1e6  # outliers the IQM ignores
    (iqm, low, high) = iqm_intervals({"a": scores}, reps=500)["a"]
    assert iqm == pytest.approx(stats.trim_mean(scores.ravel(), 0.25))
    assert low <= iqm <= high
    assert abs(iqm) < 0.5  # the outliers did not move it
    # the same seed gives the same interval, another seed another one
    assert iqm_intervals({"a": scores}, reps=500)["a"] == (iqm, low, high)
    assert iqm_intervals({"a": scores}, reps=500, seed=1)["a"][1:] != (low, high)


def test_probability_of_improvement_by_hand():
    x = np.array([[3.0, 1.0], [4.0, 2.0], [5.0, 0.0]])  # 3 seeds, 2 episodes
    y = np.array([[1.0, 1.5], [2.0, 0.5]])  # 2 seeds, same 2 episodes
    # episode 0: every x beats every y -> 1; episode 1: pairs (1>1.5 no, 1>0.5 yes, 2>.. yes yes, 0 no no) -> 3/6
    (p, low, high) = improvement_probabilities(x, {"y": y}, reps=500)["y"]
    assert p == pytest.approx((1.0 + 0.5) / 2)
    assert 0.0 <= low <= p <= high <= 1.0
    same = improvement_probabilities(x, {"x": x}, reps=200)["x"]
    assert same[0] == pytest.approx(0.5)


def test_clear_differences_have_intervals_away_from_one_half():
    rng = np.random.default_rng(1)
    better = rng.normal(1.0, 0.1, size=(5, 8))
    worse = rng.normal(0.0, 0.1, size=(5, 8))
    p, low, _ = improvement_probabilities(better, {"worse": worse}, reps=200)["worse"]
    assert p > 0.99 and low > 0.9


def test_bad_score_matrices_are_refused():
    with pytest.raises(ValueError, match="must be \\(seeds, episodes\\)"):
        iqm_intervals({"a": np.ones(3)})
    with pytest.raises(ValueError, match="non-finite"):
        iqm_intervals({"a": np.array([[1.0, np.nan]])})
    with pytest.raises(ValueError, match="same episodes"):
        improvement_probabilities(np.ones((2, 3)), {"b": np.ones((2, 4))})


def test_the_vectorised_probability_equals_rliables():
    from rliable import metrics

    rng = np.random.default_rng(2)
    x = rng.integers(0, 4, size=(5, 12)).astype(float)  # integer scores: ties in many columns
    y = rng.integers(0, 4, size=(3, 12)).astype(float)
    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    assert probability_of_improvement(x, x) == pytest.approx(0.5)


def test_the_lean_iqm_equals_rliables_to_the_last_bit():
    from rliable import metrics

    rng = np.random.default_rng(3)
    shapes = [(1, 1), (1, 3), (2, 2), (3, 5), (5, 100), (7, 33), (4, 1)]
    for shape in shapes:
        for scores in (rng.normal(size=shape), rng.integers(0, 3, size=shape).astype(float)):  # ties too
            assert interquartile_mean(scores) == float(metrics.aggregate_iqm(scores)), shape
