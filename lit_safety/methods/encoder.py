"""The state shared by every member (paper Section 4.1).

Camera i's embedding h^i is concatenated with a one-hot code of i and projected; an attention
layer scores the cameras; their softmax-weighted sum h* feeds a recurrent MLP
x_t = MLP(h*_t, x_{t-1}, u_{t-1}) with x_{-1} = 0 and u_{-1} = 0.

Two settings of the platform's, beside the paper's defaults:

- ``fusion="concat"``: h* is the cameras' projections side by side instead of their weighted
  sum, so no camera's features are averaged away (the attention weights are still computed);
- ``input_norm="standard"``: each camera's embedding is standardised per dimension with the
  training frames' mean and standard deviation (buffers, set by ``fit_input_stats``), instead
  of a LayerNorm over each embedding's own dimensions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def mlp(sizes: list[int], act: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


FUSIONS = ("attention", "concat")
INPUT_NORMS = ("layer", "standard")


class StateEncoder(nn.Module):
    def __init__(
        self,
        embed_dim: int,
        num_cameras: int,
        control_dim: int,
        latent: int = 16,
        camera_hidden: int = 16,
        state_hidden: int = 64,
        fusion: str = "attention",
        input_norm: str = "layer",
        dropout: float = 0.0,
    ):
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        self.dropout = dropout
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
        if input_norm not in INPUT_NORMS:
            raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {input_norm!r}")
        self.num_cameras, self.latent = num_cameras, latent
        self.fusion, self.input_norm = fusion, input_norm
        # LayerNorm first: backbones differ in embedding scale by orders of magnitude
        self.norm = nn.LayerNorm(embed_dim)
        if input_norm == "standard":
            self.register_buffer("input_mean", torch.zeros(num_cameras, embed_dim))
            self.register_buffer("input_rstd", torch.ones(num_cameras, embed_dim))
        self.camera = nn.Sequential(
            mlp([embed_dim + num_cameras, camera_hidden, camera_hidden]), nn.ReLU()
        )
        self.score = nn.Linear(camera_hidden, 1)
        fused = camera_hidden * (num_cameras if fusion == "concat" else 1)
        self.state = mlp([fused + latent + control_dim, state_hidden, latent])

    @torch.no_grad()
    def fit_input_stats(self, embeddings: torch.Tensor) -> None:
        """The per-camera, per-dimension mean and 1/std of training embeddings [frames, M, D]."""
        e = embeddings.float()
        self.input_mean.copy_(e.mean(0))
        self.input_rstd.copy_(1.0 / e.std(0).clamp_min(1e-4))

    def fuse(
        self, embeddings: torch.Tensor, stats: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[..., M, D] -> h* [..., H] and the camera weights [..., M].

        The first camera layer sees [h^i, onehot(i)]; the one-hot part of its product is column
        D + i of the weight, added per camera, so the [..., M, D + M] concatenation (a copy of
        every embedding, and its backward) is never built.

        ``stats`` [..., M, 2]: each embedding's LayerNorm mean and 1/std, computed once for a
        whole store (``layer_norm_stats``); the normalised copy is then never built either.
        """
        first, d = self.camera[0][0], embeddings.shape[-1]
        if self.input_norm == "standard":
            z = (embeddings - self.input_mean) * self.input_rstd
            return self._project(F.linear(z, first.weight[:, :d], first.bias))
        # LayerNorm's affine folded into the first layer: W(γ⊙ẑ + β) + c = (Wγ)ẑ + (Wβ + c).
        # The embeddings carry no gradient, so ẑ needs no backward and the [..., M, D]
        # elementwise scale and shift (and their backward) are never computed.
        w = first.weight[:, :d] * self.norm.weight
        bias = first.bias + first.weight[:, :d] @ self.norm.bias
        if stats is None:
            ones = embeddings.new_ones(d)  # the CPU kernel is 2x faster given a weight
            z = F.layer_norm(embeddings, (d,), ones, torch.zeros_like(ones), self.norm.eps)
            r = F.linear(z, w, bias)
        else:  # (Wγ)(h - μ)/σ = ((Wγ)h - μ Σ_j (Wγ)_j) / σ
            mean, rstd = stats[..., 0:1], stats[..., 1:2]
            r = (F.linear(embeddings, w) - mean * w.sum(1)) * rstd + bias
        return self._project(r)

    def _project(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The first camera layer's output without its one-hot part -> h* and the weights."""
        first, d = self.camera[0][0], self.camera[0][0].in_features - self.num_cameras
        r = r + first.weight[:, d:].T
        for layer in (*self.camera[0][1:], *self.camera[1:]):
            r = layer(r)
        w = self.score(r).squeeze(-1).softmax(dim=-1)
        if self.fusion == "concat":
            return r.flatten(-2), w
        return (w.unsqueeze(-1) * r).sum(dim=-2), w

    def forward(
        self, embeddings: torch.Tensor, controls: torch.Tensor, stats: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Embeddings [B, T, M, D], controls [B, T, m] (normalised) -> states [B, T, latent]."""
        h, _ = self.fuse(embeddings, stats)
        h = F.dropout(h, self.dropout, self.training)
        b, t = h.shape[:2]
        x = h.new_zeros(b, self.latent)
        u = controls.new_zeros(b, controls.shape[-1])
        states = []
        for i in range(t):
            x = self.state(torch.cat([h[:, i], x, u], dim=-1))
            states.append(x)
            u = controls[:, i]
        return torch.stack(states, dim=1)
