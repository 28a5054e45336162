"""The exact 2-D projection, and the KKT certificate that decides if a back-end's answer is kept.

Both work on the scale-free problem (``qp.Scaled``: unit rows ``G v + h >= 0``, the box
included), so their tolerances are relative to the problem's scale.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from lit_safety.filter.qp_small import TOL


def project_2d(v_ref: np.ndarray, G: np.ndarray, h: np.ndarray, tol: float = TOL):
    """Exact projection of v_ref onto {v : G v + h >= 0} in 2-D (unit rows, bounded); None if empty.

    KKT: v* - v_ref = Σ μ_i g_i over active rows, μ >= 0; summing μ_i (g_i·v + h_i) at v* and
    at v_ref shows that some active row with μ_i > 0 is violated at v_ref. So v* is the projection
    onto a violated line, or the intersection of a violated line with another.
    """
    r = G @ v_ref + h
    bad = np.flatnonzero(r < -tol)
    if len(bad) == 0:
        return v_ref.copy()
    Gv, hv = G[bad], h[bad]
    proj = v_ref - r[bad, None] * Gv
    det = Gv[:, None, 0] * G[None, :, 1] - Gv[:, None, 1] * G[None, :, 0]  # [V, n]
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    # [g_i; g_j] v = [-h_i; -h_j] by Cramer's rule
    x = (-hv[:, None] * G[None, :, 1] + Gv[:, None, 1] * h[None, :]) / det
    y = (-Gv[:, None, 0] * h[None, :] + hv[:, None] * G[None, :, 0]) / det
    cand = np.concatenate([proj, np.stack([x[ok], y[ok]], 1)])
    feasible = np.all(cand @ G.T + h >= -tol, axis=1)
    if not feasible.any():
        return None
    cand = cand[feasible]
    return cand[np.argmin(((cand - v_ref) ** 2).sum(1))]


def kkt_ok(p, v: np.ndarray, tol: float = 1e-7) -> bool:
    """Is v the minimiser? Feasible, and v - v_ref = Σ μ_i g_i over its active rows with μ >= 0
    (NNLS: a degenerate vertex, with more active rows than dimensions, passes).
    """
    r = p.G @ v + p.h
    if np.any(r < -tol):
        return False
    d = v - p.v_ref
    rows = np.flatnonzero(r <= tol)
    if len(rows) == 0:
        return bool(np.linalg.norm(d) <= tol)
    _, residual = nnls(p.G[rows].T, d)
    return bool(residual <= tol * (1 + np.linalg.norm(d)))


def polish(p, v: np.ndarray, near: float = 1e-6) -> np.ndarray:
    """The exact minimiser on the rows that hold (nearly) with equality at a solver's answer."""
    rows = np.flatnonzero(np.abs(p.G @ v + p.h) <= near)
    if len(rows) == 0:
        return p.v_ref.copy()
    Ga, ha = p.G[rows], p.h[rows]
    return p.v_ref - Ga.T @ np.linalg.lstsq(Ga @ Ga.T, Ga @ p.v_ref + ha, rcond=None)[0]
