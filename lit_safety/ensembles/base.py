"""What every aggregator returns, and the base it extends."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from lit_safety.ensembles.outputs import Outputs


@dataclass
class Decision:
    """Per segment and frame [S, T]: True = safe. Values and (a, b) where the ensemble is affine."""

    action: torch.Tensor
    state: torch.Tensor | None = None
    action_value: torch.Tensor | None = None
    state_value: torch.Tensor | None = None
    a: torch.Tensor | None = None
    b: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)


class Aggregator:
    #: "average" ensembles are scored with the ReLU-loss EIR, "vote" ones with the 0-1 EIR
    kind = "vote"

    def fit(self, val: Outputs) -> None:
        """Learn from the validation split (never the test split); most aggregators need nothing."""

    def decide(self, out: Outputs) -> Decision:
        raise NotImplementedError
