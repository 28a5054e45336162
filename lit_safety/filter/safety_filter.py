"""``SafetyFilter``: the closest control to u_ref that a member or an ensemble calls safe.

The ensemble is an aggregator of ``lit_safety.ensembles`` (the same object that scores it in the
tables): its ``select`` picks the constraints of each QP (DESIGN.md, "The safety filter"), so
every aggregation of the registry filters, learned weights and consensus included.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.aggregators.base import Aggregator, as_rows
from lit_safety.filter.heads import HeadValues, MemberHeads
from lit_safety.filter.qp import (
    FALLBACKS,
    QPResult,
    available_solvers,
    closed_form,
    fallback,
    solve,
)

ALIASES = {
    "member": "uniform",
    "average": "uniform",
}  # the closed loop's names for one or N members

# from this many samples on, one-row QPs are solved as arrays (``closed_form``); below it the
# scalar exact path is faster (a closed-loop step: about 40 µs against 270 µs for one sample)
BATCHED_FROM = 16

# the QP's distance: controls scaled by the box's half-ranges, raw, or acceleration only (the
# steering stays the driver's, and the QP is 1-D)
METRICS = ("box", "euclidean", "longitudinal")

# what an intervention sends: the QP's answer, or its steering with full braking (the box's
# lowest first control). The QP's control sits on a boundary learned from the logged controls,
# which may stop short of what avoids the crash; a braking correction keeps the aim and acts fully
CORRECTIONS = ("qp", "brake")


def kept(u_ref: np.ndarray) -> QPResult:
    """A QP with no rows and u_ref in the box (a vote that calls u_ref safe): u_ref, as
    ``solve`` answers it, without the solve (half a majority step's QP time).
    """
    return QPResult(u_ref.copy(), "unconstrained", np.zeros(0, bool), 0.0)


@dataclass
class FilterResult:
    u: np.ndarray  # [B, m]
    intervened: np.ndarray  # [B] bool
    status: list[str]
    active: list[np.ndarray]  # per sample: which of its constraints hold with equality
    constraints: list[np.ndarray] = field(default_factory=list)  # per sample: member indices used
    seconds: np.ndarray | None = None  # [B] solve time
    barrier: np.ndarray | None = None  # [N, B]: each member's B at the state (NaN: no barrier)


class SafetyFilter:
    def __init__(
        self,
        members,
        bounds,
        aggregation: str | Aggregator = "average",
        solver: str = "auto",
        keys: list[str] | None = None,
        fallback: str = "brake",
        metric: str = "box",
        margin: float = 0.0,
        correction: str = "qp",
    ):
        """``aggregation``: an aggregator (fitted where it learns), or a registry name
        (``member`` and ``average`` are ``uniform``); ``keys``: the members' names, which
        consensus refers to (default "0", "1", ...); ``fallback``: what an infeasible QP returns
        (``qp.FALLBACKS``); ``margin``: each row asks a·u + b >= margin, the filter's operating
        point (negative: it intervenes less often); ``correction``: what an intervention sends
        (``CORRECTIONS``).
        """
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        self.fallback = fallback
        if solver not in available_solvers():
            raise ValueError(f"unknown solver {solver!r}; available here: {available_solvers()}")
        self.members = list(members)
        if aggregation == "member" and len(self.members) != 1:
            raise ValueError("aggregation 'member' takes exactly one model")
        if isinstance(aggregation, str):
            aggregation = create_aggregator(ALIASES.get(aggregation, aggregation))
        self.aggregator = aggregation
        self.keys = [str(i) for i in range(len(self.members))] if keys is None else list(keys)
        if len(self.keys) != len(self.members):
            raise ValueError(f"{len(self.keys)} keys for {len(self.members)} members")
        self.lo, self.hi = (np.asarray(v, float) for v in bounds)
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
        self.metric = metric
        self.scale = (self.hi - self.lo) / 2 if metric == "box" else np.ones_like(self.lo)
        self.solver = solver
        self.margin = float(margin)
        if correction not in CORRECTIONS:
            raise ValueError(f"correction must be one of {CORRECTIONS}, got {correction!r}")
        self.correction = correction
        self._heads = None  # built on first use: the QP-only callers (``filter``) pass no members

    @torch.no_grad()
    def heads(self, batch: dict) -> HeadValues:
        """Every member's (a, b) and B at the last frame of each window."""
        if self._heads is None:
            self._heads = MemberHeads(self.members)
        return self._heads(batch)

    def __call__(self, batch: dict, u_ref) -> FilterResult:
        h = self.heads(batch)
        out = self.filter(h.a, h.b, np.asarray(u_ref, float))
        out.barrier = h.barrier
        return out

    def filter(self, a: np.ndarray, b: np.ndarray, u_ref: np.ndarray) -> FilterResult:
        """Filter B reference controls given every member's constraint at each state.

        The QP runs in controls divided by ``self.scale``: with ``metric="box"`` a change of
        steering costs as much as the same fraction of its range in acceleration. In raw units
        (``metric="euclidean"``, the paper's ‖u − u_ref‖²) 0.1 rad of steering costs as little as
        0.1 m/s², so the QP corrects by steering, and the car drifts off the road. With
        ``metric="longitudinal"`` the steering is the driver's (clipped to the box) and each row
        a·u + b >= 0 becomes a_0 u_0 + (a_1 u_ref,1 + b) >= 0 in the acceleration alone.
        """
        s = self.scale
        u_ref = np.atleast_2d(u_ref)
        a, b = as_rows(a, b)
        if self.margin:
            b = b - self.margin
        if self.metric == "longitudinal":
            steer = np.clip(u_ref[:, 1:], self.lo[1:], self.hi[1:])
            b1 = b + (a[..., 1:] * steer[None, :, None]).sum(-1)
            out = self._filter(a[..., :1], b1, u_ref[:, :1], self.lo[:1], self.hi[:1])
            out.u = np.concatenate([out.u, steer], 1)
        else:
            out = self._filter(a * s, b, u_ref / s, self.lo / s, self.hi / s)
            out.u = out.u * s
        if self.correction == "brake":
            out.u[out.intervened, 0] = self.lo[0]
        return out

    def _filter(self, a, b, u_ref, lo, hi) -> FilterResult:
        n_batch = len(u_ref)
        sel = self.aggregator.select(a, b, u_ref, self.keys)
        every = [np.arange(len(a))] * n_batch
        if (
            sel.A is not None
            and sel.A.ndim == 2
            and self.solver in ("auto", "closed-form")
            and u_ref.shape[1] == 2
            and n_batch > BATCHED_FROM
        ):
            return self._batched(sel.A, sel.b, u_ref, lo, hi, every)  # one row per sample, exact
        if sel.A is not None:
            one = sel.A.ndim == 2  # one row per sample, else R rows each
            systems = [
                (sel.A[i : i + 1], sel.b[i : i + 1]) if one else (sel.A[i], sel.b[i])
                for i in range(n_batch)
            ]
            rows_of = every
        else:
            rows_of = sel.rows
            m = a.shape[-1]  # each selected member gives every one of its rows
            systems = [(a[r, i].reshape(-1, m), b[r, i].reshape(-1)) for i, r in enumerate(rows_of)]
        # "closed-form" applies where it fits (one halfspace in 2-D); qp.solve's "auto" does that
        solver = "auto" if self.solver == "closed-form" else self.solver
        results = [
            kept(u_ref[i])
            if len(bi) == 0 and (lo <= u_ref[i]).all() and (u_ref[i] <= hi).all()
            else solve(u_ref[i], Ai, bi, lo, hi, solver, self.fallback)
            for i, (Ai, bi) in enumerate(systems)
        ]
        u = np.stack([r.u for r in results])
        intervened = np.array([r.status != "unconstrained" for r in results])
        return FilterResult(
            u,
            intervened,
            [r.status for r in results],
            [r.active for r in results],
            rows_of,
            np.array([r.seconds for r in results]),
        )

    def _batched(self, A, B, u_ref, lo, hi, rows_of) -> FilterResult:
        n_batch = len(u_ref)
        t0 = time.perf_counter()
        u, st = closed_form(u_ref, A, B, lo, hi)
        u = np.where((st == 1)[:, None], fallback(A[:, None], u_ref, lo, hi, self.fallback), u)
        per = (time.perf_counter() - t0) / n_batch
        safe = ((A * u_ref).sum(1) + B >= 0) & np.all((u_ref >= lo) & (u_ref <= hi), 1)
        status = np.where(safe, "unconstrained", np.where(st == 0, "optimal", "infeasible"))
        u = np.where(safe[:, None], u_ref, u)
        active = [np.array([abs((A[i] * u[i]).sum() + B[i]) < 1e-6]) for i in range(n_batch)]
        return FilterResult(u, ~safe, list(status), active, rows_of, np.full(n_batch, per))
