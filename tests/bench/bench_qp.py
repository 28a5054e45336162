"""Exactness of every QP path against ``tests/qp_reference.py``: 100,000 random instances per path
(1-6 rows, and 12 and 30 on the 2-D paths; box scales 1e-6..1e6, degenerate vertices, duplicate,
weak, near-cancelling and parallel rows), and the wrong answers and verdicts each path gives."""

from __future__ import annotations

import time

import numpy as np

from lit_safety.filter.qp import solve
from tests.bench.record import record
from tests.qp_reference import HI, KINDS, LO, disagreements, instances, reference

N = 100_000
PATHS = {
    "auto (Python)": "auto",
    "exact (numpy)": "exact",
    "closed-form": "closed-form",
    "daqp": "daqp",
    "proxqp": "proxqp",
    "brute-force": "brute-force",
}


def check(path: str, n: int, seed: int = 0) -> tuple[int, int, int, float]:
    rng = np.random.default_rng(seed)
    ks = (1,) if path == "closed-form" else (1, 2, 3, 4, 5, 6)
    if path in ("auto", "exact"):  # the 2-D paths of any row count: the filter's 30-member case
        ks += (12, 30)
    per = n // (len(KINDS) * len(ks))
    wrong = verdict = infeasible = 0
    t = time.perf_counter()
    for kind in KINDS:
        for k in ks:
            u, A, b, s = instances(per, k, kind, rng)
            got = np.full((per, 2), np.nan)
            for i in range(per):
                r = solve(u[i], A[i], b[i], LO * s[i], HI * s[i], solver=path)
                if r.status != "infeasible":
                    got[i] = r.u
            ref = np.concatenate(
                [
                    reference(u[i : i + 1], A[i : i + 1], b[i : i + 1], LO * s[i], HI * s[i])
                    for i in range(per)
                ]
            )
            w, v = disagreements(got, ref, s)
            wrong, verdict = wrong + int(w.sum()), verdict + int(v.sum())
            infeasible += int(np.isnan(ref).any(1).sum())
    return wrong, verdict, infeasible, time.perf_counter() - t


def main() -> None:
    print(f"QP exactness against the enumeration reference ({N:,} instances per path):")
    for name, path in PATHS.items():
        n = N if path != "brute-force" else N // 10  # the test reference itself: ~1 ms a call
        wrong, verdict, infeasible, dt = check(path, n)
        settings = f"{n} instances, {infeasible} infeasible, against tests/qp_reference.py"
        record(f"QP {name}: wrong answers", wrong, "instances", settings=settings)
        record(f"QP {name}: wrong feasibility verdicts", verdict, "instances", settings=settings)
        print(
            f"  {name:13s} {wrong} wrong answers, {verdict} wrong feasibility verdicts "
            f"in {n:,} instances ({infeasible:,} infeasible), {dt:.0f} s"
        )


if __name__ == "__main__":
    main()
