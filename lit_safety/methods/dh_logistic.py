"""DH with a logistic loss (a worked example of a method plugin).

The same hyperplane head as DH, safe iff a(x)·u + b(x) >= 0, trained with the class-balanced
logistic loss softplus(-y·v/eps) in place of the hinge: every sample keeps a gradient, where
the hinge stops at the margin. A method gives ``configure_models``, ``constraint`` and
``losses`` (here the first two are DH's); ``SafetyTask`` does the encoding, the metrics and
the optimiser.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lit_safety.methods.base import action_scored, masked_mean
from lit_safety.methods.dh import DH
from lit_safety.registry import METHODS


@METHODS.register("dh-logistic")
class LogisticDH(DH):
    """DH's head and constraint; only the loss is new."""

    def losses(self, batch: dict, x: torch.Tensor) -> dict[str, torch.Tensor]:
        hp = self.hparams
        v = self.action_value(x[:, :-1], batch["controls"][:, :-1])
        safe = batch["action_safe"][:, :-1].bool()
        scored = action_scored(batch)
        scored = torch.ones_like(safe) if scored is None else scored.bool()
        loss = masked_mean(F.softplus(-v / hp.eps), safe & scored) + hp.unsafe_weight * masked_mean(
            F.softplus(v / hp.eps), ~safe & scored
        )
        return {"loss": loss, "action": loss}
