"""The statistics over training runs (rliable): against rliable's own functions to the last
bit, against values worked out by hand, and on synthetic data with a known answer (two
identical methods: P near 0.5 and intervals that cover the truth at about the nominal rate; a
known shift: detected)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ehcama.experiments import rlstats
from ehcama.experiments.rlstats import (
    evaluation_noise_interval,
    improvement_interval,
    interquartile_mean,
    learned,
    normalised,
    performance_profile,
    probability_of_improvement,
    run_intervals,
)


@pytest.fixture(autouse=True)
def _fresh_memo():
    rlstats._MEMO.clear()
    yield
    rlstats._MEMO.clear()


SHAPES = [(1, 1), (2, 1), (3, 2), (5, 1), (7, 4), (10, 1), (4, 8)]


@pytest.mark.parametrize("shape", SHAPES)
def test_run_intervals_are_rliables_to_the_last_bit(shape):
    """The vectorised bootstrap draws the indices rliable's StratifiedBootstrap draws, so the
    intervals are get_interval_estimates' own, mean and IQM."""
    from rliable import library, metrics

    rng = np.random.default_rng(sum(shape))
    scores = rng.normal(size=shape)
    for statistic, func in (("mean", metrics.aggregate_mean), ("iqm", metrics.aggregate_iqm)):
        ours = run_intervals({"a": scores}, statistic, reps=500, seed=3)["a"]
        with rlstats._seeded(3):
            point, interval = library.get_interval_estimates({"a": scores}, lambda x, f=func: np.array([f(x)]), reps=500)
        assert ours == (float(point["a"][0]), float(interval["a"][0][0]), float(interval["a"][1][0])), statistic


@pytest.mark.parametrize("shape", [(2, 1), (5, 1), (3, 3), (6, 2)])
def test_improvement_intervals_are_rliables_to_the_last_bit(shape):
    """Paired: rliable's StratifiedBootstrap over both matrices; independent: its
    get_interval_estimates on the pair (StratifiedIndependentBootstrap); the point estimate is
    its probability_of_improvement."""
    from rliable import library, metrics
    from rliable.library import StratifiedBootstrap

    rng = np.random.default_rng(shape[0])
    x = rng.integers(0, 4, size=shape).astype(float)  # integer scores: ties too
    y = rng.integers(0, 4, size=shape).astype(float)
    paired = improvement_interval(x, y, paired=True, reps=400, seed=1)
    with rlstats._seeded(1):
        ci = StratifiedBootstrap(x, y).conf_int(metrics.probability_of_improvement, reps=400, size=0.95, method="percentile")
    assert paired == pytest.approx((metrics.probability_of_improvement(x, y), *np.ravel(ci)), abs=1e-12)
    independent = improvement_interval(x, y[: max(1, shape[0] - 1)], paired=False, reps=400, seed=1)
    with rlstats._seeded(1):
        point, interval = library.get_interval_estimates({"p": [x, y[: max(1, shape[0] - 1)]]},
                                                         metrics.probability_of_improvement, reps=400)  # fmt: skip
    assert independent == pytest.approx((float(point["p"]), *np.ravel(interval["p"])), abs=1e-12)


def test_performance_profiles_are_rliables():
    from rliable import library

    scores = np.random.default_rng(4).normal(size=(5, 3))
    taus = np.linspace(-1.5, 1.5, 13)
    profile, low, high = performance_profile(scores, taus, reps=300)
    with rlstats._seeded(0):
        theirs, bands = library.create_performance_profile({"a": scores}, taus, reps=300)
    assert np.array_equal(profile, theirs["a"]) and np.array_equal(low, bands["a"][0]) and np.array_equal(high, bands["a"][1])


def test_the_vectorised_probability_equals_rliables():
    from rliable import metrics

    rng = np.random.default_rng(2)
    x = rng.integers(0, 4, size=(5, 12)).astype(float)
    y = rng.integers(0, 4, size=(3, 12)).astype(float)
    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    assert probability_of_improvement(x, x) == pytest.approx(0.5)


def test_the_lean_iqm_equals_rliables_to_the_last_bit():
    from rliable import metrics

    rng = np.random.default_rng(3)
    for shape in [(1, 1), (1, 3), (2, 2), (3, 5), (5, 100), (7, 33), (4, 1)]:
        for scores in (rng.normal(size=shape), rng.integers(0, 3, size=shape).astype(float)):  # ties too
            assert interquartile_mean(scores) == float(metrics.aggregate_iqm(scores)), shape


def test_probability_of_improvement_by_hand():
    x = np.array([[3.0], [4.0], [5.0]])  # 3 runs of one task
    y = np.array([[1.0], [4.0]])  # 2 runs
    # pairs: 3>1 3<4 | 4>1 4=4 | 5>1 5>4  -> (1 + 0 + 1 + 0.5 + 1 + 1) / 6
    p, low, high = improvement_interval(x, y, paired=False, reps=300)
    assert p == pytest.approx(4.5 / 6) and 0.0 <= low <= p <= high <= 1.0
    assert improvement_interval(x, x, paired=True, reps=100) == (0.5, 0.5, 0.5)  # a method against itself


def test_the_seed_mean_and_iqm_by_hand():
    runs = np.array([[1.0], [2.0], [3.0], [4.0], [100.0]])  # one failed-upwards outlier run
    mean, low, high = run_intervals({"r": runs}, "mean", reps=500)["r"]
    iqm = run_intervals({"r": runs}, "iqm", reps=500)["r"][0]
    assert mean == pytest.approx(22.0) and low < mean < high
    assert iqm == pytest.approx(stats.trim_mean(runs.ravel(), 0.25)) == pytest.approx(3.0)  # the middle three


