"""``ControlAffineCBF``: what iDBF and SABLAS share.

A barrier B(x) = tanh(MLP(x)) and learned control-affine dynamics x' ≈ x + dt (f(x) + g(x) u).
With a linear class-K function γ(B) = αB the CBF condition is affine in u:
``a(x) = ∇B(x) g(x)`` and ``b(x) = ∇B(x) f(x) + α B(x)`` (paper eq. 3, DESIGN.md). The two methods
differ only in the derivative value their loss enforces.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lit_safety.methods.base import SafetyTask, action_scored, hinge
from lit_safety.methods.encoder import mlp


@dataclass
class Step:
    """What a batch's loss evaluates once: f, g at x[:, :-1], x + dt (f + g u), B(x) [B, T]."""

    f: torch.Tensor
    g: torch.Tensor
    nominal: torch.Tensor
    barrier: torch.Tensor


class ControlAffineCBF(SafetyTask):
    def __init__(
        self,
        *args,
        alpha: float = 0.5,  # the linear class-K function's slope: gamma(B) = alpha B
        dt: float = 0.1,  # the dynamics' time step (the data's frame period)
        # f and g are most of a CBF member's arithmetic: at DeepAccident size 128 units train
        # a step 1.2x faster than 256, with the same accuracy on the demo (docs: "Members")
        dynamics_hidden: int = 128,  # f's and g's hidden width
        dynamics_weight: float = 1.0,  # the dynamics loss's weight
        derivative_weight: float = 1.0,  # the derivative hinge's weight
        eps_deriv: float = 0.1,  # the derivative hinge's margin
        **kwargs,
    ):
        super().__init__(*args, **kwargs)

    def configure_models(self) -> None:
        n, m, h = self.hparams.latent, self.hparams.control_dim, self.hparams.dynamics_hidden
        self.f = mlp([n, h, h, n])
        self.g = mlp([n, h, h, n * m])
        self.barrier_net = mlp([n, *self.head_sizes, 1])

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.barrier_net(x)).squeeze(-1)

    def dynamics(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f(x) [..., n] and g(x) [..., n, m]."""
        return self.f(x), self.g(x).unflatten(-1, (self.hparams.latent, self.hparams.control_dim))

    def barrier_and_grad(
        self, x: torch.Tensor, create_graph: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            if not x.requires_grad:
                x = x.detach().requires_grad_(True)
            b = self.barrier(x)
            (grad,) = torch.autograd.grad(b.sum(), x, create_graph=create_graph, retain_graph=True)
        return b, grad

    def constraint(self, x: torch.Tensor, create_graph: bool = False):
        """(a, b) in the data's control units: u is normalised inside, so a
        is divided by the scale.
        """
        b_val, grad = self.barrier_and_grad(x, create_graph)
        return self.affine(grad, *self.dynamics(x), b_val)

    def affine(self, grad, f, g, barrier) -> tuple[torch.Tensor, torch.Tensor]:
        """A = ∇B g / scale and b = ∇B f + αB, from the pieces however they were computed."""
        a = (grad.unsqueeze(-1) * g).sum(-2) / self.control_scale
        return a, (grad * f).sum(-1) + self.hparams.alpha * barrier

    def derivative(self, x: torch.Tensor, batch: dict, step: Step | None = None) -> torch.Tensor:
        """The value ``Ḃ + αB`` that the loss asks to be >= eps on safe actions, [B, T-1].

        ``step``: f, g, the nominal next state and B already evaluated for this batch's loss.
        """
        raise NotImplementedError

    def step_constraint(self, x: torch.Tensor, step: Step | None, create_graph: bool):
        """(a, b) at x[:, :-1] from the batch's f, g and B; only ∇B is new (``constraint``
        again where x carries no graph, as in the by-hand tests).
        """
        if step is None or not (x.requires_grad and torch.is_grad_enabled()):
            return self.constraint(x[:, :-1], create_graph)
        (grad,) = torch.autograd.grad(
            step.barrier[:, :-1].sum(), x, create_graph=create_graph, retain_graph=True
        )
        # B of one frame depends on that frame's x only
        return self.affine(grad[:, :-1], step.f, step.g, step.barrier[:, :-1])

    def losses(self, batch: dict, x: torch.Tensor) -> dict[str, torch.Tensor]:
        hp = self.hparams
        u = self.normalised(batch["controls"][:, :-1])
        f, g = self.dynamics(x[:, :-1])
        predicted = x[:, :-1] + hp.dt * (f + (g @ u.unsqueeze(-1)).squeeze(-1))
        dyn = torch.nn.functional.mse_loss(predicted, x[:, 1:])
        step = Step(f, g, predicted, self.barrier(x))  # each evaluated once per batch
        state = hinge(step.barrier, batch["state_safe"], hp.eps, 1.0, hp.unsafe_weight)
        deriv = hinge(
            self.derivative(x, batch, step),
            batch["action_safe"][:, :-1],
            hp.eps_deriv,
            1.0,
            hp.unsafe_weight,
            action_scored(batch),
        )
        loss = hp.dynamics_weight * dyn + state + hp.derivative_weight * deriv
        terms = {"dynamics": dyn, "state": state, "derivative": deriv}
        if hp.feasibility_weight:
            a, b = self.step_constraint(x, step, create_graph=torch.is_grad_enabled())
            terms["feasibility"] = self.feasibility_penalty(a, b, batch["state_safe"][:, :-1])
            loss = loss + terms["feasibility"]
        return {"loss": loss, **terms}
