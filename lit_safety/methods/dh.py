"""Discriminating hyperplanes (Lavanakul et al. 2024): a network outputs (a(x), b(x)) directly.

Loss γ_pos·mean ReLU(eps - (a·u + b)) on safe actions + γ_neg·mean ReLU(eps + (a·u + b)) on
unsafe ones. The margin eps keeps a = b = 0 from being a zero-loss solution.

Each class is averaged on its own (``hinge``), so the class balance is already in the loss: the
authors' γ_neg = 5 on top of it weighed unsafe actions 5-17x and left DH calling almost every
action unsafe. γ_neg defaults to 1, so DH's effective unsafe weight, γ_neg·``unsafe_weight``,
lies in the same range as the CBF methods' ``unsafe_weight``. Sign convention
is the paper's (safe iff a·u + b >= 0), the opposite of the authors' DH code.
"""

from __future__ import annotations

import torch

from lit_safety.methods.base import SafetyTask, action_scored, hinge, row_values
from lit_safety.methods.encoder import mlp
from lit_safety.registry import METHODS


@METHODS.register("dh")
class DH(SafetyTask):
    has_barrier = False

    def __init__(
        self,
        *args,
        gamma_pos: float = 1.0,  # the safe actions' hinge weight
        gamma_neg: float = 1.0,  # the unsafe actions' hinge weight (times unsafe_weight)
        rows: int = 1,  # hyperplanes: an action is safe iff it satisfies all
        **kwargs,
    ):
        """``rows`` > 1: the head outputs that many hyperplanes, and an action is safe iff it
        satisfies all of them (a polytope of controls; ``dh_polytope.py``).
        """
        if rows < 1:
            raise ValueError(f"rows must be at least 1, got {rows}")
        super().__init__(*args, **kwargs)

    def configure_models(self) -> None:
        n, m = self.hparams.latent, self.hparams.control_dim
        self.hyperplane = mlp([n, *self.head_sizes, self.hparams.rows * (m + 1)])

    def constraints(self, x: torch.Tensor):
        m = self.hparams.control_dim
        out = self.hyperplane(x).unflatten(-1, (self.hparams.rows, m + 1))
        return out[..., :m] / self.control_scale, out[..., m]

    def constraint(self, x: torch.Tensor, create_graph: bool = False):
        """The one row of a one-row DH; a polytope has no single row (``constraints``)."""
        if self.hparams.rows != 1:
            raise ValueError(f"this DH has {self.hparams.rows} rows: use constraints(x)")
        a, b = self.constraints(x)
        return a[..., 0, :], b[..., 0]

    def losses(self, batch: dict, x: torch.Tensor) -> dict[str, torch.Tensor]:
        hp = self.hparams
        a, b = self.constraints(x[:, :-1])
        v = row_values(a, b, batch["controls"][:, :-1]).amin(-1)  # safe iff every row holds
        loss = hinge(
            v,
            batch["action_safe"][:, :-1],
            hp.eps,
            hp.gamma_pos,
            hp.gamma_neg * hp.unsafe_weight,
            action_scored(batch),
        )
        feasibility = self.feasibility_penalty(a, b, batch["state_safe"][:, :-1])
        return {"loss": loss + feasibility, "action": loss, "feasibility": feasibility}
