"""``SafetyTask``: the base LightningModule every member method extends.

A member answers, for a state x and control u, ``barrier(x)`` (B >= 0 is safe; CBF methods only)
and ``constraint(x) -> (a, b)``: the action is safe iff a(x)·u + b(x) >= 0, with u in the data's
own control units. Metrics follow the authors' segment rule: states are scored on all T frames
of a segment, actions on the first T-1 (those with a next state).
"""

from __future__ import annotations

import inspect

import lightning as L
import torch
from torch import nn
from torchmetrics.classification import MulticlassRecall

from lit_safety.errors import UnknownName
from lit_safety.methods.encoder import StateEncoder
from lit_safety.methods.heads import HEADS

SPLITS = ("val", "test", "ood_test")


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def hinge(
    values, safe, eps: float, w_safe: float = 1.0, w_unsafe: float = 1.0, scored=None
) -> torch.Tensor:
    """w_safe·mean_safe ReLU(eps - v) + w_unsafe·mean_unsafe ReLU(eps + v), over ``scored``.

    Each class is averaged on its own, so the rarer unsafe samples (about 1 in 5) weigh as much
    as the safe ones before ``w_unsafe`` adds more.
    """
    safe = safe.bool()
    scored = torch.ones_like(safe) if scored is None else scored.bool()
    return w_safe * masked_mean(torch.relu(eps - values), safe & scored) + w_unsafe * masked_mean(
        torch.relu(eps + values), ~safe & scored
    )


