"""scikit-learn's gradient boosting, fitted with its weighted binning done as arrays.

With sample weights (every baseline fits with ``class_weight="balanced"``), scikit-learn 1.9
finds each feature's 255 bin edges by 254 calls of ``_weighted_percentile``, an argsort and an
array-API round-trip each: about 36 ms a feature, and 48 of the 65 s that the demo's baselines
spent fitting (AMD EPYC Zen 3, 2 cores, 2026-12-22). ``fit`` swaps in the same arithmetic over all
edges at once while it fits. The edges are equal to the bit (``tests/test_gradient_boosting.py``
compares them with scikit-learn's own), so the trees and every baseline's figures are the same.
Anything else (no weights, a zero weight, a NaN, few distinct values) goes to scikit-learn's code.
"""

from __future__ import annotations

import contextlib

import numpy as np


def _weighted_edges(x: np.ndarray, w: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """``_weighted_percentile(x, w, ranks, average=True)`` for 1-D ``x`` and positive ``w``:
    the same operations in the same order, each over every rank at once.
    """
    array = x.reshape(-1, 1)
    sorted_idx = np.argsort(array, axis=0)[:, 0]
    cdf = np.cumsum(w.reshape(-1, 1)[sorted_idx, 0])
    total = cdf[-1:]
    rank = ranks / 100 * total
    at_zero = rank == 0
    rank[at_zero] = np.nextafter(rank[at_zero], rank[at_zero] + 1)
    last = len(x) - 1
    index = np.clip(np.searchsorted(cdf, rank), 0, last)
    lower = x[sorted_idx[index]]
    upper = x[sorted_idx[np.clip(index + 1, 0, last)]]
    above = (cdf[index] - rank) > np.finfo(np.float64).eps
    return np.where(above, lower, (lower + upper) / 2)


def _make_thresholds(original, almost_inf: float):
    def thresholds(col_data, max_bins, sample_weight=None):
        if (
            sample_weight is None
            or col_data.dtype != np.float64
            or np.isnan(col_data).any()
            or not (np.asarray(sample_weight) > 0).all()
        ):
            return original(col_data, max_bins, sample_weight=sample_weight)
        order = np.argsort(col_data)
        x, w = col_data[order], np.asarray(sample_weight, np.float64)[order]
        if len(np.unique(x)) <= max_bins:
            return original(col_data, max_bins, sample_weight=sample_weight)
        edges = _weighted_edges(x, w, np.linspace(0, 100, num=max_bins + 1)[1:-1])
        distinct = np.unique(edges)
        if distinct.shape[0] != edges.shape[0]:
            edges = distinct
        np.clip(edges, a_min=None, a_max=almost_inf, out=edges)
        return edges

    return thresholds


@contextlib.contextmanager
def fast_binning():
    """While inside, scikit-learn's gradient boosting bins weighted features as arrays. Where
    its private binning module is not the one this was written against, nothing changes.
    """
    try:
        from sklearn.ensemble._hist_gradient_boosting import binning
    except ImportError:
        yield
        return
    original = getattr(binning, "_find_binning_thresholds", None)
    almost_inf = getattr(binning, "ALMOST_INF", None)
    if original is None or almost_inf is None:
        yield
        return
    binning._find_binning_thresholds = _make_thresholds(original, almost_inf)
    try:
        yield
    finally:
        binning._find_binning_thresholds = original


def fit(model, x: np.ndarray, y: np.ndarray, **kwargs):
    """``model.fit(x, y)`` inside ``fast_binning``; returns the fitted model."""
    with fast_binning():
        return model.fit(x, y, **kwargs)
