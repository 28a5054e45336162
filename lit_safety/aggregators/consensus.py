"""Consensus (paper Section 4.2): M1 and M2 decide; M3, a stronger ensemble (a majority vote),
is called only where they disagree, and the calls are counted.

As a filter: where M1 and M2 disagree on u_ref, M3's majority selects its unsafe voters' rows;
where both call it unsafe, the row of the one more accurate on unsafe actions (learned on the
validation split by ``fit``, or given); where both call it safe, u_ref is kept.
"""

from __future__ import annotations

import numpy as np
import torch

from lit_safety.aggregators.base import Aggregator, Decision, Selection, unsafe_votes
from lit_safety.aggregators.voting import majority
from lit_safety.errors import UnknownName
from lit_safety.outputs import Outputs, labels
from lit_safety.registry import AGGREGATORS
from lit_safety.stats import class_accuracies


@AGGREGATORS.register("consensus")
class Consensus(Aggregator):
    title = "Consensus"
    from_pool = False  # M1, M2 and M3 are chosen by the spec's consensus set-ups

    def __init__(self, m1: str, m2: str, m3: list[str], unsafe_acc: dict[str, float] | None = None):
        self.m1, self.m2, self.m3 = m1, m2, list(m3)
        self.unsafe_acc = dict(unsafe_acc or {})

    def params(self) -> dict:
        return {"m1": self.m1, "m2": self.m2, "m3": self.m3, "unsafe_acc": self.unsafe_acc}

    def _index(self, members: list[str]) -> dict[str, int]:
        index = {k: i for i, k in enumerate(members)}
        missing = [k for k in (self.m1, self.m2, *self.m3) if k not in index]
        if missing:
            raise UnknownName(f"consensus members {missing} are not among the members {members}")
        return index

    def fit(self, val: Outputs) -> None:
        index, safe = self._index(val.members), labels(val, "action").numpy()
        for key in (self.m1, self.m2):
            decision = (val.action[index[key]][:, :-1] >= 0).numpy()
            self.unsafe_acc[key] = float(class_accuracies(decision, safe)[1])

    def select(self, a, b, u_ref, members) -> Selection:
        index = self._index(members)
        values = self.values(a, b, u_ref)
        m3 = np.array([index[k] for k in self.m3])
        i1, i2 = index[self.m1], index[self.m2]
        stricter = (
            i1 if self.unsafe_acc.get(self.m1, 0.0) >= self.unsafe_acc.get(self.m2, 0.0) else i2
        )
        rows = []
        for v in values.T:
            d1, d2 = v[i1] >= 0, v[i2] >= 0
            if d1 != d2:
                unsafe = unsafe_votes(v[m3])
                rows.append(np.zeros(0, int) if unsafe is None else m3[unsafe])
            else:
                rows.append(np.zeros(0, int) if d1 else np.array([stricter]))
        return Selection(rows=rows)

    def decide(self, out: Outputs) -> Decision:
        index = self._index(out.members)
        d1 = out.action[index[self.m1]] >= 0
        d2 = out.action[index[self.m2]] >= 0
        disagree = d1 != d2
        d3 = majority(out.action[[index[k] for k in self.m3]] >= 0)
        return Decision(action=torch.where(disagree, d3, d1), extra={"m3_called": disagree})