def row_values(a: torch.Tensor, b: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """[..., K]: a_k·u + b_k for rows a [..., K, m], b [..., K] and controls [..., m]."""
    return (a * controls.unsqueeze(-2)).sum(-1) + b


def binding_row(a: torch.Tensor, b: torch.Tensor, controls: torch.Tensor):
    """(a [..., m], b [...], value [...]): the row with the least a_k·u + b_k at each control."""
    values = row_values(a, b, controls)
    value, k = values.min(-1)
    a_k = a.gather(-2, k[..., None, None].expand(*k.shape, 1, a.shape[-1])).squeeze(-2)
    return a_k, b.gather(-1, k[..., None]).squeeze(-1), value


def action_scored(batch: dict) -> torch.Tensor | None:
    """[B, T-1] the scored actions of a batch (control-matched frames), or None for all."""
    scored = batch.get("action_scored")
    return None if scored is None else scored[:, :-1]


class SafetyTask(L.LightningModule):
    has_barrier = True
    # the mean of state and action balanced accuracy (action only for DH): a CBF member that
    # calls every state safe must not win on actions alone
    monitor, mode = "val/bal_acc", "max"

    def __init__(
        self,
        backbone: str,
        embed_dim: int,
        num_cameras: int,
        control_dim: int = 2,
        control_scale: list[float] | None = None,
        latent: int = 16,  # the state x's width
        camera_hidden: int = 16,  # each camera's projection's width
        state_hidden: int = 64,  # the recurrent state MLP's hidden width
        fusion: str = "attention",  # attention (the paper's weighted sum) or concat
        input_norm: str = "layer",  # layer (LayerNorm per embedding) or standard (per dimension)
        dropout: float = 0.0,  # dropout on the fused camera features while training
        # > 0: validate and keep an exponential moving average of the weights, updated every
        # step: it remembers about 1/(1 - ema) steps (33 at 0.97), so a training needs many
        # times that many steps, or the average still holds the first epochs' weights
        ema: float = 0.0,
        head: str = "member",  # the head's size: member (64, 64), deeper (95 x 5), wider (220, 220)
        hidden: list[int] | None = None,  # the head's hidden widths, in place of head's
        lr: float = 1e-3,  # Adam's learning rate
        weight_decay: float = 1e-3,  # Adam's weight decay
        eps: float = 0.1,  # the hinges' margin
        unsafe_weight: float = 1.0,  # the unsafe class's weight in each hinge
        blind: bool = False,  # zero the embeddings: a control-only reference member
        feasibility_weight: float = 0.0,  # > 0: penalise safe states that no control satisfies
        control_bounds: list[list[float]] | None = None,  # the QP's box [lo, hi] (the data's)
    ):
        """``fusion`` and ``input_norm``: how the cameras are combined and their embeddings
        scaled (``encoder.StateEncoder``).

        ``blind`` zeroes the embeddings (a weak control-only reference, kept for comparison).

        ``feasibility_weight`` > 0 penalises safe states whose constraint no control of the box
        ``control_bounds`` ([lo, hi], data units; the dataset's own by default) satisfies: the
        QP would then have no answer and fall back (``feasibility_penalty``).
        """
        super().__init__()
        self.save_hyperparameters()
        if head not in HEADS:
            raise ValueError(f"head must be one of {sorted(HEADS)}, got {head!r}")
        self.encoder = StateEncoder(
            embed_dim,
            num_cameras,
            control_dim,
            latent,
            camera_hidden,
            state_hidden,
            fusion,
            input_norm,
            dropout,
        )
        scale = torch.tensor(control_scale or [1.0] * control_dim, dtype=torch.float32)
        self.register_buffer("control_scale", scale)
        # ``ema``: the moving average of the weights, and whether it is in the parameters now
        self._average: list[torch.Tensor] | None = None
        self._averaged = False
        self.configure_models()
        self.metrics = nn.ModuleDict(
            {
                f"{s}_{k}": MulticlassRecall(num_classes=2, average=None)
                for s in SPLITS
                for k in self.scored()
            }
        )

    @classmethod
    def init_parameters(cls) -> list[inspect.Parameter]:
        """The keyword parameters of every ``__init__`` from this method up to ``SafetyTask``,
        with their annotations evaluated (the CLI's flag types).
        """
        out: dict[str, inspect.Parameter] = {}
        for klass in cls.__mro__:
            if "__init__" in vars(klass) and issubclass(klass, SafetyTask):
                for p in inspect.signature(klass.__init__, eval_str=True).parameters.values():
                    if p.name not in ("self", "args", "kwargs"):
                        out.setdefault(p.name, p)
        return list(out.values())

    @classmethod
    def hyperparameter_names(cls) -> set[str]:
        return {p.name for p in cls.init_parameters()}

    def scored(self) -> tuple[str, ...]:
        return ("state", "action") if self.has_barrier else ("action",)

    @property
    def head_sizes(self) -> list[int]:
        return list(self.hparams.hidden or HEADS[self.hparams.head])

    # --- to be given by each method -------------------------------------------------------
    def configure_models(self) -> None:
        raise NotImplementedError

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(
            f"{type(self).__name__} learns no barrier: it classifies actions only"
        )

    def constraint(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def losses(self, batch: dict, x: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    # --- shared ------------------------------------------------------------------------------
    def feasibility_penalty(self, a: torch.Tensor, b: torch.Tensor, state_safe) -> torch.Tensor:
        """Mean over safe states of ReLU(eps - max_{lo<=u<=hi} a·u + b).

        The maximum over a box has a closed form, b + Σ_j max(a_j lo_j, a_j hi_j), so a safe
        state whose best control still violates the constraint is pushed back to feasibility.
        With several rows (b [..., K]) each row is held to it on its own: necessary for the
        rows to have a common control, not sufficient.
        """
        hp = self.hparams
        if not hp.feasibility_weight or hp.control_bounds is None:
            return a.new_zeros(())
        lo, hi = (torch.tensor(v, dtype=a.dtype, device=a.device) for v in hp.control_bounds)
        best = b + torch.maximum(a * lo, a * hi).sum(-1)
        if best.dim() > state_safe.dim():
            state_safe = state_safe.unsqueeze(-1).expand_as(best)
        return hp.feasibility_weight * masked_mean(torch.relu(hp.eps - best), state_safe)

    def normalised(self, controls: torch.Tensor) -> torch.Tensor:
        return controls / self.control_scale

    def encode(self, batch: dict) -> torch.Tensor:
        name = self.hparams.backbone
        if name not in batch["embeddings"]:
            raise UnknownName(
                f"batch has no embeddings of backbone {name!r}; has {sorted(batch['embeddings'])}"
            )
        emb = batch["embeddings"][name]
        if emb.shape[-2:] != (self.hparams.num_cameras, self.hparams.embed_dim):
            raise ValueError(
                f"{name} embeddings have {tuple(emb.shape[-2:])} (cameras, width); this member was "
                f"built for ({self.hparams.num_cameras}, {self.hparams.embed_dim})"
            )
        if self.hparams.blind:
            return self.encoder(torch.zeros_like(emb), self.normalised(batch["controls"]))
        stats = batch.get("embedding_stats", {}).get(name)
        return self.encoder(emb, self.normalised(batch["controls"]), stats)

    def constraints(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every row of the constraint: a [..., K, m], b [..., K]; the action is safe iff
        a_k·u + b_k >= 0 for every k. One row (K = 1) unless a method learns several.
        """
        a, b = self.constraint(x)
        return a.unsqueeze(-2), b.unsqueeze(-1)

    def action_value(self, x: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """min_k a_k·u + b_k: >= 0 iff every row holds (a·u + b for one row)."""
        return row_values(*self.constraints(x), controls).amin(-1)

    @torch.no_grad()
    def predict_batch(self, batch: dict) -> dict[str, torch.Tensor]:
        """Per-frame outputs for scoring: B [B, T] (CBF only), a [B, T, m], b [B, T], a·u+b.

        With several rows, (a, b) is the row that binds at the logged control (the least
        a_k·u + b_k), so a·u + b is still the action's value.
        """
        x = self.encode(batch)
        a, b, value = binding_row(*self.constraints(x), batch["controls"])
        out = {"a": a, "b": b, "action_value": value}
        if self.has_barrier:
            out["state_value"] = self.barrier(x)
        return out

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        terms = self.losses(batch, self.encode(batch))
        # the epoch's batch-weighted means, summed here and logged once at the epoch's end:
        # ``self.log`` on every step cost 5 ms a step, a third of a DH step at batch 48
        n = len(batch["label"])
        for k, v in terms.items():
            self._train_sums[k] = self._train_sums.get(k, 0.0) + v.detach() * n
        self._train_count += n
        return terms["loss"]

    def on_train_epoch_start(self) -> None:
        self._train_sums, self._train_count = {}, 0
        self._swap_average(False)

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        decay = self.hparams.ema
        if not decay:
            return
        params = [p.detach() for p in self.parameters()]
        if self._average is None:
            self._average = [p.clone() for p in params]
        else:
            torch._foreach_lerp_(self._average, params, 1.0 - decay)

    def on_validation_epoch_start(self) -> None:
        self._swap_average(True)

    @torch.no_grad()
    def _swap_average(self, averaged: bool) -> None:
        """Put the moving average in the parameters (validation, and the weights ``KeepBest``
        keeps), or the trained weights back (training).
        """
        if self._average is None or self._averaged == averaged:
            return
        params = list(self.parameters())
        if averaged:
            self._trained = [p.detach().clone() for p in params]
        torch._foreach_copy_(params, self._average if averaged else self._trained)
        self._averaged = averaged

    def on_train_epoch_end(self) -> None:
        if self._train_count:
            self.log_dict(
                {f"train/{k}": v / self._train_count for k, v in self._train_sums.items()}
            )

    def transfer_batch_to_device(self, batch, device, dataloader_idx: int):
        """A batch is already in place on the CPU: Lightning's generic walk of it (every
        scenario name included) cost 2 ms a step for nothing.
        """
        if device.type == "cpu":
            return batch
        return super().transfer_batch_to_device(batch, device, dataloader_idx)

    def _score(self, batch: dict, split: str) -> None:
        out = self.predict_batch(batch)
        if self.has_barrier:
            self.metrics[f"{split}_state"].update(
                (out["state_value"] >= 0).long().flatten(), batch["state_safe"].long().flatten()
            )
        scored = action_scored(batch)
        scored = slice(None) if scored is None else scored.flatten()
        if isinstance(scored, torch.Tensor) and not scored.any():
            return
        self.metrics[f"{split}_action"].update(
            (out["action_value"][:, :-1] >= 0).long().flatten()[scored],
            batch["action_safe"][:, :-1].long().flatten()[scored],
        )

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._score(batch, "val")

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        names = getattr(self.trainer.datamodule, "test_split_names", ("test", "ood_test"))
        self._score(batch, names[dataloader_idx])

    def _log_split(self, split: str) -> None:
        balanced = []
        for kind in self.scored():
            metric = self.metrics[f"{split}_{kind}"]
            if not metric.update_called:
                continue
            unsafe, safe = metric.compute()
            balanced.append((safe + unsafe) / 2)
            self.log_dict(
                {
                    f"{split}/{kind}_safe_acc": safe,
                    f"{split}/{kind}_unsafe_acc": unsafe,
                    f"{split}/{kind}_bal_acc": balanced[-1],
                }
            )
            metric.reset()
        if balanced:
            self.log(f"{split}/bal_acc", torch.stack(balanced).mean())

    def on_validation_epoch_end(self) -> None:
        self._log_split("val")

    def on_test_epoch_end(self) -> None:
        for split in ("test", "ood_test"):
            self._log_split(split)

    def configure_optimizers(self):
        # fused: one kernel for every parameter's update (CPU and CUDA), the same arithmetic
        return torch.optim.Adam(
            self.parameters(),
            lr=self.hparams.lr,
            weight_decay=self.hparams.weight_decay,
            fused=True,
        )