def _coverage(draw, truth, interval, trials=80):
    rng = np.random.default_rng(11)
    hits = 0
    for t in range(trials):
        low, high = interval(*draw(rng), seed=t)[1:]
        hits += low <= truth <= high
    return hits / trials


def test_identical_methods_give_p_near_one_half_and_intervals_that_cover_it():
    """Two methods with the same distribution of run scores, 10 runs each, evaluated on shared
    episodes (a common per-seed effect): P is near 0.5 on average, and the 95% intervals hold 0.5
    about as often as they should (the percentile bootstrap of 10 runs covers 0.9-1.0 here)."""

    def draw(rng):
        common = rng.normal(size=(10, 1))  # the seed's episodes, shared by both methods
        return common + rng.normal(size=(10, 1)), common + rng.normal(size=(10, 1))

    points = [improvement_interval(*draw(np.random.default_rng(s)), paired=True, reps=200)[0] for s in range(40)]
    assert abs(np.mean(points) - 0.5) < 0.05
    for paired in (True, False):
        cover = _coverage(draw, 0.5, lambda x, y, seed, p=paired: improvement_interval(x, y, paired=p, reps=200, seed=seed))
        assert 0.85 <= cover <= 1.0, (paired, cover)


def test_the_seed_mean_interval_covers_the_true_mean_at_about_the_nominal_rate():
    cover = _coverage(lambda rng: (rng.normal(2.0, 1.0, size=(10, 1)),), 2.0,
                      lambda x, seed: run_intervals({"a": x}, "mean", reps=200, seed=seed)["a"])  # fmt: skip
    assert 0.85 <= cover <= 1.0, cover


def test_a_known_shift_is_detected():
    """A method better by two run-to-run standard deviations, 5 runs each: the interval of P lies
    above 0.5, paired or not; the other way round, below."""
    rng = np.random.default_rng(5)
    common = rng.normal(size=(5, 1))
    better, worse = common + 2.0 + rng.normal(0, 0.3, (5, 1)), common + rng.normal(0, 0.3, (5, 1))
    for paired in (True, False):
        p, low, _ = improvement_interval(better, worse, paired=paired, reps=500)
        assert p > 0.9 and low > 0.5, paired
        assert improvement_interval(worse, better, paired=paired, reps=500)[2] < 0.5


def test_pairing_keeps_what_shared_episodes_make_common():
    """A seed effect shared by both methods (the same episodes) widens the independent
    bootstrap's interval of a small, consistent lead more than the paired one's."""
    rng = np.random.default_rng(6)
    common = rng.normal(0, 1.0, size=(8, 1))
    a, b = common + 0.2, common + rng.normal(0, 0.01, size=(8, 1))
    paired_width = np.subtract(*improvement_interval(a, b, paired=True, reps=500)[2:0:-1])
    independent_width = np.subtract(*improvement_interval(a, b, paired=False, reps=500)[2:0:-1])
    assert paired_width <= independent_width


def test_evaluation_noise_holds_the_runs_fixed():
    """Resampling only the episodes: two runs far apart give a narrow interval around the mean of
    their means, though a bootstrap over the runs would be wide."""
    rng = np.random.default_rng(7)
    episodes = np.stack([rng.normal(0.0, 1.0, 200), rng.normal(10.0, 1.0, 200)])
    mean, low, high = evaluation_noise_interval(episodes, reps=500)
    assert mean == pytest.approx(episodes.mean(axis=1).mean())
    assert high - low < 0.6 and low < mean < high
    runs = run_intervals({"r": episodes.mean(axis=1, keepdims=True)}, "mean", reps=500)["r"]
    assert runs[2] - runs[1] > 5.0


def test_normalised_scores_and_the_learned_rule():
    assert normalised(0.2, 0.1, 0.3) == pytest.approx(0.5)
    assert normalised(np.array([0.1, 0.3]), 0.1, 0.3).tolist() == pytest.approx([0.0, 1.0])
    with pytest.raises(ValueError, match="cannot be normalised"):
        normalised(1.0, 0.5, 0.5)
    assert learned(20.0, 17.0) and not learned(-200.0, 17.0) and not learned(17.0, 17.0)


def test_bad_score_matrices_are_refused():
    with pytest.raises(ValueError, match="must be \\(runs, tasks\\)"):
        run_intervals({"a": np.ones(3)})
    with pytest.raises(ValueError, match="non-finite"):
        run_intervals({"a": np.array([[1.0, np.nan]])})
    with pytest.raises(ValueError, match="same tasks"):
        improvement_interval(np.ones((2, 3)), np.ones((2, 4)), paired=False)
    with pytest.raises(ValueError, match="paired runs need the same shape"):
        improvement_interval(np.ones((2, 1)), np.ones((3, 1)), paired=True)
    with pytest.raises(ValueError, match="statistic must be one of mean, iqm"):
        run_intervals({"a": np.ones((2, 1))}, "median")  # type: ignore[arg-type]


def test_the_same_seed_gives_the_same_intervals():
    x = np.random.default_rng(8).normal(size=(5, 1))
    first = run_intervals({"a": x}, "iqm", reps=300)
    rlstats._MEMO.clear()
    assert run_intervals({"a": x}, "iqm", reps=300) == first
    assert run_intervals({"a": x}, "iqm", reps=300, seed=1)["a"][1:] != first["a"][1:]
