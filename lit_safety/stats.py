"""Paired, clustered statistics: every claim the platform prints is decided here.

Segments of one scenario are not independent, so intervals resample whole scenarios (clusters).
The resamples are drawn once, as a counts matrix [resamples, clusters] shared by every row of a
table, so a 2000-resample interval of any row costs one matrix product. A comparison is paired:
both sides are scored on the same segments and the same resamples, and its verdict is
``holds`` (the interval lies above 0), ``fails`` (below 0) or ``not significant`` (covers 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

Z95, Z_POWER80 = 1.959964, 0.841621
HOLDS, FAILS, NOT_SIGNIFICANT = "holds", "fails", "not significant"


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pair counts b and c."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def sign_flip_p(d, n: int = 20_000, seed: int = 0) -> float:
    """Two-sided p of a paired mean difference: each sample's difference flips sign at random
    under the null. For 0/±1 differences (one pair of filters over episodes) it is McNemar's
    exact test, up to Monte Carlo error; it also takes differences averaged over replicas.
    """
    d = np.asarray(d, float)
    d = d[d != 0]
    if len(d) == 0:
        return 1.0
    signs = np.random.default_rng(seed).choice((-1.0, 1.0), size=(n, len(d)))
    hits = int((np.abs(signs @ d) >= abs(d.sum()) - 1e-9).sum())
    return min(1.0, (hits + 1) / (n + 1))


def verdict(ci: tuple[float, float]) -> str:
    lo, hi = ci
    return HOLDS if lo > 0 else FAILS if hi < 0 else NOT_SIGNIFICANT


@dataclass
class Resamples:
    """Scenario-level bootstrap: ``counts`` [n, clusters] says how often each cluster is drawn."""

    ids: np.ndarray  # cluster index per sample (segment, episode, ...)
    counts: np.ndarray  # [n, n_clusters]
    names: np.ndarray  # cluster names, in the columns' order
    # resampled balanced accuracies of named deciders (members), computed once per split
    cache: dict = field(default_factory=dict)
    _counts32_t: torch.Tensor | None = field(default=None, repr=False)  # [clusters, n]

    @classmethod
    def draw(cls, clusters, n: int = 2000, seed: int = 0) -> Resamples:
        names, ids = np.unique(np.asarray(clusters), return_inverse=True)
        rng = np.random.default_rng(seed)
        counts = rng.multinomial(len(names), np.full(len(names), 1 / len(names)), size=n)
        return cls(ids, counts.astype(np.float64), names)

    def per_cluster(self, values: np.ndarray) -> np.ndarray:
        """Sum sample values [samples, k] within each cluster -> [clusters, k]."""
        values = np.asarray(values, np.float64)
        n = len(self.names)
        return np.stack([np.bincount(self.ids, v, n) for v in values.T], 1)

    def totals(self, values: np.ndarray) -> np.ndarray:
        """Resampled totals [n, k] of per-sample values [samples, k].

        Counts of frames are integers, and so is every partial sum of counts times them: below
        2^24 float32 holds each exactly, so the product is float64's to the bit at half the
        memory that it reads.
        """
        per = self.per_cluster(values)
        bound = float(np.abs(per).max(initial=0)) * len(self.names)
        if bound < 2**24 and np.array_equal(per, np.round(per)):
            if self._counts32_t is None:
                self._counts32_t = torch.from_numpy(self.counts.T.astype(np.float32))
            # torch's product, not numpy's: the two libraries' thread pools, taking turns on
            # the same cores, each wait out the other's spinning threads (Table 1 ran 1.4x
            # slower that way on 2 cores). As per.T @ counts.T: for a few columns that layout
            # runs 2.5x faster than counts @ per, and exact integers make it the same product
            product = torch.from_numpy(per.T.astype(np.float32)) @ self._counts32_t
            return product.T.numpy().astype(np.float64)
        return self.counts @ per


def label_masks(safe) -> tuple[np.ndarray, np.ndarray]:
    """(safe, scored) of labels that are bool (all scored) or int8 with -1 for unscored frames."""
    s = np.asarray(safe)
    if s.dtype == bool:
        return s, np.ones_like(s)
    return s == 1, s >= 0


def class_accuracies(decision, safe) -> tuple[float, float]:
    """(safe accuracy, unsafe accuracy) over the scored frames; NaN for an empty class
    (``decision``: decisions, or their ``Drawn``).
    """
    tot = decision.sums if isinstance(decision, Drawn) else _confusion(decision, safe).sum(0)
    return (
        tot[0] / tot[1] if tot[1] else float("nan"),
        tot[2] / tot[3] if tot[3] else float("nan"),
    )


def _confusion(decision: np.ndarray, safe: np.ndarray) -> np.ndarray:
    """Per sample [S, 4]: correct safe, safe, correct unsafe, unsafe counts
    over its scored frames.
    """
    d = np.asarray(decision, bool)
    s, m = label_masks(safe)
    d, s, m = d.reshape(len(d), -1), s.reshape(len(s), -1), m.reshape(len(m), -1)
    # each frame's (decision, label, scored) as a code 0..7, counted per sample by one bincount
    code = d.astype(np.int64) + 2 * s + 4 * m + 8 * np.arange(len(d))[:, None]
    n = np.bincount(code.ravel(), minlength=8 * len(d)).reshape(len(d), 8)
    # scored (4+): safe called safe 7, safe 6 and 7; unsafe called unsafe 4, unsafe 4 and 5
    return np.stack([n[:, 7], n[:, 6] + n[:, 7], n[:, 4], n[:, 4] + n[:, 5]], 1).astype(float)


def _balanced(tot: np.ndarray) -> np.ndarray:
    safe = tot[..., 0] / np.maximum(tot[..., 1], 1)
    unsafe = tot[..., 2] / np.maximum(tot[..., 3], 1)
    return (safe + unsafe) / 2


def balanced_accuracy(decision, safe) -> float:
    return float(_balanced(_confusion(decision, safe).sum(0)))


def interval(draws: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` interval of the draws: ``np.quantile``'s linear method to the bit,
    by one partition (a table asks for ~460 of them; ``np.quantile`` costs 0.15 ms a call).
    """
    q = (1 - level) / 2
    draws = np.asarray(draws)
    if draws.dtype != np.float64 or draws.ndim != 1 or len(draws) < 2 or np.isnan(draws).any():
        lo, hi = np.quantile(draws, [q, 1 - q])
        return float(lo), float(hi)
    at = [(len(draws) - 1) * p for p in (q, 1 - q)]  # numpy's virtual indexes
    below = [min(math.floor(x), len(draws) - 2) for x in at]
    part = np.partition(draws, sorted({k for b in below for k in (b, b + 1)}))
    return tuple(
        _lerp(float(part[b]), float(part[b + 1]), x - b) for b, x in zip(below, at, strict=True)
    )


