"""``SafetyFilter``: the closest control to u_ref that a member or an ensemble calls safe.

Constraint selection per aggregation (DESIGN.md, "The safety filter"):
- ``member`` / ``average``: one affine constraint, Σ w_i a_i·u + Σ w_i b_i >= 0;
- ``majority``: u_ref is kept if the majority calls it safe, else the QP takes the constraints
  of the members that voted unsafe;
- ``consensus``: if M1 and M2 disagree on u_ref, M3's (majority) constraints; if both call it
  unsafe, the constraint of the one more accurate on unsafe actions; if both call it safe, none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from lit_safety.filter.qp import (
    AGGREGATIONS,
    FALLBACKS,
    available_solvers,
    closed_form,
    fallback,
    solve,
)

METRICS = (
    "box",
    "euclidean",
)  # the QP's distance: controls scaled by the box's half-ranges, or raw


@dataclass
class FilterResult:
    u: np.ndarray  # [B, m]
    intervened: np.ndarray  # [B] bool
    status: list[str]
    active: list[np.ndarray]  # per sample: which of its constraints hold with equality
    constraints: list[np.ndarray] = field(default_factory=list)  # per sample: member indices used
    seconds: np.ndarray | None = None  # [B] solve time


def majority_rows(values: np.ndarray) -> np.ndarray | None:
    """Indices of members that voted unsafe, or None when the majority calls u_ref safe."""
    safe = values >= 0
    return None if 2 * safe.sum() > len(values) else np.flatnonzero(~safe)


class SafetyFilter:
    def __init__(self, members, bounds, aggregation: str = "average", solver: str = "auto",
                 weights=None, consensus: dict | None = None, fallback: str = "brake",
                 metric: str = "box"):  # fmt: skip
        """``consensus``: {"m1": i, "m2": j, "m3": [k, ...], "unsafe_acc": [acc per member]};
        ``fallback``: what an infeasible QP returns (``qp.FALLBACKS``).
        """
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        self.fallback = fallback
        if solver not in available_solvers():
            raise ValueError(f"unknown solver {solver!r}; available here: {available_solvers()}")
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        self.members = list(members)
        self.lo, self.hi = (np.asarray(v, float) for v in bounds)
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
        self.metric = metric
        self.scale = (self.hi - self.lo) / 2 if metric == "box" else np.ones_like(self.lo)
        self.aggregation, self.solver = aggregation, solver
        n = len(self.members)
        self.weights = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, float)
        self.consensus = consensus or {}
        if aggregation == "member" and n != 1:
            raise ValueError("aggregation 'member' takes exactly one model")
        if aggregation == "consensus" and not {"m1", "m2", "m3"} <= set(self.consensus):
            raise ValueError("consensus needs m1, m2 and m3 member indices")

    @torch.no_grad()
    def constraints_at(self, batch: dict) -> tuple[np.ndarray, np.ndarray, float]:
        """(a [N, B, m], b [N, B]) at the last frame of each window, and the heads' seconds."""
        t0 = time.perf_counter()
        a, b = [], []
        for model in self.members:
            x = model.encode(batch)[:, -1]
            ai, bi = model.constraint(x)
            a.append(ai.numpy())
            b.append(bi.numpy())
        return np.stack(a), np.stack(b), time.perf_counter() - t0

    def __call__(self, batch: dict, u_ref) -> FilterResult:
        a, b, _ = self.constraints_at(batch)
        return self.filter(a, b, np.asarray(u_ref, float))

    def _rows(self, a, b, u_ref, i) -> np.ndarray:
        """Member indices whose constraints the QP of sample i uses (empty: keep u_ref)."""
        values = (a[:, i] * u_ref[i]).sum(-1) + b[:, i]
        if self.aggregation == "majority":
            rows = majority_rows(values)
            return np.zeros(0, int) if rows is None else rows
        c = self.consensus
        d1, d2 = values[c["m1"]] >= 0, values[c["m2"]] >= 0
        if d1 != d2:
            m3 = np.asarray(c["m3"])
            rows = majority_rows(values[m3])
            return np.zeros(0, int) if rows is None else m3[rows]
        if d1:
            return np.zeros(0, int)
        acc = c.get("unsafe_acc") or [0.0] * len(values)
        return np.array([c["m1"] if acc[c["m1"]] >= acc[c["m2"]] else c["m2"]])

    def filter(self, a: np.ndarray, b: np.ndarray, u_ref: np.ndarray) -> FilterResult:
        """Filter B reference controls given every member's constraint at each state.

        The QP runs in controls divided by ``self.scale``: with ``metric="box"`` a change of
        steering costs as much as the same fraction of its range in acceleration. In raw units
        (``metric="euclidean"``, the paper's ‖u − u_ref‖²) 0.1 rad of steering costs as little as
        0.1 m/s², so the QP corrects by steering, and the car drifts off the road.
        """
        s = self.scale
        u_ref = np.atleast_2d(u_ref)
        out = self._filter(a * s, b, u_ref / s, self.lo / s, self.hi / s)
        out.u = out.u * s
        return out

    def _filter(self, a, b, u_ref, lo, hi) -> FilterResult:
        n_batch, m = u_ref.shape
        if self.aggregation in ("member", "average"):
            A = np.einsum("n,nbm->bm", self.weights, a)
            B = np.einsum("n,nb->b", self.weights, b)
            if self.solver in ("auto", "closed-form") and m == 2:  # batched and exact
                t0 = time.perf_counter()
                u, st = closed_form(u_ref, A, B, lo, hi)
                u = np.where(
                    (st == 1)[:, None],
                    fallback(A[:, None], u_ref, lo, hi, self.fallback),
                    u,
                )
                per = (time.perf_counter() - t0) / n_batch
                safe = ((A * u_ref).sum(1) + B >= 0) & np.all((u_ref >= lo) & (u_ref <= hi), 1)
                status = np.where(safe, "unconstrained", np.where(st == 0, "optimal", "infeasible"))
                u = np.where(safe[:, None], u_ref, u)
                active = [
                    np.array([abs((A[i] * u[i]).sum() + B[i]) < 1e-6]) for i in range(n_batch)
                ]
                return FilterResult(u, ~safe, list(status), active, [np.arange(len(a))] * n_batch,
                                    np.full(n_batch, per))  # fmt: skip
            rows_of = [np.arange(len(a))] * n_batch
            systems = [(A[i : i + 1], B[i : i + 1]) for i in range(n_batch)]
        else:
            rows_of = [self._rows(a, b, u_ref, i) for i in range(n_batch)]
            systems = [(a[r, i], b[r, i]) for i, r in enumerate(rows_of)]
        # "closed-form" applies where it fits (one halfspace in 2-D); qp.solve's "auto" does that
        solver = "auto" if self.solver == "closed-form" else self.solver
        results = [
            solve(u_ref[i], Ai, bi, lo, hi, solver, self.fallback)
            for i, (Ai, bi) in enumerate(systems)
        ]
        u = np.stack([r.u for r in results])
        intervened = np.array([r.status != "unconstrained" for r in results])
        return FilterResult(u, intervened, [r.status for r in results], [r.active for r in results], rows_of,
                            np.array([r.seconds for r in results]))  # fmt: skip
