"""Consensus (paper Section 4.2): M1 and M2 decide; M3, a stronger ensemble (a majority vote),
is called only where they disagree, and the calls are counted.
"""

from __future__ import annotations

import torch

from lit_safety.ensembles import AGGREGATORS
from lit_safety.ensembles.base import Aggregator, Decision
from lit_safety.ensembles.outputs import Outputs
from lit_safety.ensembles.voting import majority


@AGGREGATORS.register("consensus")
class Consensus(Aggregator):
    def __init__(self, m1: str, m2: str, m3: list[str]):
        self.m1, self.m2, self.m3 = m1, m2, list(m3)

    def decide(self, out: Outputs) -> Decision:
        index = {k: i for i, k in enumerate(out.members)}
        missing = [k for k in (self.m1, self.m2, *self.m3) if k not in index]
        if missing:
            raise KeyError(f"consensus members {missing} are not among the scored members")
        d1 = out.action[index[self.m1]] >= 0
        d2 = out.action[index[self.m2]] >= 0
        disagree = d1 != d2
        d3 = majority(out.action[[index[k] for k in self.m3]] >= 0)
        return Decision(action=torch.where(disagree, d3, d1), extra={"m3_called": disagree})