def _lerp(a: float, b: float, t: float) -> float:
    """Linear interpolation between neighbours from whichever end is nearer, as numpy does."""
    return b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t


@dataclass
class Drawn:
    """One decider's confusion counts resampled once ([n, 4]), for every interval and paired Δ
    of its row: a row's 2000 resamples cost one matrix product, not one per figure.
    """

    totals: np.ndarray  # [n, 4] resampled confusion counts (stats._confusion's columns)
    sums: np.ndarray  # [4] the same counts on the samples as they are

    @property
    def point(self) -> float:
        """Balanced accuracy on the samples as they are."""
        return float(_balanced(self.sums))

    @property
    def draws(self) -> np.ndarray:
        return _balanced(self.totals)

    @property
    def wrong(self) -> np.ndarray:
        """[n] resampled wrong decisions on the scored frames (the 0-1 EIR's counts)."""
        return _wrong(self.totals)


def _wrong(tot: np.ndarray) -> np.ndarray:
    """Wrong decisions from confusion counts: the safe not called safe, and the unsafe not
    called unsafe.
    """
    return tot[..., 1] - tot[..., 0] + tot[..., 3] - tot[..., 2]


def drawn_together(r: Resamples, counts: list[np.ndarray]) -> list[Drawn]:
    """Several deciders' confusion counts ([S, 4] each, on the same samples) resampled by one
    matrix product: exact integers, so each is what its own product would give. None: none.
    """
    if not counts:
        return []
    totals = r.totals(np.concatenate(counts, 1)).reshape(len(r.counts), len(counts), 4)
    return [Drawn(totals[:, j], c.sum(0)) for j, c in enumerate(counts)]


def drawn_each(r: Resamples, decisions, safe) -> list[Drawn]:
    """Each decider's ``Drawn`` (``decisions``: [D, samples, ...] on the same samples), from one
    matrix product: a whole table's rows cost what one row does.
    """
    return drawn_together(r, [_confusion(d, safe) for d in decisions])


def drawn(r: Resamples, decision, safe) -> Drawn:
    return drawn_each(r, [decision], safe)[0]


def accuracy_intervals(r: Resamples, decision, safe) -> dict[str, tuple[float, float]]:
    """Clustered 95 % intervals of safe, unsafe and balanced accuracy (``decision``: decisions,
    or their ``Drawn``).
    """
    tot = decision.totals if isinstance(decision, Drawn) else r.totals(_confusion(decision, safe))
    return {
        "safe": interval(tot[:, 0] / np.maximum(tot[:, 1], 1)),
        "unsafe": interval(tot[:, 2] / np.maximum(tot[:, 3], 1)),
        "balanced": interval(_balanced(tot)),
    }


@dataclass
class Comparison:
    """A paired difference A − B of balanced accuracy, with its clustered interval."""

    delta: float
    ci: tuple[float, float]
    se: float
    n_samples: int
    n_clusters: int

    @property
    def verdict(self) -> str:
        return verdict(self.ci)

    @property
    def mdd(self) -> float:
        """Minimum detectable difference at α = 0.05 (two-sided) and power 0.8."""
        return (Z95 + Z_POWER80) * self.se

    def as_dict(self) -> dict:
        return {
            "delta": self.delta,
            "ci": list(self.ci),
            "se": self.se,
            "verdict": self.verdict,
            "n_segments": self.n_samples,
            "n_scenarios": self.n_clusters,
            "mdd": self.mdd,
        }


