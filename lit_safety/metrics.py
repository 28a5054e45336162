"""Accuracies, the ensemble improvement rate and bootstrap intervals (paper Section 5.1).

Safe (unsafe) accuracy is the fraction of safe (unsafe) samples called safe (unsafe). EIR
(Theisen et al. 2023) = (mean member loss - ensemble loss) / mean member loss, with the ReLU
loss L = L_safe + λ L_unsafe (λ = 18) for averaging and the 0-1 loss for majority voting.
"""

from __future__ import annotations

import torch

EIR_LAMBDA = 18.0


def frames(kind: str, t: int) -> slice:
    """States are scored on every frame of a segment, actions on the first T-1."""
    return slice(None) if kind == "state" else slice(0, t - 1)


def accuracies(decision: torch.Tensor, safe: torch.Tensor) -> tuple[float, float]:
    """(safe accuracy, unsafe accuracy) of boolean decisions (True = safe)."""
    d, s = decision.flatten(), safe.flatten()
    safe_acc = (d & s).sum() / s.sum().clamp_min(1)
    unsafe_acc = (~d & ~s).sum() / (~s).sum().clamp_min(1)
    return float(safe_acc), float(unsafe_acc)


def scored_labels(safe: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat (safe, scored) as ``dtype`` from bool labels or int8 labels with -1 for unscored."""
    s = safe.flatten()
    if s.dtype == torch.bool:
        return s.to(dtype), torch.ones_like(s, dtype=dtype)
    return (s == 1).to(dtype), (s >= 0).to(dtype)


def relu_loss(values: torch.Tensor, safe: torch.Tensor, lam: float = EIR_LAMBDA) -> torch.Tensor:
    """Mean over all samples of ReLU(-f)·1[safe] + λ·ReLU(f)·1[unsafe], per leading index."""
    v = values.flatten(start_dim=values.dim() - safe.dim())
    s, m = scored_labels(safe, v.dtype)
    return ((torch.relu(-v) * s + lam * torch.relu(v) * (1 - s)) * m).sum(-1) / m.sum().clamp_min(1)


def zero_one_loss(decisions: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
    d = decisions.flatten(start_dim=decisions.dim() - safe.dim())
    s, m = scored_labels(safe, torch.float32)
    return ((d.float() != s).float() * m).sum(-1) / m.sum().clamp_min(1)


def eir(member_losses: torch.Tensor, ensemble_loss: torch.Tensor) -> float:
    mean = member_losses.mean()
    return float((mean - ensemble_loss) / mean) if mean > 0 else 0.0


def bootstrap_accuracy(decision: torch.Tensor, safe: torch.Tensor, n: int = 200, seed: int = 0):
    """95 % percentile intervals of (safe, unsafe) accuracy, resampling whole segments [S, T]."""
    if n <= 0:
        return None
    g = torch.Generator().manual_seed(seed)
    d, s = decision.float(), safe.float()
    per_seg = torch.stack([(d * s).sum(1), s.sum(1), ((1 - d) * (1 - s)).sum(1), (1 - s).sum(1)], 1)
    idx = torch.randint(len(per_seg), (n, len(per_seg)), generator=g)
    tot = per_seg[idx].sum(1)
    safe_acc = tot[:, 0] / tot[:, 1].clamp_min(1)
    unsafe_acc = tot[:, 2] / tot[:, 3].clamp_min(1)
    q = torch.tensor([0.025, 0.975])
    return tuple(torch.quantile(safe_acc, q).tolist()), tuple(
        torch.quantile(unsafe_acc, q).tolist()
    )
