"""Averaging ensembles (paper Section 4.2): B_ens = Σ w_i B_i, and the action constraint
Σ w_i (a_i·u + b_i), again affine in u because γ is linear. Weights are >= 0 and sum to 1.
States are averaged over the CBF members only (DH has no barrier).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

from lit_safety.aggregators.base import Aggregator, Decision, Selection, as_rows
from lit_safety.metrics import frames, scored_labels
from lit_safety.outputs import Outputs, labels
from lit_safety.registry import AGGREGATORS

MAX_ROWS = 4096  # the most rows one average may give the QP (K^N for N members of K rows)


def weighted(values: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.einsum("n,n...->...", w, values)


def softmax_adam(
    values: torch.Tensor,
    pools: torch.Tensor,
    safe: torch.Tensor,
    lam: torch.Tensor,
    scale: torch.Tensor,
    steps: int,
    lr: float,
    count: int | None = None,
) -> torch.Tensor:
    """Weights [P, N] = softmax(logits) over each pool's members (``pools`` [P, N] bool), fitted
    by Adam (torch's defaults) on L = Σ (ReLU(-v)·safe + λ·ReLU(v)·(1 - safe)) / ``count``
    (default: the frames given), v = Σ w_i values_i / scale. The gradient is written out, not
    traced: in float64 the weights are autograd's and ``torch.optim.Adam``'s to 1e-10
    (tests/test_ensembles.py).

    dL/dv is λ/count on an unsafe frame with v > 0, -1/count on a safe frame with v < 0 and 0
    elsewhere. So the frames are laid out once, unsafe ones then safe ones negated: a frame
    adds to the gradient where its laid-out value is > 0, and each step is one product, one
    sign test and one product per label, with no per-frame select (2.6x faster on Table 1's
    15 pools; one sign test for both labels, 1.2x more).
    """
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    logits = torch.where(pools, 0.0, float("-inf")).to(values.dtype)
    m, v2 = torch.zeros_like(logits), torch.zeros_like(logits)
    count = values.shape[1] if count is None else count
    is_safe = safe.bool()
    laid_out = torch.cat([values[:, ~is_safe], -values[:, is_safe]], 1)
    frames_first = laid_out.T.contiguous()
    unsafe = int((~is_safe).sum())
    # the sign of v is that of w @ values (scale > 0); scale enters dL/dw once per pool
    penalty = (lam / (count * scale))[:, None]  # an unsafe frame called safe
    reward = (1.0 / (count * scale))[:, None]  # a safe frame called unsafe (negated above)
    wrong = values.new_empty(len(pools), laid_out.shape[1])
    for step in range(1, steps + 1):
        w = logits.softmax(1)
        torch.gt(w @ laid_out, 0, out=wrong)
        dw = penalty * (wrong[:, :unsafe] @ frames_first[:unsafe]) + reward * (
            wrong[:, unsafe:] @ frames_first[unsafe:]
        )
        grad = w * (dw - (w * dw).sum(1, keepdim=True))
        m.lerp_(grad, 1 - beta1)
        v2.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        denom = (v2.sqrt() / math.sqrt(1 - beta2**step)).add_(eps)
        logits = logits - (lr / (1 - beta1**step)) * m / denom
    return logits.softmax(1)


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
        WeightedAverage.fit_all([self], [val])

    @staticmethod
    def fit_all(aggregators: list[WeightedAverage], vals: list[Outputs]) -> None:
        """Fit several weighted averages on one split at once (Table 1 fits one per weighted row).

        Each pool's loss depends on its own logits only, and Adam updates each logit from its
        own gradient, so one Adam over every pool's logits is each pool's own fit. The pools'
        members are one matrix [members, frames], each pool a row of weights over it (0 off
        the pool), so a step is two matrix products for every pool together.
        """
        if not aggregators:
            return
        first = vals[0]
        names = list(dict.fromkeys(m for v in vals for m in v.members))
        column = {m: i for i, m in enumerate(names)}
        t = first.action.shape[-1]
        values = torch.empty(len(names), first.action[0][..., frames("action", t)].numel())
        for v in vals:
            if v.action_safe is not first.action_safe and not torch.equal(
                v.action_safe, first.action_safe
            ):
                raise ValueError("fit_all: every pool must be scored on the same split")
            rows = [column[m] for m in v.members]
            values[rows] = v.action[..., frames("action", t)].flatten(1)
        safe, scored = scored_labels(labels(first, "action"), torch.float32)
        default_lam = max(1.0, float(safe.sum() / (scored - safe).sum().clamp_min(1)))
        groups: dict[tuple, list[int]] = {}
        for i, agg in enumerate(aggregators):
            groups.setdefault((agg.steps, agg.lr), []).append(i)
        for (steps, lr), batch in groups.items():
            pools = torch.zeros(len(batch), len(names), dtype=torch.bool)
            for row, i in enumerate(batch):
                pools[row, [column[m] for m in vals[i].members]] = True
            lam = torch.tensor([aggregators[i].lam or default_lam for i in batch])
            # per pool, so that lr means the same for every pool
            scale = torch.stack([values[p].abs().mean().clamp_min(1e-6) for p in pools])
            # unscored frames add 0 to the loss and its gradient; the mean still counts them
            keep = scored.bool()
            weights = softmax_adam(
                values[:, keep], pools, safe[keep], lam, scale, steps, lr, count=len(scored)
            )
            for row, i in enumerate(batch):
                order = [column[m] for m in vals[i].members]
                aggregators[i].learned = weights[row, order]
                aggregators[i].lam_used = float(lam[row])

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
