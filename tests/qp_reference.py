"""An exact reference for the 2-D safety QP, written apart from ``lit_safety.filter.qp``, and the
random instances (with their degenerate cases) that the tests and ``make bench`` check it on.

The reference enumerates every candidate of a polygon projection (each line's projection and
every pairwise intersection), batched over instances, in the same scale-free form: controls
centred on the box and divided by its largest half-range, rows of unit norm.
"""

from __future__ import annotations

import numpy as np

LO, HI = np.array([-5.0, -0.8]), np.array([5.0, 0.8])
KINDS = ("random", "vertex", "duplicate", "weak", "cancelling", "parallel")


def reference(u_ref, A, b, lo, hi, tol: float = 1e-9):
    """u* [B, 2] (NaN where infeasible) for B instances of k rows: A [B, k, 2], b [B, k]."""
    n_batch, k, _ = A.shape
    centre, scale = (lo + hi) / 2, np.max(hi - lo) / 2
    norms = np.linalg.norm(A, axis=2)
    void = np.any((norms == 0) & (b < 0), axis=1)
    g = A / np.where(norms > 0, norms, 1.0)[..., None]
    c = np.where(norms > 0, (A @ centre + b) / scale / np.where(norms > 0, norms, 1.0), 1.0)
    box_g = np.array([[1.0, 0], [0, 1], [-1, 0], [0, -1]])
    box_h = np.concatenate([(centre - lo) / scale, (hi - centre) / scale])
    G = np.concatenate([g, np.broadcast_to(box_g, (n_batch, 4, 2))], 1)
    h = np.concatenate([c, np.broadcast_to(box_h, (n_batch, 4))], 1)
    v = (u_ref - centre) / scale
    r = np.einsum("bnm,bm->bn", G, v) + h
    proj = v[:, None] - r[..., None] * G  # [B, n, 2]
    i, j = np.triu_indices(G.shape[1], 1)
    gi, gj, hi_, hj = G[:, i], G[:, j], h[:, i], h[:, j]
    det = gi[..., 0] * gj[..., 1] - gi[..., 1] * gj[..., 0]
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    x = (-hi_ * gj[..., 1] + gi[..., 1] * hj) / det
    y = (-gi[..., 0] * hj + hi_ * gj[..., 0]) / det
    vert = np.where(ok[..., None], np.stack([x, y], -1), np.nan)
    cand = np.concatenate([v[:, None], proj, vert], 1)  # [B, C, 2]
    feasible = np.all(np.einsum("bcm,bnm->bcn", cand, G) + h[:, None] >= -tol, axis=2)
    cost = np.where(feasible, ((cand - v[:, None]) ** 2).sum(-1), np.inf)
    best = np.argmin(cost, axis=1)
    out = centre + scale * cand[np.arange(n_batch), best]
    out[~np.isfinite(cost.min(1)) | void] = np.nan
    return out


def instances(n: int, k: int, kind: str, rng: np.random.Generator, scales: bool = True):
    """u_ref [n, 2], A [n, k, 2], b [n, k] on the box (LO, HI) scaled by 10^U(-6, 6) if ``scales``.

    ``vertex``: three or more rows through one point (degenerate vertices); ``duplicate``: a row
    repeated at another scale; ``weak``: a row of norm 1e-5 next to ordinary ones; ``cancelling``:
    the average of two near-opposite members; ``parallel``: rows with the same normal.
    """
    s = 10.0 ** rng.uniform(-6, 6, n) if scales else np.ones(n)
    u = rng.uniform(-1.4, 1.4, (n, 2)) * HI
    A = rng.normal(size=(n, k, 2)) * 10.0 ** rng.uniform(-3, 3, (n, k, 1))
    point = rng.uniform(-1.2, 1.2, (n, 1, 2)) * HI  # a point the rows pass near or through
    b = -(A * point).sum(-1) + rng.normal(size=(n, k)) * np.linalg.norm(A, axis=2)
    if kind == "vertex":
        b = -(A * point).sum(-1)
    elif kind == "duplicate" and k > 1:
        A[:, 1] = A[:, 0] * 10.0 ** rng.uniform(-4, 4, (n, 1))
        b[:, 1] = b[:, 0] * np.linalg.norm(A[:, 1], axis=1) / np.linalg.norm(A[:, 0], axis=1)
    elif kind == "weak":
        A[:, 0] *= 1e-5 / np.linalg.norm(A[:, 0], axis=1, keepdims=True)
        b[:, 0] = -(A[:, 0] * point[:, 0]).sum(-1) + rng.normal(size=n) * 1e-5
    elif kind == "cancelling":
        base = rng.normal(size=(n, 1, 2))
        eps = 10.0 ** rng.uniform(-12, -6, (n, 1, 1))
        A = (base * eps + rng.normal(size=(n, k, 2)) * eps * 0.3) * 10.0 ** rng.uniform(
            -3, 3, (n, 1, 1)
        )
        b = -(A * point).sum(-1) + rng.normal(size=(n, k)) * np.linalg.norm(A, axis=2) * 0.5
    elif kind == "parallel":
        A = A[:, :1] * rng.choice([-1.0, 1.0], (n, k, 1)) * 10.0 ** rng.uniform(-3, 3, (n, k, 1))
        b = -(A * point).sum(-1) + rng.normal(size=(n, k)) * np.linalg.norm(A, axis=2)
    return u * s[:, None], A, b * s[:, None], s


def disagreements(u, ref, scale: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(wrong answers, wrong verdicts): per instance, an answer more than ``tol`` of the box's
    half-range away from the reference, or feasible where it is infeasible (or the converse)."""
    infeasible_ref, infeasible_u = np.isnan(ref).any(1), np.isnan(u).any(1)
    verdict = infeasible_ref != infeasible_u
    both = ~infeasible_ref & ~infeasible_u
    half = np.max(HI - LO) / 2 * scale
    wrong = np.zeros(len(u), bool)
    wrong[both] = np.abs(u[both] - ref[both]).max(1) > tol * half[both]
    return wrong, verdict
