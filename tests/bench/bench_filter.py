"""Filter latency per call (1, 5, 30 constraints) per solver, with cvxpy as the baseline a user would
reach for; batched throughput for 10k states; closed-loop steps per second."""

from __future__ import annotations

import time

import numpy as np

from lit_safety.filter.qp import solve
from lit_safety.filter.safety_filter import SafetyFilter

LO, HI = np.array([-5.0, -0.8]), np.array([5.0, 0.8])


def instances(n: int, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [
        (rng.uniform(-7, 7, 2) * [1, 0.2], rng.normal(size=(k, 2)), rng.normal(size=k) * 2)
        for _ in range(n)
    ]


def per_call(fn, cases) -> float:
    t = time.perf_counter()
    for case in cases:
        fn(*case)
    return (time.perf_counter() - t) / len(cases)


def cvxpy_solver():
    try:
        import cvxpy as cp
    except ImportError:
        return None

    def run(u_ref, A, b):
        u = cp.Variable(2)
        cp.Problem(
            cp.Minimize(cp.sum_squares(u - u_ref)), [A @ u + b >= 0, u >= LO, u <= HI]
        ).solve()
        return u.value

    return run


def main() -> None:
    print("per-call filter latency (one QP; u in 2-D with a box):")
    base = cvxpy_solver()
    for k in (1, 5, 30):
        cases = instances(300 if k > 1 else 1000, k, k)
        times = {
            s: per_call(lambda u, A, b, s=s: solve(u, A, b, LO, HI, solver=s), cases)
            for s in ("daqp", "proxqp")
        }
        if k == 1:
            times["closed-form"] = per_call(
                lambda u, A, b: solve(u, A, b, LO, HI, solver="closed-form"), cases
            )
        if base is not None:
            ref = per_call(base, cases[:50])
            extra = ", ".join(
                f"{s} {t * 1e6:.0f} µs (cvxpy/{s} = {ref / t:.0f}x)" for s, t in times.items()
            )
            print(f"  {k:2d} constraints: cvxpy {ref * 1e6:.0f} µs; {extra}")
        else:
            print(
                f"  {k:2d} constraints: "
                + ", ".join(f"{s} {t * 1e6:.0f} µs" for s, t in times.items())
                + " (cvxpy not installed: `pip install cvxpy` for the baseline)"
            )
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
