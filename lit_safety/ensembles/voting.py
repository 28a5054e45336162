"""Majority voting (paper Section 4.2): safe only with strictly more safe votes than unsafe ones,
so a tie is unsafe. DH members vote on actions only; states are voted by the CBF members.
"""

from __future__ import annotations

import torch

from lit_safety.ensembles import AGGREGATORS
from lit_safety.ensembles.base import Aggregator, Decision
from lit_safety.ensembles.outputs import Outputs


def majority(votes: torch.Tensor) -> torch.Tensor:
    """Votes [N, ...] (True = safe) -> safe where safe votes > unsafe votes."""
    return 2 * votes.sum(0) > votes.shape[0]


@AGGREGATORS.register("majority")
class MajorityVote(Aggregator):
    def decide(self, out: Outputs) -> Decision:
        action_votes = out.action >= 0
        extra = {"action_votes": action_votes}
        state = None
        if out.is_cbf.any():
            extra["state_votes"] = out.state[out.is_cbf] >= 0
            state = majority(extra["state_votes"])
        return Decision(action=majority(action_votes), state=state, extra=extra)