def balanced_draws(r: Resamples, decision, safe, key=None) -> tuple[float, np.ndarray]:
    """Balanced accuracy and its resampled values; cached under ``key`` (a member's name).
    ``decision`` may be a ``Drawn``, resampled already.
    """
    if isinstance(decision, Drawn):
        return decision.point, decision.draws
    if key is not None and key in r.cache:
        d = r.cache[key]
    else:
        d = drawn(r, decision, safe)
        if key is not None:
            r.cache[key] = d
    return d.point, d.draws


def drawn_many(r: Resamples, decisions: np.ndarray, safe, keys: list) -> list[Drawn]:
    """``Drawn`` of several deciders ([D, samples, ...]) on the same samples, cached under
    ``keys`` (where ``balanced_draws`` reads them): those not cached yet are resampled together.
    """
    todo = [i for i, k in enumerate(keys) if k not in r.cache]
    if todo:
        made = drawn_each(r, [decisions[i] for i in todo], safe)
        for i, d in zip(todo, made, strict=True):
            r.cache[keys[i]] = d
    return [r.cache[k] for k in keys]


def paired_balanced(r: Resamples, decision_a, decision_b, safe, keys=(None, None)) -> Comparison:
    """Balanced accuracy of A minus that of B on the same samples, resampled by cluster."""
    (pa, da), (pb, db) = (
        balanced_draws(r, d, safe, k) for d, k in zip((decision_a, decision_b), keys, strict=True)
    )
    draws = da - db
    return Comparison(pa - pb, interval(draws), float(draws.std()), len(safe), len(r.names))


def paired_mean(r: Resamples, a, b) -> Comparison:
    """Mean of A minus mean of B over the same paired samples (episodes), resampled by cluster:
    a failure rate's difference for 0/1 values, a progress difference for metres.
    """
    v = np.stack([np.asarray(a, float), np.asarray(b, float), np.ones(len(a))], 1)
    tot = r.totals(v)
    draws = (tot[:, 0] - tot[:, 1]) / np.maximum(tot[:, 2], 1)
    delta = float(v[:, 0].mean() - v[:, 1].mean())
    return Comparison(delta, interval(draws), float(draws.std()), len(v), len(r.names))


def auc(score, safe) -> float:
    """ROC AUC of a score for the safe class (Mann-Whitney, ties count half)."""
    y, m = (x.ravel() for x in label_masks(safe))
    s = np.asarray(score)
    # Mann-Whitney's count from two sorts and one search: the smaller class's scores located in
    # the larger's sorted ones (1.5x faster than ranking all frames with np.unique; float32
    # scores sort in their own type, as widening keeps the order)
    s = (s if np.issubdtype(s.dtype, np.floating) else s.astype(float)).ravel()[m]
    y = y[m]
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    pos, neg = np.sort(s[y]), np.sort(s[~y])
    if n_neg <= n_pos:  # per negative: the positives above it, and half those tied with it
        below, upto = (np.searchsorted(pos, neg, side) for side in ("left", "right"))
        wins = float(n_pos * n_neg - upto.sum()) + 0.5 * float((upto - below).sum())
    else:  # per positive: the negatives below it, and half those tied with it
        below, upto = (np.searchsorted(neg, pos, side) for side in ("left", "right"))
        wins = float(below.sum()) + 0.5 * float((upto - below).sum())
    return wins / (n_pos * n_neg)


def paired_against_mean(r: Resamples, decision, safe, members: list[Drawn]) -> Comparison:
    """Balanced accuracy of an ensemble minus the mean of its members', resampled by cluster
    (``members``: each member's ``Drawn``).
    """
    pe, de = balanced_draws(r, decision, safe)
    draws = de - np.mean([m.draws for m in members], 0)
    delta = pe - float(np.mean([m.point for m in members]))
    n = len(r.ids)
    return Comparison(delta, interval(draws), float(draws.std()), n, len(r.names))


def paired_eir(r: Resamples, decision, members: list, safe) -> Comparison:
    """The 0-1 loss EIR, (mean member error - ensemble error) / mean member error, resampled
    (``decision`` and each of ``members``: decisions, or their ``Drawn``). The wrong counts are
    read off the resampled confusion counts, which the row's other figures share.
    """
    given = (decision, *members)  # those not drawn yet are drawn together, in one product
    made = iter(drawn_each(r, [d for d in given if not isinstance(d, Drawn)], safe))
    own, *theirs = (d if isinstance(d, Drawn) else next(made) for d in given)
    # the members' summed errors, not their mean: exact integers; the ratio is the same
    ensemble, total = len(theirs) * own.wrong, np.sum([m.wrong for m in theirs], 0)
    draws = (total - ensemble) / np.maximum(total, 1e-12)
    point = (len(theirs) * _wrong(own.sums), float(np.sum([_wrong(m.sums) for m in theirs])))
    delta = float((point[1] - point[0]) / point[1]) if point[1] > 0 else 0.0
    return Comparison(delta, interval(draws), float(draws.std()), len(safe), len(r.names))
