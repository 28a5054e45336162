"""SABLAS (Qin et al. 2022), adapted to offline trajectories.

The derivative term uses the true next state with the nominal model's gradient:
x̂' = x_nom + stopgrad(x_{t+1} - x_nom), x_nom = x_t + dt (f + g u_t), and enforces
(B(x̂') - B(x_t)) / dt + αB(x_t) >= eps. The authors' code left this term commented out.
"""

from __future__ import annotations

import torch

from lit_safety.methods.cbf import ControlAffineCBF, Step
from lit_safety.registry import METHODS


def straight_through(nominal: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """The value of ``true`` with the gradient of ``nominal``."""
    return nominal + (true - nominal).detach()


@METHODS.register("sablas")
class SABLAS(ControlAffineCBF):
    def next_state(self, x: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        f, g = self.dynamics(x[:, :-1])
        u = self.normalised(controls[:, :-1]).unsqueeze(-1)
        nominal = x[:, :-1] + self.hparams.dt * (f + (g @ u).squeeze(-1))
        return straight_through(nominal, x[:, 1:])

    def derivative(self, x: torch.Tensor, batch: dict, step: Step | None = None) -> torch.Tensor:
        if step is None:
            b_now, x_next = self.barrier(x[:, :-1]), self.next_state(x, batch["controls"])
        else:  # the loss's own B and nominal next state
            b_now, x_next = step.barrier[:, :-1], straight_through(step.nominal, x[:, 1:])
        b_next = self.barrier(x_next)
        return (b_next - b_now) / self.hparams.dt + self.hparams.alpha * b_now
