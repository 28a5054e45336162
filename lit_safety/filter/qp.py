"""The safety QP: argmin ||u - u_ref||² s.t. a_i·u + b_i >= 0 for every constraint i, lo <= u <= hi.

Three ways to solve it:
- ``closed-form``: exact, batched, for one halfspace and a box in 2-D (the averaging case);
- ``daqp`` (default for several constraints) and the other qpsolvers back-ends, which must be
  checked against an exact reference (proxqp's default settings return wrong answers on about
  10 % of such small problems);
- ``brute_force``: every active set, exact for a few constraints; the tests' reference.

An infeasible problem never raises: it returns the fallback policy's control, with status
``infeasible``. The policies (``FALLBACKS``):
- ``brake`` (the default, chosen by the closed loop; see the README): full braking, the reference
  steering kept, so the car stays on its road;
- ``keep-steering``: the reference steering kept, the acceleration at the bound that best
  satisfies the constraints (Σ_i a_i0);
- ``corner``: the box corner that maximises the sum of the constraint values; it steers fully
  left or right, which leaves the road, and is kept only for comparison.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

EXACT = ("closed-form", "brute-force")
AGGREGATIONS = ("member", "average", "majority", "consensus")
FALLBACKS = ("brake", "keep-steering", "corner")


def available_solvers() -> list[str]:
    """The exact paths and every qpsolvers back-end installed here."""
    import qpsolvers

    return ["auto", *EXACT, *sorted(qpsolvers.available_solvers)]


@dataclass
class QPResult:
    u: np.ndarray  # [m]
    status: str  # "optimal", "unconstrained" (u_ref kept), "infeasible" (fallback)
    active: np.ndarray  # [k] bool: constraints that hold with equality at u
    seconds: float


def fallback(A: np.ndarray, u_ref: np.ndarray, lo, hi, policy: str = "brake") -> np.ndarray:
    """The control of an infeasible QP, per sample: A [..., k, m], u_ref [..., m] -> [..., m]."""
    if policy not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {policy!r}")
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pull = np.asarray(A, float).sum(-2)  # Σ_i a_i: where the constraints pull u
    if policy == "corner":
        return np.where(pull > 0, hi, lo) + 0 * np.asarray(u_ref, float)
    u = np.clip(np.asarray(u_ref, float), lo, hi).copy()
    u[..., 0] = lo[0] if policy == "brake" else np.where(pull[..., 0] > 0, hi[0], lo[0])
    return u


def closed_form(u_ref, a, b, lo, hi, tol: float = 1e-9):
    """Batched exact solution for one halfspace a·u + b >= 0 and a box, in 2-D.

    If the box projection of u_ref satisfies the halfspace it is the answer. Otherwise the
    halfspace is active, and the answer is the point of the segment (line ∩ box) nearest to the
    projection of u_ref onto the line. Returns u [B, 2] and status [B] (0 optimal, 1 infeasible).
    """
    u_ref, a, b = (
        np.atleast_2d(u_ref).astype(float),
        np.atleast_2d(a).astype(float),
        np.atleast_1d(b).astype(float),
    )
    lo, hi = np.broadcast_to(lo, u_ref.shape), np.broadcast_to(hi, u_ref.shape)
    clipped = np.clip(u_ref, lo, hi)
    ok = (a * clipped).sum(1) + b >= -tol
    norm2 = (a * a).sum(1)
    safe_norm = np.where(norm2 > 0, norm2, 1.0)
    p0 = u_ref - (((a * u_ref).sum(1) + b) / safe_norm)[:, None] * a  # projection onto a·u + b = 0
    d = np.stack([-a[:, 1], a[:, 0]], 1) / np.sqrt(safe_norm)[:, None]
    # t range keeping p0 + t d inside the box, per axis
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - p0) / d, (hi - p0) / d
    tmin = np.where(
        np.abs(d) > 1e-12,
        np.minimum(t1, t2),
        np.where((p0 >= lo - tol) & (p0 <= hi + tol), -np.inf, np.inf),
    )
    tmax = np.where(
        np.abs(d) > 1e-12,
        np.maximum(t1, t2),
        np.where((p0 >= lo - tol) & (p0 <= hi + tol), np.inf, -np.inf),
    )
    lo_t, hi_t = tmin.max(1), tmax.min(1)
    feasible = (lo_t <= hi_t + tol) & (norm2 > 0)
    t = np.clip(0.0, lo_t, hi_t)
    on_line = np.clip(p0 + t[:, None] * d, lo, hi)
    fb = np.where(a > 0, hi, lo)
    u = np.where(ok[:, None], clipped, np.where(feasible[:, None], on_line, fb))
    status = np.where(ok | feasible, 0, 1)
    return u, status


def brute_force(u_ref, A, b, lo, hi, tol: float = 1e-9) -> np.ndarray | None:
    """Exact by enumeration: every set of at most m active rows of [A; I; -I]."""
    m = len(u_ref)
    G = np.vstack([A, np.eye(m), -np.eye(m)])  # G u + h >= 0
    h = np.concatenate([b, -lo, hi])
    best, best_cost = None, np.inf
    for k in range(m + 1):
        for rows in itertools.combinations(range(len(G)), k):
            Ga, ha = G[list(rows)], h[list(rows)]
            if k:
                # min ||u - u_ref||² s.t. Ga u + ha = 0: u = u_ref - Gaᵀ (Ga Gaᵀ)⁻¹ (Ga u_ref + ha)
                M = Ga @ Ga.T
                if abs(np.linalg.det(M)) < 1e-12:
                    continue
                u = u_ref - Ga.T @ np.linalg.solve(M, Ga @ u_ref + ha)
            else:
                u = u_ref.copy()
            if np.all(G @ u + h >= -tol):
                cost = float(((u - u_ref) ** 2).sum())
                if cost < best_cost - 1e-12:
                    best, best_cost = u, cost
    return best


def polish(u, u_ref, A, b, lo, hi, tol: float = 1e-5) -> np.ndarray | None:
    """Re-solve exactly on the active set a solver found; None if that set is not optimal (KKT)."""
    m = len(u_ref)
    G = np.vstack([A, np.eye(m), -np.eye(m)])
    h = np.concatenate([b, -lo, hi])
    rows = np.flatnonzero(np.abs(G @ u + h) < 1e-4)
    if len(rows) == 0:
        exact = u_ref.copy()
        mu = np.zeros(0)
    else:
        Ga, ha = G[rows], h[rows]
        exact = u_ref - Ga.T @ np.linalg.lstsq(Ga @ Ga.T, Ga @ u_ref + ha, rcond=None)[0]
        mu = np.linalg.lstsq(Ga.T, 2 * (exact - u_ref), rcond=None)[0]
    if np.all(G @ exact + h >= -tol) and np.all(mu >= -tol):
        return exact
    return None


def solve(u_ref, A, b, lo, hi, solver: str = "daqp", fallback_policy: str = "brake") -> QPResult:
    """One QP with k >= 0 constraints (rows of A, b). ``auto``: the closed form where it fits, else daqp."""
    t0 = time.perf_counter()
    u_ref, A, b = (
        np.asarray(u_ref, float),
        np.atleast_2d(np.asarray(A, float)),
        np.atleast_1d(np.asarray(b, float)),
    )
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if solver == "auto":
        solver = "closed-form" if A.shape == (1, 2) else "daqp"
    if len(b) == 0 or (
        np.all(A @ np.clip(u_ref, lo, hi) + b >= 0) and np.all((u_ref >= lo) & (u_ref <= hi))
    ):
        u, status = np.clip(u_ref, lo, hi), "unconstrained"
    elif solver == "closed-form":
        if A.shape != (1, 2):
            raise ValueError(
                f"the closed form takes one constraint in 2-D, got A of shape {A.shape}"
            )
        u, st = closed_form(u_ref, A, b, lo, hi)
        u, status = u[0], "optimal" if st[0] == 0 else "infeasible"
    elif solver == "brute-force":
        u = brute_force(u_ref, A, b, lo, hi)
        status = "optimal" if u is not None else "infeasible"
    else:
        import qpsolvers

        m = len(u_ref)
        kwargs = {"check_duality_gap": True} if solver == "proxqp" else {}
        problem = qpsolvers.Problem(2 * np.eye(m), -2 * u_ref, -A, b, lb=lo, ub=hi)
        sol = qpsolvers.solve_problem(problem, solver=solver, **kwargs)
        u = sol.x if sol.found and sol.x is not None else None
        if u is not None:  # a solver may say SOLVED at a point that is not the optimum: check it
            u = polish(u, u_ref, A, b, lo, hi)
        if (
            u is None and solver != "daqp"
        ):  # or wrongly say infeasible: daqp, checked exact, decides
            return solve(u_ref, A, b, lo, hi, "daqp", fallback_policy)
        status = "optimal" if u is not None else "infeasible"
    if u is None or status == "infeasible":
        u = fallback(A, u_ref, lo, hi, fallback_policy)
    active = np.abs(A @ u + b) < 1e-6 if len(b) else np.zeros(0, bool)
    return QPResult(np.asarray(u, float), status, active, time.perf_counter() - t0)
