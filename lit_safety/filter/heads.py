"""Every member's constraint (a, b) and barrier B at the last frame of a window, in one call.

The filter's per-step cost is the members' heads: each re-encodes the window and, for a CBF,
takes ∇B. ``MemberHeads`` evaluates them one member at a time; the stacked evaluation of
members that share a shape is in ``stacked.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class HeadValues:
    a: np.ndarray  # [N, B, m]
    b: np.ndarray  # [N, B]
    barrier: np.ndarray  # [N, B]: B(x) of each CBF member, NaN for a member with no barrier


class MemberHeads:
    def __init__(self, members):
        self.members = list(members)

    def __call__(self, batch: dict) -> HeadValues:
        a, b, barrier = [], [], []
        for model in self.members:
            x = model.encode(batch)[:, -1]
            ai, bi = model.constraint(x)
            a.append(ai.detach().numpy())
            b.append(bi.detach().numpy())
            barrier.append(model.barrier(x).detach().numpy() if model.has_barrier
                           else np.full(len(x), np.nan, np.float32))  # fmt: skip
        return HeadValues(np.stack(a), np.stack(b), np.stack(barrier))
