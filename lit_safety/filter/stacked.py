"""Members that share a shape evaluated as one: each layer a single batched matmul over members.

One step of a 5-member filter otherwise runs 5 encoders and 5 autograd passes, each a few
dozen tiny ops whose fixed cost dominates on a CPU. Here the weights of G members are stacked
[G, out, in] and every op serves all G at once; ∇B is taken in closed form back through the
barrier's ReLU layers and tanh (relu'(0) = 0, as autograd takes it). ``tests/test_heads.py``
holds it to the members' own ``encode`` and ``constraint``; members of any other shape (a plugin
that overrides them, ``blind``) are evaluated one at a time.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from lit_safety.methods.base import SafetyTask
from lit_safety.methods.cbf import ControlAffineCBF
from lit_safety.methods.dh import DH
from lit_safety.methods.encoder import StateEncoder

# per Linear: W [G, out, in] and its transpose [G, in, out], each contiguous (a transposed view
# makes every matmul about twice as slow at these sizes), and b [G, 1, out]
Layers = list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def _same(model, base: type, names: tuple[str, ...]) -> bool:
    return isinstance(model, base) and all(
        getattr(type(model), n) is getattr(base, n) for n in names
    )


def kind_of(model) -> str | None:
    """The method kind ("cbf" or "dh"), or None where stacking would not be the member's own
    arithmetic.
    """
    if model.hparams.get("blind") or type(model.encoder) is not StateEncoder:
        return None
    if not _same(model, SafetyTask, ("encode", "normalised")):
        return None
    if _same(
        model, ControlAffineCBF, ("constraint", "barrier", "affine", "dynamics", "barrier_and_grad")
    ):
        return "cbf"
    if _same(model, DH, ("constraint",)):
        return "dh"
    return None


def group_key(model) -> tuple | None:
    kind = kind_of(model)
    if kind is None:
        return None
    shapes = tuple((k, tuple(v.shape)) for k, v in model.state_dict().items())
    encoder = (model.encoder.fusion, model.encoder.input_norm)
    return kind, model.hparams.backbone, encoder, shapes


def stack_layers(modules: list[nn.Module]) -> Layers:
    """The Linear layers of G Sequentials of one shape (Linear and ReLU only), stacked."""
    flat = [[m for m in seq.modules() if not isinstance(m, nn.Sequential)] for seq in modules]
    if any(not isinstance(m, nn.Linear | nn.ReLU) for m in flat[0]):
        raise TypeError("only Sequentials of Linear and ReLU layers stack")
    return [
        linear(
            torch.stack([f[i].weight for f in flat]),
            torch.stack([f[i].bias for f in flat])[:, None],
        )
        for i, m in enumerate(flat[0])
        if isinstance(m, nn.Linear)
    ]


def linear(w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return w.contiguous(), w.transpose(1, 2).contiguous(), b


def run_mlp(layers: Layers, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """X [G, N, in] through Linear (ReLU Linear)*: the output and the hidden pre-activations."""
    hidden = []
    for j, (_, wt, b) in enumerate(layers):
        x = torch.bmm(x, wt).add_(b)
        if j < len(layers) - 1:
            hidden.append(x)
            x = torch.relu(x)
    return x, hidden


class StackedGroup:
    """G members of one method kind, backbone and shape; ``__call__`` gives a [G, B, K, m],
    b [G, B, K] (K rows: 1 for a CBF) and B [G, B].
    """

    @torch.no_grad()
    def __init__(self, models: list):
        self.kind, self.backbone = kind_of(models[0]), models[0].hparams.backbone
        enc = [m.encoder for m in models]
        d, c = enc[0].norm.normalized_shape[0], enc[0].num_cameras
        self.eps, self.g = enc[0].norm.eps, len(models)
        self.fusion, self.input_norm = enc[0].fusion, enc[0].input_norm
        (w1, _, b1), self.camera2 = stack_layers([e.camera for e in enc])
        if self.input_norm == "standard":  # each member's own training statistics, [G, C, D]
            self.input_mean = torch.stack([e.input_mean for e in enc])
            self.input_rstd = torch.stack([e.input_rstd for e in enc])
            self.camera1 = linear(w1[:, :, :d], b1)
        else:
            # the LayerNorm's affine folded into the first camera layer
            ln_w = torch.stack([e.norm.weight for e in enc])
            ln_b = torch.stack([e.norm.bias for e in enc])
            folded = b1 + torch.einsum("ghd,gd->gh", w1[:, :, :d], ln_b)[:, None]
            self.camera1 = linear(w1[:, :, :d] * ln_w[:, None, :], folded)
        # the camera's one-hot code is a column of the first layer's weight, added per camera
        self.position = w1[:, :, d : d + c].transpose(1, 2)[:, None]  # [G, 1, C, H]
        self.score = stack_layers([e.score for e in enc])[0]
        (ws1, _, bs1), self.state2 = stack_layers([e.state for e in enc])
        latent = enc[0].latent
        hdim = w1.shape[1] * (c if self.fusion == "concat" else 1)  # h*'s width
        self.state_h = linear(ws1[:, :, :hdim], bs1)
        # x_{t-1}'s and u_{t-1}'s parts of that layer: the bias is added once, with h*'s
        self.wx_t = ws1[:, :, hdim : hdim + latent].transpose(1, 2).contiguous()
        self.wu_t = ws1[:, :, hdim + latent :].transpose(1, 2).contiguous()
        self.scale = torch.stack([m.control_scale for m in models])  # [G, m]
        if self.kind == "cbf":
            self.barrier = stack_layers([m.barrier_net for m in models])
            self.f, self.gx = (
                stack_layers([m.f for m in models]),
                stack_layers([m.g for m in models]),
            )
            self.alpha = torch.tensor([[m.hparams.alpha] for m in models], dtype=torch.float32)
        else:
            self.hyperplane = stack_layers([m.hyperplane for m in models])

    def frame_features(self, emb: torch.Tensor) -> torch.Tensor:
        """One frame's embeddings [B, C, D] -> its part of the state layer [G, B, H]: the
        cameras' projections, their fusion h*, and h*'s product with the first state layer.
        Nothing here reads another frame, so a window's frames can be computed once each.
        """
        b, c, d = emb.shape
        g = self.g
        if self.input_norm == "standard":
            z = (emb.reshape(1, b, c, d) - self.input_mean[:, None]) * self.input_rstd[:, None]
            n = z.reshape(g, b * c, d)
        else:
            n = F.layer_norm(emb, (d,), eps=self.eps).reshape(1, b * c, d).expand(g, -1, -1)
        r = run_mlp([self.camera1], n)[0].view(g, b, c, -1) + self.position
        r = torch.relu(run_mlp([self.camera2], torch.relu(r).view(g, b * c, -1))[0])
        if self.fusion == "concat":
            h = r.view(g, b, -1)
        else:
            weights = run_mlp([self.score], r)[0].view(g, b, c).softmax(-1)
            h = (weights.unsqueeze(-1) * r.view(g, b, c, -1)).sum(2)
        return run_mlp([self.state_h], h)[0]

    def recur(self, hp: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The frames' state-layer parts [G, B, T, H] (a copy: added to in place) and controls
        [B, T, m] -> the last frame's state [G, B, latent], from x_{-1} = 0 and u_{-1} = 0.
        """
        g, b, t, _ = hp.shape
        # u_{t-1}'s term for every step at once: only x_{t-1}'s is left in the loop
        u = controls[:, :-1].reshape(1, -1, controls.shape[-1]) / self.scale[:, None]
        if t > 1:
            hp[:, :, 1:] += torch.bmm(u, self.wu_t).view(g, b, t - 1, -1)
        wx, (_, ws2, bs2) = self.wx_t, self.state2
        x = torch.bmm(torch.relu(hp[:, :, 0]), ws2).add_(bs2)  # x_{-1} = 0
        for i in range(1, t):
            x = torch.bmm(torch.relu(torch.baddbmm(hp[:, :, i], x, wx)), ws2).add_(bs2)
        return x

    def encode(
        self, emb: torch.Tensor, controls: torch.Tensor, frame_ids=None, frames=None
    ) -> torch.Tensor:
        """Embeddings [B, T, C, D], controls [B, T, m] -> the last frame's state [G, B, latent].

        With ``frame_ids`` (a key per window position) and ``frames`` (a dict the caller keeps
        across steps), each frame's features are computed once and reused while the frame is in
        the window: a step of a sliding window computes one frame, not T, to the same bits.
        """
        t = emb.shape[1]
        if frame_ids is None or frames is None:
            parts = [self.frame_features(emb[:, i]) for i in range(t)]
        else:
            for i, key in enumerate(frame_ids):
                if key not in frames:
                    frames[key] = self.frame_features(emb[:, i])
            for stale in set(frames) - set(frame_ids):
                del frames[stale]
            parts = [frames[key] for key in frame_ids]
        return self.recur(torch.stack(parts, 2), controls)

    @torch.inference_mode()
    def __call__(
        self, batch: dict, frames: dict | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``frames``: this group's cache of frame features, read with ``batch["frame_ids"]``."""
        emb = batch["embeddings"][self.backbone]
        x = self.encode(emb, batch["controls"], batch.get("frame_ids"), frames)
        scale = self.scale[:, None]
        if self.kind == "dh":
            out, _ = run_mlp(self.hyperplane, x)
            m = scale.shape[-1]
            out = out.unflatten(-1, (-1, m + 1))  # [G, B, K, m + 1]
            return (
                out[..., :m] / scale[:, :, None],
                out[..., m],
                torch.full(out.shape[:2], float("nan")),
            )
        out, hidden = run_mlp(self.barrier, x)
        barrier = torch.tanh(out[..., 0])
        grad = (1 - barrier**2).unsqueeze(-1) * self.barrier[-1][0]  # [G, B, in]: W is [G, 1, in]
        for (w, _, _), z in zip(reversed(self.barrier[:-1]), reversed(hidden), strict=True):
            grad = torch.bmm(grad * (z > 0), w)
        f, _ = run_mlp(self.f, x)
        g, _ = run_mlp(self.gx, x)
        g = g.view(*g.shape[:2], f.shape[-1], -1)
        a = (grad.unsqueeze(-1) * g).sum(-2) / scale
        return a[:, :, None], ((grad * f).sum(-1) + self.alpha * barrier)[..., None], barrier
