"""The state shared by every member (paper Section 4.1).

Camera i's embedding h^i is concatenated with a one-hot code of i and projected; an attention
layer scores the cameras; their softmax-weighted sum h* feeds a recurrent MLP
x_t = MLP(h*_t, x_{t-1}, u_{t-1}) with x_{-1} = 0 and u_{-1} = 0.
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


class StateEncoder(nn.Module):
    def __init__(
        self,
        embed_dim: int,
        num_cameras: int,
        control_dim: int,
        latent: int = 16,
        camera_hidden: int = 16,
        state_hidden: int = 64,
    ):
        super().__init__()
        self.num_cameras, self.latent = num_cameras, latent
        # LayerNorm first: backbones differ in embedding scale by orders of magnitude
        self.norm = nn.LayerNorm(embed_dim)
        self.camera = nn.Sequential(
            mlp([embed_dim + num_cameras, camera_hidden, camera_hidden]), nn.ReLU()
        )
        self.score = nn.Linear(camera_hidden, 1)
        self.state = mlp([camera_hidden + latent + control_dim, state_hidden, latent])

    def fuse(self, embeddings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[..., M, D] -> h* [..., H] and the camera weights [..., M].

        The first camera layer sees [h^i, onehot(i)]; the one-hot part of its product is column
        D + i of the weight, added per camera, so the [..., M, D + M] concatenation (a copy of
        every embedding, and its backward) is never built.
        """
        first, d = self.camera[0][0], embeddings.shape[-1]
        r = F.linear(self.norm(embeddings), first.weight[:, :d], first.bias) + first.weight[:, d:].T
        for layer in (*self.camera[0][1:], *self.camera[1:]):
            r = layer(r)
        w = self.score(r).squeeze(-1).softmax(dim=-1)
        return (w.unsqueeze(-1) * r).sum(dim=-2), w

    def forward(self, embeddings: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Embeddings [B, T, M, D], controls [B, T, m] (normalised) -> states [B, T, latent]."""
        h, _ = self.fuse(embeddings)
        b, t = h.shape[:2]
        x = h.new_zeros(b, self.latent)
        u = controls.new_zeros(b, controls.shape[-1])
        states = []
        for i in range(t):
            x = self.state(torch.cat([h[:, i], x, u], dim=-1))
            states.append(x)
            u = controls[:, i]
        return torch.stack(states, dim=1)
