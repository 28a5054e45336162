"""What every aggregator returns, and the base it extends.

One aggregator serves both ends: ``decide`` scores stacked member outputs (the tables), and
``select`` gives the safety filter's QP its constraints at one u_ref (the closed loop), so an
aggregator is one file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from lit_safety.outputs import Outputs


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


@dataclass
class Selection:
    """What each sample's QP uses: one affine row per sample (``A`` [B, m], ``b`` [B], solved
    batched), R rows per sample (``A`` [B, R, m], ``b`` [B, R]), or per sample the indices of
    the members whose rows it takes (``rows``).
    """

    A: np.ndarray | None = None
    b: np.ndarray | None = None
    rows: list[np.ndarray] | None = None


def as_rows(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Constraints as rows: a [N, B, K, m], b [N, B, K]; one row (a [N, B, m]) gets K = 1."""
    a, b = np.asarray(a), np.asarray(b)
    return (a[:, :, None], b[..., None]) if a.ndim == 3 else (a, b)


def unsafe_votes(values: np.ndarray) -> np.ndarray | None:
    """Indices of members that call u_ref unsafe, or None when the majority calls it safe
    (strictly more safe votes than unsafe ones; a tie is unsafe).
    """
    safe = values >= 0
    return None if 2 * safe.sum() > len(values) else np.flatnonzero(~safe)


class Aggregator:
    #: "average" ensembles are scored with the ReLU-loss EIR, "vote" ones with the 0-1 EIR
    kind = "vote"
    #: the row group's name in Table 1 (the registry name where empty)
    title = ""
    #: whether Table 1 can build it from a pool alone (consensus needs its roles: its own table)
    from_pool = True

    def fit(self, val: Outputs) -> None:
        """Learn from the validation split (never the test split); most aggregators need nothing."""

    def params(self) -> dict:
        """The keyword arguments that rebuild this aggregator as fitted (JSON values): what a
        saved ensemble stores, so that loading it learns nothing again.
        """
        return {}

    def decide(self, out: Outputs) -> Decision:
        raise NotImplementedError

    def select(
        self, a: np.ndarray, b: np.ndarray, u_ref: np.ndarray, members: list[str]
    ) -> Selection:
        """The QP constraints at u_ref [B, m], from every member's rows (a [N, B, K, m],
        b [N, B, K]; or one row each, a [N, B, m], b [N, B]).
        """
        raise NotImplementedError(f"{type(self).__name__} does not filter")

    @staticmethod
    def values(a: np.ndarray, b: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        """[N, B]: each member's a·u_ref + b, the least of its rows where it has several."""
        a, b = as_rows(a, b)
        return ((a * u_ref[None, :, None]).sum(-1) + b).min(-1)
