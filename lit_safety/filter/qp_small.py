"""The exact 2-D safety QP in pure Python, for a few rows: numpy's per-call cost is larger than the
work there. The same scale-free form and candidate enumeration as ``qp.Scaled`` and
``qp_check.project_2d`` (see their docstrings for why the candidates suffice).
"""

from __future__ import annotations

import math

TOL = 1e-9  # on a unit-norm row, in box-scaled controls


def scaled_rows(u_ref, A, b, lo, hi):
    """``Scaled`` in pure Python for 2-D: (vx, vy, rows, cx, cy, scale), or None for a void zero
    row.
    """
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    s = max((hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, 2.2250738585072014e-308)
    rows = []
    for (ax, ay), bi in zip(A, b, strict=True):
        n = math.hypot(ax, ay)
        if n == 0.0:
            if bi < 0:
                return None
            continue
        rows.append((ax / n, ay / n, (ax * cx + ay * cy + bi) / s / n))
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
