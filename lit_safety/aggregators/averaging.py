"""Averaging ensembles (paper Section 4.2): B_ens = Σ w_i B_i, and the action constraint
Σ w_i (a_i·u + b_i), again affine in u because γ is linear. Weights are >= 0 and sum to 1.
States are averaged over the CBF members only (DH has no barrier).
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

from lit_safety.aggregators.base import Aggregator, Decision, Selection, as_rows
from lit_safety.metrics import frames, scored_labels
from lit_safety.outputs import Outputs, labels
from lit_safety.registry import AGGREGATORS

MAX_ROWS = 4096  # the most rows one average may give the QP (K^N for N members of K rows)


def weighted(values: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.einsum("n,n...->...", w, values)


@AGGREGATORS.register("uniform")
class UniformAverage(Aggregator):
    title = "Averaging (w=1/N)"

    kind = "average"

    def weights(self, out: Outputs) -> torch.Tensor:
        return torch.full((out.n,), 1.0 / out.n)

    def filter_weights(self, n: int) -> np.ndarray:
        return np.full(n, 1.0 / n)

    def select(self, a, b, u_ref, members) -> Selection:
        """One constraint: Σ w_i a_i·u + Σ w_i b_i >= 0.

        Members of K rows: Σ_i w_i min_k (a_ik·u + b_ik) >= 0, which is exactly the K^N rows
        Σ_i w_i (a_{i,k_i}·u + b_{i,k_i}) >= 0, one per choice (k_1 … k_N) of a row per member
        (a sum of minima is the minimum of the sums). One member of K rows: its own K rows.
        """
        a, b = as_rows(a, b)
        n, k = a.shape[0], a.shape[2]
        w = self.filter_weights(n)
        if len(w) != n:
            raise ValueError(f"{len(w)} weights for {n} members")
        if k == 1:
            return Selection(
                A=np.einsum("n,nbm->bm", w, a[:, :, 0]), b=np.einsum("n,nb->b", w, b[..., 0])
            )
        if k**n > MAX_ROWS:
            raise ValueError(
                f"averaging {n} members of {k} rows is {k}^{n} rows (at most "
                f"{MAX_ROWS}); vote them (majority, unanimous) or average fewer"
            )
        choice = np.array(list(itertools.product(range(k), repeat=n)))  # [R, N]
        member = np.arange(n)[None]
        a_r = a.transpose(0, 2, 1, 3)[member, choice]  # [R, N, B, m]
        b_r = b.transpose(0, 2, 1)[member, choice]  # [R, N, B]
        return Selection(A=np.einsum("n,rnbm->brm", w, a_r), b=np.einsum("n,rnb->br", w, b_r))

    def decide(self, out: Outputs) -> Decision:
        w = self.weights(out)
        action_value = weighted(out.action, w)
        state_value = None
        if out.is_cbf.any():
            wc = w[out.is_cbf] / w[out.is_cbf].sum()
            state_value = weighted(out.state[out.is_cbf], wc)
        return Decision(
            action=action_value >= 0,
            state=None if state_value is None else state_value >= 0,
            action_value=action_value,
            state_value=state_value,
            a=weighted(out.a, w),
            b=weighted(out.b, w),
            extra={"weights": w.tolist()},
        )


@AGGREGATORS.register("weighted")
class WeightedAverage(UniformAverage):
    title = "Weighted averaging"

    """Weights w = softmax(logits), trained on validation with L = L_safe + λ L_unsafe (ReLU
    losses, members frozen). λ defaults to the validation split's safe/unsafe ratio (> 1).
    """

    def __init__(self, lam: float | None = None, steps: int = 300, lr: float = 0.05, weights=None):
        """``weights``: given ones (for example a fitted ensemble's), instead of ``fit``."""
        self.lam, self.steps, self.lr = lam, steps, lr
        self.learned = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)

    def fit(self, val: Outputs) -> None:
        t = val.action.shape[-1]
        values = val.action[..., frames("action", t)].flatten(1)
        safe, scored = scored_labels(labels(val, "action"), torch.float32)
        lam = self.lam or max(1.0, float(safe.sum() / (scored - safe).sum().clamp_min(1)))
        scale = values.abs().mean().clamp_min(1e-6)  # so that lr means the same for every pool
        logits = torch.zeros(val.n, requires_grad=True)
        opt = torch.optim.Adam([logits], lr=self.lr)
        for _ in range(self.steps):
            v = weighted(values, logits.softmax(0)) / scale
            loss = ((torch.relu(-v) * safe + lam * torch.relu(v) * (1 - safe)) * scored).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.learned = logits.detach().softmax(0)
        self.lam_used = lam

    def filter_weights(self, n: int) -> np.ndarray:
        return self.weights(None).numpy().astype(float)

    def params(self) -> dict:
        return {
            "weights": self.weights(None).tolist(),
            "lam": self.lam,
            "steps": self.steps,
            "lr": self.lr,
        }

    def weights(self, out: Outputs | None) -> torch.Tensor:
        if self.learned is None:
            raise RuntimeError("weighted averaging needs fit() on the validation split first")
        if out is not None and len(self.learned) != out.n:
            raise ValueError(f"weights were learned for {len(self.learned)} members, got {out.n}")
        return self.learned
