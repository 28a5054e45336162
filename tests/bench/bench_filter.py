"""Filter latency per call (1, 5, 30 constraints) per solver, with cvxpy as the baseline a user would
reach for; batched throughput for 10k states; closed-loop steps per second."""

from __future__ import annotations

import time

import numpy as np

from lit_safety.filter.qp import solve
from lit_safety.filter.safety_filter import SafetyFilter

LO, HI = np.array([-5.0, -0.8]), np.array([5.0, 0.8])


def instances(n: int, k: int, seed: int = 0):
    """Random feasible QPs (every row holds at a point p of the box), so no path times its
    fallback; u_ref may lie outside the box."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        A = rng.normal(size=(k, 2))
        p = rng.uniform(LO, HI)
        out.append((rng.uniform(-7, 7, 2) * [1, 0.2], A, -(A @ p) + np.abs(rng.normal(size=k))))
    return out


def per_call(fn, cases, repeat: int = 3) -> float:
    """Median over ``repeat`` passes of the mean seconds per call."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for case in cases:
            fn(*case)
        times.append((time.perf_counter() - t) / len(cases))
    return float(np.median(times))


def cvxpy_solver(k: int):
    """The baseline a user would write: one parametrised cvxpy problem, re-solved per call."""
    try:
        import cvxpy as cp
    except ImportError:
        return None
    u, u_ref, A, b = cp.Variable(2), cp.Parameter(2), cp.Parameter((k, 2)), cp.Parameter(k)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - u_ref)), [A @ u + b >= 0, u >= LO, u <= HI])

    def run(ur, Ai, bi):
        u_ref.value, A.value, b.value = ur, Ai, bi
        problem.solve()
        return u.value

    return run


def main() -> None:
    print("per-call QP latency on feasible instances (u in 2-D with a box), median of 3 passes:")
    for k in (1, 5, 30):
        cases = instances(300 if k > 1 else 1000, k, k)
        paths = ["auto", "exact", "daqp", *(["closed-form"] if k == 1 else [])]
        times = {
            p: per_call(lambda u, A, b, p=p: solve(u, A, b, LO, HI, solver=p), cases) for p in paths
        }
        base = cvxpy_solver(k)
        line = ", ".join(f"{p} {t * 1e6:.1f} µs" for p, t in times.items())
        if base is None:
            print(f"  {k:2d} constraints: {line} (cvxpy not installed: the baseline is skipped)")
            continue
        ref = per_call(base, cases[:50], repeat=1)
        print(f"  {k:2d} constraints: cvxpy (parametrised) {ref * 1e6:.0f} µs; {line}; "
              f"cvxpy/auto = {ref / times['auto']:.0f}x")  # fmt: skip
    rng = np.random.default_rng(0)
    n = 10_000
    a, b = rng.normal(size=(5, n, 2)), rng.normal(size=(5, n)) * 2
    u_ref = rng.uniform(-6, 6, (n, 2)) * [1, 0.15]
    for agg, solver in (("average", "auto"), ("average", "daqp"), ("majority", "auto")):
        f = SafetyFilter([None] * 5, (LO, HI), agg, solver=solver)
        t = time.perf_counter()
        f.filter(a, b, u_ref)
        dt = time.perf_counter() - t
        print(
            f"  batched, {n} states x 5 members, {agg} ({solver}): {dt:.3f} s = {n / dt:,.0f} states/s"
        )


if __name__ == "__main__":
    main()
