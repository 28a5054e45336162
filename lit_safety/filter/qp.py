"""The safety QP: argmin ||u - u_ref||² s.t. a_i·u + b_i >= 0 for every constraint i, lo <= u <= hi.

Every path first puts the problem in a scale-free form (``Scaled``): u is centred on the box and
divided by its largest half-range, and each row is divided by its norm. Tolerances are then
relative to the problem's scale, so an answer is the same for rows of norm 1e-6 or 1e6, and two
near-opposite members whose average is a = (1e-9, 0) still constrain u.

The paths:
- ``exact`` (``auto``'s choice in 2-D): the projection onto the polygon by enumeration. The
  answer lies on a line that u_ref violates, alone or where it meets another line, so the
  candidates are those projections and intersections; the closest feasible one is the answer;
- ``closed-form``: batched, for one halfspace and a box in 2-D (the averaging case);
- ``brute-force``: every active set, any dimension: the reference for a few constraints;
- ``daqp`` and the other qpsolvers back-ends: their answer is kept only if it passes a KKT check
  (non-negative multipliers by NNLS on the active rows, which accepts degenerate vertices);
  otherwise the exact path decides.

An infeasible problem never raises: it returns the fallback policy's control, with status
``infeasible``. The policies (``FALLBACKS``):
- ``brake`` (the default, chosen by the closed loop; see the docs): full braking, the reference
  steering kept, so the car stays on its road;
- ``keep-steering``: the reference steering kept, the acceleration at the bound that best
  satisfies the constraints (Σ_i a_i0);
- ``corner``: the box corner that maximises the sum of the constraint values; it steers fully
  left or right, which leaves the road, and is kept only for comparison.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from lit_safety.filter.qp_check import kkt_ok, polish, project_2d
from lit_safety.filter.qp_small import TOL, interval, one_row, project_active, scaled_rows

try:  # the 2-D path compiled at install (``_qp2d.c``); without a C compiler, the same in Python
    from lit_safety.filter import _qp2d
except ImportError:
    _qp2d = None

EXACT = ("exact", "closed-form", "brute-force")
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


@dataclass
class Scaled:
    """The QP in v = (u - centre) / scale, box rows included, every row of unit norm:
    G v + h >= 0. ``void``: a zero row with b < 0, which no control satisfies.
    """

    v_ref: np.ndarray  # [m]
    G: np.ndarray  # [n, m], n = k' + 2m (the k' non-zero constraint rows, then the box)
    h: np.ndarray  # [n]
    centre: np.ndarray
    scale: float
    void: bool

    @classmethod
    def of(cls, u_ref, A, b, lo, hi) -> Scaled:
        centre, scale = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, np.finfo(float).tiny)
        norms = np.linalg.norm(A, axis=1)
        h0 = (A @ centre + b) / scale  # a·u + b = scale a·v + a·centre + b
        keep = norms > 0
        void = bool(np.any(~keep & (b < 0)))
        m = len(u_ref)
        eye = np.eye(m)
        G = np.vstack([A[keep] / norms[keep, None], eye, -eye])
        h = np.concatenate([h0[keep] / norms[keep], (centre - lo) / scale, (hi - centre) / scale])
        return cls((u_ref - centre) / scale, G, h, centre, scale, void)

    def u(self, v: np.ndarray) -> np.ndarray:
        return self.centre + self.scale * v

    def feasible(self, v: np.ndarray, tol: float = TOL) -> bool:
        return bool(np.all(self.G @ v + self.h >= -tol))


def fallback(A: np.ndarray, u_ref: np.ndarray, lo, hi, policy: str = "brake") -> np.ndarray:
    """The control of an infeasible QP, per sample: A [..., k, m], u_ref [..., m] -> [..., m]."""
    if policy not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {policy!r}")
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    u = np.clip(np.asarray(u_ref, float), lo, hi)  # a new array
    if policy == "brake":  # every infeasible closed-loop step: the rows play no part
        u[..., 0] = lo[0]
        return u
    norms = np.linalg.norm(A, axis=-1, keepdims=True)
    pull = (np.asarray(A, float) / np.where(norms > 0, norms, 1.0)).sum(-2)  # where rows pull u
    if policy == "corner":
        return np.where(pull > 0, hi, lo) + 0 * u
    u[..., 0] = np.where(pull[..., 0] > 0, hi[0], lo[0])
    return u


def brute_force(u_ref, A, b, lo, hi, tol: float = TOL) -> np.ndarray | None:
    """Exact by enumeration in any dimension: every set of at most m active rows (scaled form)."""
    p = Scaled.of(np.asarray(u_ref, float), np.atleast_2d(A), np.atleast_1d(b), lo, hi)
    if p.void:
        return None
    m = len(p.v_ref)
    best, best_cost = None, np.inf
    for k in range(m + 1):
        for rows in itertools.combinations(range(len(p.G)), k):
            Ga, ha = p.G[list(rows)], p.h[list(rows)]
            v = p.v_ref.copy()
            if k:
                # min ||v - v_ref||² s.t. Ga v + ha = 0: v = v_ref - Gaᵀ (Ga Gaᵀ)⁻¹ (Ga v_ref + ha)
                M = Ga @ Ga.T
                if abs(np.linalg.det(M)) < 1e-12:
                    continue
                v = p.v_ref - Ga.T @ np.linalg.solve(M, Ga @ p.v_ref + ha)
            if p.feasible(v, tol):
                cost = float(((v - p.v_ref) ** 2).sum())
                if cost < best_cost - 1e-15:
                    best, best_cost = v, cost
    return None if best is None else p.u(best)


def _solve_scaled(p: Scaled, solver: str) -> np.ndarray | None:
    """v* or None (infeasible) on the scaled problem."""
    m = len(p.v_ref)
    if solver == "exact":
        return project_2d(p.v_ref, p.G, p.h) if m == 2 else _backend(p, "daqp")
    v = _backend(p, solver)
    if v is not None:  # re-solved on the rows it found active, then checked
        v = polish(p, v)
        if kkt_ok(p, v):
            return v
    return _solve_scaled(p, "exact") if solver != "daqp" or m == 2 else _brute(p)


def _backend(p: Scaled, solver: str) -> np.ndarray | None:
    import qpsolvers

    m = len(p.v_ref)
    kwargs = {"check_duality_gap": True} if solver == "proxqp" else {}
    problem = qpsolvers.Problem(2 * np.eye(m), -2 * p.v_ref, -p.G, p.h)
    sol = qpsolvers.solve_problem(problem, solver=solver, **kwargs)
    return sol.x if sol.found and sol.x is not None else None


def _brute(p: Scaled) -> np.ndarray | None:
    m = len(p.v_ref)
    k = len(p.G) - 2 * m
    # g·v + h >= 0 with v = (u - centre) / scale is g·u + (scale h - g·centre) >= 0
    u = brute_force(
        p.u(p.v_ref),
        p.G[:k],
        p.h[:k] * p.scale - p.G[:k] @ p.centre,
        p.centre - p.scale,
        p.centre + p.scale,
    )
    return None if u is None else (u - p.centre) / p.scale


def closed_form(u_ref, a, b, lo, hi, tol: float = TOL):
    """Batched exact solution for one halfspace a·u + b >= 0 and a box, in 2-D.

    In the scaled form, if the box projection of v_ref satisfies the halfspace it is the answer.
    Otherwise the halfspace is active, and the answer is the point of the segment (line ∩ box)
    nearest to the projection of v_ref onto the line. Returns u [B, 2] and status [B]
    (0 optimal, 1 infeasible). A zero row is feasible iff b >= 0.
    """
    u_ref, a, b = (
        np.atleast_2d(u_ref).astype(float),
        np.atleast_2d(a).astype(float),
        np.atleast_1d(b).astype(float),
    )
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre, scale = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, np.finfo(float).tiny)
    vlo, vhi = (lo - centre) / scale, (hi - centre) / scale
    norm = np.linalg.norm(a, axis=1)
    zero = norm == 0
    safe_norm = np.where(zero, 1.0, norm)
    g = a / safe_norm[:, None]
    c = ((a @ centre) + b) / scale / safe_norm
    v_ref = (u_ref - centre) / scale
    clipped = np.clip(v_ref, vlo, vhi)
    ok = np.where(zero, b >= 0, (g * clipped).sum(1) + c >= -tol)
    p0 = v_ref - ((g * v_ref).sum(1) + c)[:, None] * g  # projection onto g·v + c = 0
    d = np.stack([-g[:, 1], g[:, 0]], 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (vlo - p0) / d, (vhi - p0) / d
    inside = (p0 >= vlo - tol) & (p0 <= vhi + tol)
    flat = np.abs(d) <= 1e-12
    tmin = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    lo_t, hi_t = tmin.max(1), tmax.min(1)
    feasible = (lo_t <= hi_t + tol) & ~zero
    t = np.clip(0.0, lo_t, np.maximum(lo_t, hi_t))
    on_line = np.clip(p0 + t[:, None] * d, vlo, vhi)
    v = np.where(ok[:, None], clipped, on_line)
    status = np.where(ok | feasible, 0, 1)
    u = centre + scale * v
    return np.where((status == 1)[:, None], np.where(a > 0, hi, lo), u), status


_COMPILED_STATUS = ("optimal", "unconstrained", "infeasible")


def _solve_small(u_ref, A, b, lo, hi, fallback_policy: str, t0: float) -> QPResult:
    """2-D, any number of rows: compiled where ``_qp2d`` was built (the Python path's answer to
    the bit, 6-7x faster at 30 rows), else in pure Python. The compiled path leaves a non-finite
    input or an overflow (code -1) and a fallback other than braking to the Python one.
    """
    if _qp2d is not None:
        u, active = np.empty(2), np.empty(len(b), bool)
        code = _qp2d.solve_2d(u_ref, A, b, lo, hi, u, active)
        status = _COMPILED_STATUS[code] if code >= 0 else None
        if status is not None and (status != "infeasible" or fallback_policy == "brake"):
            return QPResult(u, status, active, time.perf_counter() - t0)
    return _solve_small_python(u_ref, A, b, lo, hi, fallback_policy, t0)


def _solve_small_python(u_ref, A, b, lo, hi, fallback_policy: str, t0: float) -> QPResult:
    """2-D, any number of rows, in pure Python (``qp_small.project_active``): numpy's per-call
    cost is larger than the work.
    """
    ul, Al, bl, lol, hil = u_ref.tolist(), A.tolist(), b.tolist(), lo.tolist(), hi.tolist()
    p = scaled_rows(ul, Al, bl, lol, hil)
    v, r = (None, None) if p is None else project_active(*p[:3])
    if v == "unconstrained":
        u, status = ul, "unconstrained"
    elif v is None and fallback_policy == "brake":  # ``fallback``'s, in scalars
        u, status = [lol[0], min(max(ul[1], lol[1]), hil[1])], "infeasible"
    elif v is None:
        u, status = fallback(A, u_ref, lo, hi, fallback_policy).tolist(), "infeasible"
    else:
        u, status = [p[3] + p[5] * v[0], p[4] + p[5] * v[1]], "optimal"
    if r is not None and len(p[2]) == len(bl) + 4:
        # a·u + b = |a| s (g·v + h): ``active_rows``' test on the values of the last scan
        bound = 1e-6 * (1.0 + max(abs(u[0]), abs(u[1]))) / p[5]
        active = [abs(ri) <= bound for ri in r[: len(bl)]]
    else:  # a zero row, the fallback or the enumeration: the rows themselves
        active = scalar_active_rows(Al, bl, u[0], u[1])
    return QPResult(np.array(u), status, np.array(active, bool), time.perf_counter() - t0)


def _solve_one_row(u_ref, A, b, lo, hi, fallback_policy: str, t0: float) -> QPResult:
    """One row in 2-D (the averaging aggregations' case, every closed-loop step): scalars only,
    no array round-trips (``qp_small.one_row``).
    """
    (ux, uy), ((ax, ay),), (bi,) = u_ref.tolist(), A.tolist(), b.tolist()
    x, y, status = one_row(ux, uy, ax, ay, bi, lo.tolist(), hi.tolist())
    if status == "infeasible":
        u = fallback(A, u_ref, lo, hi, fallback_policy)
        x, y = u.tolist()
    # the one row of ``scalar_active_rows``, written out: this is every closed-loop step's path,
    # and the general call (a list, zip and a loop) costs a quarter of it
    big = 1.0 + max(abs(x), abs(y))
    active = abs(ax * x + ay * y + bi) <= 1e-6 * math.hypot(ax, ay) * big
    return QPResult(np.array((x, y)), status, np.array((active,)), time.perf_counter() - t0)


def _solve_interval(u_ref, A, b, lo, hi, fallback_policy: str, t0: float) -> QPResult:
    """1-D, any number of rows, in scalars (``qp_small.interval``): every step of a closed-loop
    filter with the ``longitudinal`` metric, where daqp through qpsolvers cost 0.3-0.5 ms.
    """
    (u,), Al, bl = u_ref.tolist(), A.tolist(), b.tolist()
    x, status = interval(u, Al, bl, float(lo[0]), float(hi[0]))
    if status == "infeasible":
        (x,) = fallback(A, u_ref, lo, hi, fallback_policy).tolist()
    big = 1.0 + abs(x)
    active = [abs(ai * x + bi) <= 1e-6 * abs(ai) * big for (ai,), bi in zip(Al, bl, strict=True)]
    return QPResult(np.array([x]), status, np.array(active, bool), time.perf_counter() - t0)


def solve(u_ref, A, b, lo, hi, solver: str = "auto", fallback_policy: str = "brake") -> QPResult:
    """One QP with k >= 0 constraints (rows of A, b). ``auto``: the exact projection in 1-D and
    2-D, daqp (KKT-checked) in higher dimensions.
    """
    t0 = time.perf_counter()
    if (
        solver == "auto"
        and type(A) is np.ndarray
        and A.shape == (1, 2)
        and type(u_ref) is np.ndarray
        and u_ref.shape == (2,)
        and type(b) is np.ndarray
        and b.shape == (1,)
        and type(lo) is np.ndarray
        and type(hi) is np.ndarray
    ):
        return _solve_one_row(u_ref, A, b, lo, hi, fallback_policy, t0)
    u_ref, A, b = (
        np.asarray(u_ref, float),
        np.atleast_2d(np.asarray(A, float)),
        np.atleast_1d(np.asarray(b, float)),
    )
    A = A.reshape(len(b), len(u_ref))
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if solver == "auto" and len(u_ref) == 2:
        return _solve_small(u_ref, A, b, lo, hi, fallback_policy, t0)
    if solver == "auto" and len(u_ref) == 1:
        return _solve_interval(u_ref, A, b, lo, hi, fallback_policy, t0)
    if solver == "auto":
        solver = "exact" if len(u_ref) == 2 else "daqp"
    if solver == "closed-form" and A.shape != (1, 2):
        raise ValueError(f"the closed form takes one constraint in 2-D, got A of shape {A.shape}")
    p = Scaled.of(u_ref, A, b, lo, hi)
    if not p.void and p.feasible(p.v_ref):
        u, status = u_ref.copy(), "unconstrained"
    else:
        if p.void:
            u = None
        elif solver == "closed-form":
            uc, st = closed_form(u_ref, A, b, lo, hi)
            u = uc[0] if st[0] == 0 else None
        elif solver == "brute-force":
            u = brute_force(u_ref, A, b, lo, hi)
        else:
            v = _solve_scaled(p, solver)
            u = None if v is None else p.u(v)
        status = "optimal" if u is not None else "infeasible"
        if u is None:
            u = fallback(A, u_ref, lo, hi, fallback_policy)
    active = active_rows(A, b, u)
    return QPResult(np.asarray(u, float), status, active, time.perf_counter() - t0)


def scalar_active_rows(A, b, x: float, y: float, tol: float = 1e-6) -> list[bool]:
    """``active_rows`` in pure Python, for the 2-D scalar paths."""
    big = 1.0 + max(abs(x), abs(y))
    return [
        abs(ax * x + ay * y + bi) <= tol * math.hypot(ax, ay) * big
        for (ax, ay), bi in zip(A, b, strict=True)
    ]


def active_rows(A, b, u, tol: float = 1e-6) -> np.ndarray:
    """Rows that hold with equality at u, relative to each row's norm."""
    if len(b) == 0:
        return np.zeros(0, bool)
    norms = np.linalg.norm(A, axis=-1)
    return np.abs(A @ u + b) <= tol * np.maximum(norms, np.finfo(float).tiny) * (
        1 + np.abs(u).max()
    )
