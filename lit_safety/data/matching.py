"""Control-matched frames: the action labels that the controls alone cannot predict.

A driver's controls carry part of the counterfactual label: hard acceleration and large steering
are unsafe more often than cruising, whatever the scene. A benchmark of vision must score what
the controls cannot give away. So, as for partial-input baselines (hypothesis-only models in
NLI, adversarial filtering in SWAG), the frames are stratified by a control-only model's
propensity P(unsafe | u_{t-4..t}), and within each stratum of each split as many safe as unsafe
frames are kept. On the kept frames a control-only learner is near chance; the report fits a
fresh one to show how near.

The propensity model is a gradient-boosting classifier fitted on the train split only
(cross-fitted there, five folds), with a fixed seed: the same data and splits give the same
frames. The result is cached beside the data, keyed by the labels, controls and splits.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

HISTORY = 5  # controls u_{t-4..t}
STRATA = 10
MODEL_ITERATIONS = 200  # boosting rounds of the propensity model


def scenario_positions(scenario) -> np.ndarray:
    """[frames] each frame's place in its scenario (0 at its first frame; frames in order)."""
    scenario = np.asarray(scenario)
    starts = np.r_[True, scenario[1:] != scenario[:-1]]
    return np.arange(len(scenario)) - np.flatnonzero(starts)[np.cumsum(starts) - 1]


def control_history(controls: np.ndarray, scenario: np.ndarray, k: int = HISTORY) -> np.ndarray:
    """[frames, k·m + k] past controls of the same scenario, newest first, with presence flags."""
    n = len(controls)
    position = scenario_positions(scenario)
    cols, flags = [], []
    for lag in range(k):
        rows = np.clip(np.arange(n) - lag, 0, None)
        present = position >= lag
        cols.append(np.where(present[:, None], controls[rows], 0.0))
        flags.append(present[:, None].astype(float))
    return np.concatenate([*cols, *flags], 1)


def propensity(x: np.ndarray, unsafe: np.ndarray, fit: np.ndarray, seed: int = 0) -> np.ndarray:
    """P(unsafe | x): out-of-fold on the ``fit`` rows, from a model fitted
    on all of them elsewhere.
    """
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.model_selection import StratifiedKFold

    model = lambda: HistGradientBoostingClassifier(max_iter=MODEL_ITERATIONS, random_state=seed)  # noqa: E731
    p = np.zeros(len(x))
    rows = np.flatnonzero(fit)
    if len(np.unique(unsafe[rows])) < 2:
        return np.full(len(x), float(unsafe[rows].mean()) if len(rows) else 0.5)
    folds = StratifiedKFold(5, shuffle=True, random_state=seed)
    for a, b in folds.split(rows, unsafe[rows]):
        p[rows[b]] = model().fit(x[rows[a]], unsafe[rows[a]]).predict_proba(x[rows[b]])[:, 1]
    rest = np.flatnonzero(~fit)
    if len(rest):
        p[rest] = model().fit(x[rows], unsafe[rows]).predict_proba(x[rest])[:, 1]
    return p


def frame_ranks(scenario, seed: int = 0) -> np.ndarray:
    """A fixed pseudo-random rank [F] of each frame, from its scenario and its place in it.

    The matched draw keeps the lowest-ranked frames of a stratum, and a frame's rank does not
    depend on which other frames the dataset holds: a collection grown by training episodes
    keeps the test frames whose stratum did not change (a random stream's draw shifts with every
    frame that joins or leaves a stratum).
    """
    scenario = np.asarray(scenario)
    position = scenario_positions(scenario)
    return np.array(
        [
            int.from_bytes(hashlib.blake2b(f"{seed}|{s}|{i}".encode(), digest_size=8).digest())
            for s, i in zip(scenario.tolist(), position.tolist(), strict=True)
        ],
        dtype=np.uint64,
    )


def matched_frames(controls, scenario, split, unsafe, seed: int = 0, strata: int = STRATA):
    """Kept frames [F] bool: per split and propensity stratum, equal numbers of safe and unsafe
    (the class with more frames keeps its lowest-ranked ones, ``frame_ranks``).
    """
    split = np.asarray(split, dtype=object)
    p = propensity(
        control_history(np.asarray(controls, float), np.asarray(scenario)),
        unsafe,
        split == "train",
        seed,
    )
    rank = frame_ranks(scenario, seed)
    keep = np.zeros(len(p), bool)
    for name in sorted({s for s in split if s is not None}):
        rows = np.flatnonzero(split == name)
        edges = np.quantile(p[rows], np.linspace(0, 1, strata + 1)[1:-1])
        stratum = np.digitize(p[rows], edges)
        for k in range(strata):
            pos, neg = (rows[(stratum == k) & (unsafe[rows] == c)] for c in (True, False))
            n = min(len(pos), len(neg))
            keep[pos[np.argsort(rank[pos], kind="stable")[:n]]] = True
            keep[neg[np.argsort(rank[neg], kind="stable")[:n]]] = True
        if not keep[rows].any():  # one class only: nothing to balance, every frame scored
            keep[rows] = True
    return keep


def cached_matched_frames(cache_dir: Path, controls, scenario, split, unsafe, seed: int = 0):
    """``matched_frames`` through a file keyed by everything it depends on (atomic write)."""
    h = hashlib.sha256()
    for part in (
        controls,
        unsafe.astype(np.uint8),
        np.asarray([str(s) for s in split]).astype("U"),
        np.asarray(scenario).astype("U"),
    ):
        h.update(np.ascontiguousarray(part).tobytes())
    h.update(f"{seed}|{HISTORY}|{STRATA}|{MODEL_ITERATIONS}|ranked".encode())
    path = Path(cache_dir) / f"matched-{h.hexdigest()[:16]}.npy"
    if path.exists():
        return np.load(path, allow_pickle=False)
    keep = matched_frames(controls, scenario, split, unsafe, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, keep)
    os.replace(tmp, path)
    return keep
