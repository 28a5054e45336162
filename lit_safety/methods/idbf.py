"""iDBF (Castañeda et al. 2023), adapted: the derivative hinge on ∇B·(f + g u) + αB.

∇B is taken with ``create_graph=True`` so that the derivative term trains B; the authors' code
detached it (``create_graph=False`` reproduces that, for comparison only).
"""

from __future__ import annotations

import torch

from lit_safety.methods.cbf import ControlAffineCBF, Step
from lit_safety.registry import METHODS


@METHODS.register("idbf")
class IDBF(ControlAffineCBF):
    def __init__(
        self,
        *args,
        # the derivative term trains B (false: the authors' detached bug)
        create_graph: bool = True,
        **kwargs,
    ):
        super().__init__(*args, **kwargs)

    def derivative(self, x: torch.Tensor, batch: dict, step: Step | None = None) -> torch.Tensor:
        create_graph = self.hparams.create_graph and torch.is_grad_enabled()
        a, b = self.step_constraint(x, step, create_graph)
        return (a * batch["controls"][:, :-1]).sum(-1) + b
