"""Majority voting (paper Section 4.2): safe only with strictly more safe votes than unsafe ones,
so a tie is unsafe. DH members vote on actions only; states are voted by the CBF members.
"""

from __future__ import annotations

import numpy as np
import torch

from lit_safety.aggregators.base import Aggregator, Decision, Selection, unsafe_votes
from lit_safety.outputs import Outputs
from lit_safety.registry import AGGREGATORS


def majority(votes: torch.Tensor) -> torch.Tensor:
    """Votes [N, ...] (True = safe) -> safe where safe votes > unsafe votes."""
    return 2 * votes.sum(0) > votes.shape[0]


@AGGREGATORS.register("majority")
class MajorityVote(Aggregator):
    title = "Majority voting"

    def decide(self, out: Outputs) -> Decision:
        action_votes = out.action >= 0
        extra = {"action_votes": action_votes}
        state = None
        if out.is_cbf.any():
            extra["state_votes"] = out.state[out.is_cbf] >= 0
            state = majority(extra["state_votes"])
        return Decision(action=majority(action_votes), state=state, extra=extra)

    def select(self, a, b, u_ref, members) -> Selection:
        """u_ref kept where the majority calls it safe, else the rows of the members that vote
        unsafe.
        """
        values = self.values(a, b, u_ref)
        rows = [unsafe_votes(values[:, i]) for i in range(values.shape[1])]
        return Selection(rows=[np.zeros(0, int) if r is None else r for r in rows])
