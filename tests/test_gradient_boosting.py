"""The baselines' fast weighted binning gives scikit-learn's own bin edges, so the same trees."""

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.ensemble._hist_gradient_boosting import binning

from lit_safety import gradient_boosting
from lit_safety.gradient_boosting import _make_thresholds, fast_binning, fit


def columns(seed: int, count: int):
    """Columns of many kinds: scales from 1e-3 to 1e3, ties, a block of zeros; class-balance
    weights (two values) and arbitrary positive ones.
    """
    rng = np.random.default_rng(seed)
    for trial in range(count):
        n = int(rng.integers(260, 4000))
        x = rng.normal(size=n) * 10.0 ** rng.integers(-3, 4)
        if trial % 3 == 0:
            x = np.round(x * 20) / 20
        if trial % 5 == 0:
            x[: n // 2] = 0.0
        if trial % 2:
            w = np.where(rng.random(n) < rng.random(), 1 + rng.random(), 0.3)
        else:
            w = rng.random(n) + 0.01
        yield x, w


def test_edges_equal_scikit_learns_to_the_bit():
    ours = _make_thresholds(binning._find_binning_thresholds, binning.ALMOST_INF)
    for x, w in columns(0, 25):
        expected = binning._find_binning_thresholds(x, 255, sample_weight=w)
        assert np.array_equal(ours(x, 255, sample_weight=w), expected)


def test_the_fast_path_is_taken_and_the_rest_goes_to_scikit_learn(monkeypatch):
    calls = []
    real = gradient_boosting._weighted_edges
    monkeypatch.setattr(
        gradient_boosting, "_weighted_edges", lambda *a: calls.append(1) or real(*a)
    )
    ours = _make_thresholds(binning._find_binning_thresholds, binning.ALMOST_INF)
    rng = np.random.default_rng(1)
    x, w = rng.normal(size=2000), np.where(rng.random(2000) < 0.3, 1.6, 0.7)
    ours(x, 255, sample_weight=w)
    assert calls == [1]
    for col, weight in (
        (x, None),  # unweighted: numpy's percentile
        (x, np.where(np.arange(len(x)) % 7 == 0, 0.0, w)),  # a zero weight
        (np.where(np.arange(len(x)) % 9 == 0, np.nan, x), w),  # missing values
        (np.round(x), w),  # few distinct values: midpoints
    ):
        expected = binning._find_binning_thresholds(col, 255, sample_weight=weight)
        assert np.array_equal(ours(col, 255, sample_weight=weight), expected)
    assert calls == [1]


@pytest.mark.parametrize("features", [3, 12])
def test_a_balanced_fit_gives_the_same_model(features):
    rng = np.random.default_rng(features)
    x = rng.normal(size=(1500, features))
    y = x[:, 0] + 0.5 * x[:, 1] ** 2 + 0.3 * rng.normal(size=1500) > 0.8  # imbalanced
    settings = dict(max_iter=30, class_weight="balanced", random_state=0)
    plain = HistGradientBoostingClassifier(**settings).fit(x, y)
    fast = fit(HistGradientBoostingClassifier(**settings), x, y)
    assert np.array_equal(plain.predict_proba(x), fast.predict_proba(x))
    edges = plain._bin_mapper.bin_thresholds_, fast._bin_mapper.bin_thresholds_
    for a, b in zip(*edges, strict=True):
        assert np.array_equal(a, b)


def test_scikit_learns_binning_is_restored():
    original = binning._find_binning_thresholds
    with pytest.raises(RuntimeError), fast_binning():
        assert binning._find_binning_thresholds is not original
        raise RuntimeError
    assert binning._find_binning_thresholds is original
