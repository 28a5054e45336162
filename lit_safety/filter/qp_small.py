"""The exact 1-D and 2-D safety QPs in pure Python, for a few rows: numpy's per-call cost is larger
than the work there. The same scale-free form and candidate enumeration as ``qp.Scaled`` and
``qp_check.project_2d`` (see their docstrings for why the candidates suffice).
"""

from __future__ import annotations

import math

TOL = 1e-9  # on a unit-norm row, in box-scaled controls
TINY = 2.2250738585072014e-308  # the smallest normal float: the scale of a box of zero size


def scaled_rows(u_ref, A, b, lo, hi):
    """``Scaled`` in pure Python for 2-D: (vx, vy, rows, cx, cy, scale), or None for a void zero
    row. A zero row that holds (b >= 0) is left out of ``rows``.
    """
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    s = max((hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, TINY)
    hypot = math.hypot
    rows = [
        (ax / n, ay / n, (ax * cx + ay * cy + bi) / s / n)
        for (ax, ay), bi in zip(A, b, strict=True)
        if (n := hypot(ax, ay)) != 0.0
    ]
    if len(rows) < len(b):  # a zero row: void where it asks b >= 0 of a negative b
        if any(ax == ay == 0.0 and bi < 0 for (ax, ay), bi in zip(A, b, strict=True)):
            return None
    rows += [
        (1.0, 0.0, (cx - lo[0]) / s),
        (0.0, 1.0, (cy - lo[1]) / s),
        (-1.0, 0.0, (hi[0] - cx) / s),
        (0.0, -1.0, (hi[1] - cy) / s),
    ]
    return (u_ref[0] - cx) / s, (u_ref[1] - cy) / s, rows, cx, cy, s


def project_rows(vx, vy, rows, tol=TOL):
    """``project_2d`` in pure Python: (x, y), "unconstrained" (v_ref is feasible) or None."""
    r = [gx * vx + gy * vy + h for gx, gy, h in rows]
    bad = [i for i, ri in enumerate(r) if ri < -tol]
    if not bad:
        return "unconstrained"
    best, best_c = None, math.inf

    def feasible(x, y):
        for gx, gy, h in rows:
            if gx * x + gy * y + h < -tol:
                return False
        return True

    for i in bad:
        gx, gy, h = rows[i]
        ri = r[i]
        px, py = vx - ri * gx, vy - ri * gy
        c = ri * ri
        if c < best_c and feasible(px, py):
            best, best_c = (px, py), c
        for gxj, gyj, hj in rows:
            det = gx * gyj - gy * gxj
            if -1e-12 <= det <= 1e-12:
                continue
            x = (-h * gyj + gy * hj) / det
            y = (-gx * hj + h * gxj) / det
            c = (x - vx) ** 2 + (y - vy) ** 2
            if c < best_c and feasible(x, y):
                best, best_c = (x, y), c
    return best


def _axis(p, d, low, high, tol):
    """The range of t for which p + t d lies in [low, high]; None where no t does."""
    if -1e-12 <= d <= 1e-12:
        return (-math.inf, math.inf) if low - tol <= p <= high + tol else None
    t1, t2 = (low - p) / d, (high - p) / d
    return (t1, t2) if t1 <= t2 else (t2, t1)


def one_row(ux, uy, ax, ay, b, lo, hi, tol=TOL):
    """One halfspace a·u + b >= 0 and the box, in 2-D, exactly, in scalars: ``closed_form`` for
    one sample. In the scaled form, the box projection of v_ref is the answer if it satisfies the
    halfspace; otherwise the halfspace is active and the answer is the point of the segment
    (line ∩ box) nearest the projection of v_ref onto the line. Returns (x, y, status), status
    "unconstrained", "optimal" or "infeasible" (then x, y are None).
    """
    lox, loy, hix, hiy = lo[0], lo[1], hi[0], hi[1]
    cx, cy = (lox + hix) / 2, (loy + hiy) / 2
    s = (hix - lox) / 2 if hix - lox >= hiy - loy else (hiy - loy) / 2
    if s <= 0.0:
        s = TINY
    lx, ly, hx, hy = (lox - cx) / s, (loy - cy) / s, (hix - cx) / s, (hiy - cy) / s
    vx, vy = (ux - cx) / s, (uy - cy) / s
    qx = lx if vx < lx else hx if vx > hx else vx  # the box projection of v_ref
    qy = ly if vy < ly else hy if vy > hy else vy
    inside = qx == vx and qy == vy
    n = math.hypot(ax, ay)
    if n == 0.0:
        if b < 0:
            return None, None, "infeasible"
        return (ux, uy, "unconstrained") if inside else (cx + s * qx, cy + s * qy, "optimal")
    gx, gy, h = ax / n, ay / n, (ax * cx + ay * cy + b) / s / n
    r = gx * vx + gy * vy + h
    if inside and r >= -tol:
        return ux, uy, "unconstrained"
    if gx * qx + gy * qy + h >= -tol:
        return cx + s * qx, cy + s * qy, "optimal"
    px, py = vx - r * gx, vy - r * gy  # the projection onto g·v + h = 0, along d = (-gy, gx)
    ex, ey = _axis(px, -gy, lx, hx, tol), _axis(py, gx, ly, hy, tol)
    if ex is None or ey is None:
        return None, None, "infeasible"
    lo_t = ex[0] if ex[0] > ey[0] else ey[0]
    hi_t = ex[1] if ex[1] < ey[1] else ey[1]
    if lo_t > hi_t + tol:
        return None, None, "infeasible"
    t = 0.0 if lo_t <= 0.0 <= hi_t else lo_t if lo_t > 0.0 else max(lo_t, hi_t)
    x, y = px - t * gy, py + t * gx
    x = lx if x < lx else hx if x > hx else x
    y = ly if y < ly else hy if y > hy else y
    return cx + s * x, cy + s * y, "optimal"


def _relaxed(vx, vy, rows, tol):
    """The exact projection onto the few rows ``rows`` alone (the candidates of ``project_rows``,
    checked against these rows only): (x, y), or None where they admit no point.
    """
    best, best_c = None, math.inf
    for i, (gx, gy, h) in enumerate(rows):
        r = gx * vx + gy * vy + h
        cands = [(vx - r * gx, vy - r * gy)] if r < -tol else []
        for gxj, gyj, hj in rows[i + 1 :]:
            det = gx * gyj - gy * gxj
            if not -1e-12 <= det <= 1e-12:
                cands.append(((-h * gyj + gy * hj) / det, (-gx * hj + h * gxj) / det))
        for x, y in cands:
            c = (x - vx) ** 2 + (y - vy) ** 2
            if c < best_c and _holds(rows, x, y, tol):
                best, best_c = (x, y), c
    return best


def _holds(rows, x, y, tol):
    for gx, gy, h in rows:
        if gx * x + gy * y + h < -tol:
            return False
    return True


def _added(vx, vy, active, row, tol):
    """The optimum of the rows ``active`` and ``row`` when ``row`` is violated at the optimum of
    ``active`` alone: ``row`` then holds with equality (were it slack, that optimum would be the
    old one, which violates it), so the candidates are its projection and its vertices with
    each active row. None where none holds; ``_relaxed`` then decides on all of them.
    """
    gx, gy, h = row
    r = gx * vx + gy * vy + h
    best, best_c = None, math.inf
    if r < -tol:
        x, y = vx - r * gx, vy - r * gy
        if _holds(active, x, y, tol):
            best, best_c = (x, y), r * r
    for gxj, gyj, hj in active:
        det = gx * gyj - gy * gxj
        if -1e-12 <= det <= 1e-12:
            continue
        x, y = (-h * gyj + gy * hj) / det, (-gx * hj + h * gxj) / det
        c = (x - vx) ** 2 + (y - vy) ** 2
        if c < best_c and _holds(active, x, y, tol):
            best, best_c = (x, y), c
    return best


def project_active(vx, vy, rows, tol=TOL):
    """``project_rows`` by adding constraints: O(rows) a step, not O(rows²) candidates. Returns
    the answer and each row's value there (None after the enumeration or with no answer).

    Keep the rows active at the optimum of a relaxation; add the row most violated there; re-solve
    on those few rows exactly (``_added``). The active rows carry all the positive multipliers,
    so each relaxation's optimum is the last one's with one more row, and its cost grows strictly:
    no set of rows repeats, and the first optimum feasible for every row is the answer. A
    relaxation with no point proves the whole problem infeasible. Past ``4 n`` steps (only
    tolerance games could get there) the enumeration decides.
    """
    x, y, active = vx, vy, []
    for _ in range(4 * len(rows) + 4):
        r = [gx * x + gy * y + h for gx, gy, h in rows]
        worst = min(r)
        if worst >= -tol:
            return ((x, y) if active else "unconstrained"), r
        row = rows[r.index(worst)]
        point = _added(vx, vy, active, row, tol)
        if point is None:
            point = _relaxed(vx, vy, [*active, row], tol)
            if point is None:
                return None, None
        x, y = point
        active = [q for q in (*active, row) if q[0] * x + q[1] * y + q[2] <= tol]
    return project_rows(vx, vy, rows, tol), None


def interval(u_ref: float, A, b, lo: float, hi: float, tol=TOL):
    """The 1-D QP (the closed loop's ``longitudinal`` metric) in scalars: (u, status).

    In the scaled form each unit row g v + h >= 0 (g = ±1) bounds v from one side, the box
    included. As in 2-D, the answer is v_ref if it is feasible, else the closest feasible point
    where a violated row holds with equality (its projection, v_ref - r g); a zero row is void
    where b < 0. Status "unconstrained", "optimal" or "infeasible" (then u is None).
    """
    c, s = (lo + hi) / 2, max((hi - lo) / 2, TINY)
    rows = [(1.0, (c - lo) / s), (-1.0, (hi - c) / s)]
    for (ai,), bi in zip(A, b, strict=True):
        if ai != 0.0:
            rows.append((1.0 if ai > 0 else -1.0, (ai * c + bi) / s / abs(ai)))
        elif bi < 0:
            return None, "infeasible"
    v = (u_ref - c) / s
    violated = [(g, r) for g, h in rows if (r := g * v + h) < -tol]
    if not violated:
        return u_ref, "unconstrained"
    best, best_c = None, math.inf
    for g, r in violated:
        if r * r < best_c:
            x = v - r * g
            if all(gj * x + hj >= -tol for gj, hj in rows):
                best, best_c = x, r * r
    return (None, "infeasible") if best is None else (c + s * best, "optimal")
