"""Unanimity (a worked example of an aggregator plugin): safe only if every member says so.

The most cautious vote: one member's veto is enough. Its safe set is the intersection of the
members' half-spaces, so where any member rejects u_ref the QP takes every member's row.
"""

from __future__ import annotations

import numpy as np

from lit_safety.aggregators.base import Aggregator, Decision, Selection
from lit_safety.outputs import Outputs
from lit_safety.registry import AGGREGATORS


@AGGREGATORS.register("unanimous")
class Unanimity(Aggregator):
    title = "Unanimity"

    def decide(self, out: Outputs) -> Decision:
        state = (out.state[out.is_cbf] >= 0).all(0) if out.is_cbf.any() else None
        return Decision(action=(out.action >= 0).all(0), state=state)

    def select(self, a, b, u_ref, members) -> Selection:
        """No rows where all accept u_ref; every member's row where any rejects it."""
        vetoed = (self.values(a, b, u_ref) < 0).any(0)
        every = np.arange(len(members))
        return Selection(rows=[every if v else every[:0] for v in vetoed])
