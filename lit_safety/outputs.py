"""Member outputs, computed once per (member, split) and then shared by every aggregation.

Below both ``aggregators/`` and ``ensembles/``: each reads these, neither reads the other here.

For each segment and frame a member gives B(x) (NaN for DH), the affine action constraint
(a, b) and its value a·u + b at the logged control. Scoring follows the authors' rule: states on
all T frames, actions on the first T-1.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lit_safety.errors import ConfigError
from lit_safety.metrics import frames


@dataclass
class Outputs:
    """N members on one split: values [N, S, T] (a: [N, S, T, m]) and labels [S, T]."""

    members: list[str]
    is_cbf: torch.Tensor
    state: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    action: torch.Tensor
    state_safe: torch.Tensor
    action_safe: torch.Tensor
    segment: torch.Tensor
    info: dict = field(default_factory=dict)
    action_scored: torch.Tensor | None = None  # [S, T] bool: control-matched frames (None: all)

    @property
    def n(self) -> int:
        return len(self.members)

    def select(self, idx: list[int]) -> Outputs:
        i = torch.as_tensor(idx, dtype=torch.long)
        # index_select copies whole members' blocks: 2-4x faster than indexing with a tensor
        pick = lambda t: t.index_select(0, i)  # noqa: E731
        return Outputs(
            [self.members[j] for j in idx],
            pick(self.is_cbf),
            pick(self.state),
            pick(self.a),
            pick(self.b),
            pick(self.action),
            self.state_safe,
            self.action_safe,
            self.segment,
            self.info,
            self.action_scored,
        )

    @staticmethod
    def stack(parts: list[Outputs]) -> Outputs:
        first = parts[0]
        for p in parts[1:]:
            if not torch.equal(p.segment, first.segment):
                raise ConfigError(
                    "members were scored on different segments; use one dataset and split seed"
                )
        cat = lambda k: torch.cat([getattr(p, k) for p in parts])  # noqa: E731
        return Outputs(
            sum((p.members for p in parts), []),
            cat("is_cbf"),
            cat("state"),
            cat("a"),
            cat("b"),
            cat("action"),
            first.state_safe,
            first.action_safe,
            first.segment,
            first.info,
            first.action_scored,
        )


@torch.no_grad()
def member_outputs(model, loader, key: str) -> Outputs:
    """One pass of one member over a split."""
    model.eval()
    parts: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("state", "a", "b", "action", "ss", "as", "seg", "sc")
    }
    for batch in loader:
        out = model.predict_batch(batch)
        state = out.get("state_value", torch.full_like(out["b"], float("nan")))
        for k, v in (
            ("state", state),
            ("a", out["a"]),
            ("b", out["b"]),
            ("action", out["action_value"]),
            ("ss", batch["state_safe"]),
            ("as", batch["action_safe"]),
            ("seg", batch["segment"]),
            ("sc", batch.get("action_scored", torch.ones_like(batch["action_safe"]))),
        ):
            parts[k].append(v)
    cat = {k: torch.cat(v) for k, v in parts.items()}
    return Outputs(
        [key],
        torch.tensor([model.has_barrier]),
        cat["state"][None],
        cat["a"][None],
        cat["b"][None],
        cat["action"][None],
        cat["ss"].bool(),
        cat["as"].bool(),
        cat["seg"],
        action_scored=cat["sc"].bool(),
    )


def cached(compute, name: str, context: str, cache_dir: Path | None) -> Outputs:
    """``compute()``, one member's outputs named ``name``, through an on-disk cache keyed by
    ``name`` and ``context`` (everything the outputs depend on).
    """
    if cache_dir is None:
        return compute()
    digest = hashlib.sha256(f"{name}|{context}".encode()).hexdigest()[:20]
    path = Path(cache_dir) / f"{digest}.safetensors"
    if path.exists():
        t = load_file(str(path))
        if "action_scored" in t:  # older caches lack the scored frames: computed again
            return Outputs(
                [name],
                t["is_cbf"].bool(),
                t["state"],
                t["a"],
                t["b"],
                t["action"],
                t["state_safe"].bool(),
                t["action_safe"].bool(),
                t["segment"],
                action_scored=t["action_scored"].bool(),
            )
    out = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {
        "is_cbf": out.is_cbf.to(torch.uint8),
        "state": out.state,
        "a": out.a,
        "b": out.b,
        "action": out.action,
        "state_safe": out.state_safe.to(torch.uint8),
        "action_safe": out.action_safe.to(torch.uint8),
        "segment": out.segment,
        "action_scored": out.action_scored.to(torch.uint8),
    }
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)
    return out


def cached_outputs(model, loader, key: str, context: str, cache_dir: Path | None) -> Outputs:
    """``member_outputs`` through the cache, keyed by member, dataset and split."""
    return cached(lambda: member_outputs(model, loader, key), key, context, cache_dir)


def labels(out: Outputs, kind: str) -> torch.Tensor:
    """[S, T'] labels of the scored frames: bool, or int8 with -1 where an action is unscored
    (not control-matched; ``stats.label_masks`` reads both).
    """
    f = frames(kind, out.action.shape[-1])
    if kind == "state":
        return out.state_safe[:, f]
    if out.action_scored is None or bool(out.action_scored.all()):
        return out.action_safe[:, f]
    scored = out.action_scored[:, f]
    return torch.where(
        scored, out.action_safe[:, f].to(torch.int8), torch.tensor(-1, dtype=torch.int8)
    )


def member_indices(out: Outputs, kind: str) -> list[int]:
    """The members scored for ``kind``: all for actions, the CBF members for states."""
    return list(range(out.n)) if kind == "action" else torch.nonzero(out.is_cbf).flatten().tolist()


def member_decisions(out: Outputs, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Decisions [N, S, T'] and the members they belong to (CBF members only for states)."""
    t = out.action.shape[-1]
    idx = torch.tensor(member_indices(out, kind), dtype=torch.long)
    values = out.action if kind == "action" else out.state
    return values[idx][..., frames(kind, t)] >= 0, idx
