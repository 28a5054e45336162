"""Online embedding of the current camera views, with the backbones that
made the training stores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from lit_safety.backbones import create_backbone
from lit_safety.backbones.base import KEPT_WEIGHTS
from lit_safety.data.store import EmbeddingStore
from lit_safety.errors import DataError


class OnlineEmbedder:
    """Embeds the current views with every backbone the filter's members use.

    Each backbone's weights must be those that made the member's training embeddings: a member
    trained on one ae-conv and run on another would see features it never learned.
    """

    def __init__(self, members, data_root: Path):
        self.backbones = {}
        for m in members:
            name = m.hparams.backbone
            if name in self.backbones:
                continue
            store = EmbeddingStore(Path(data_root) / "embeddings" / name)
            # the store's own copy where it keeps one: the shared weights file may since hold
            # another dataset's pre-training
            kept = store.path / KEPT_WEIGHTS
            backbone = create_backbone(name, weights=str(kept) if kept.exists() else None)
            made = store.manifest["weights_hash"]
            if made != backbone.weights_hash():
                copy = "its copy does not match" if kept.exists() else "it keeps no copy"
                raise DataError(
                    f"{name}: weights {backbone.weights_hash()} differ from those that made the "
                    f"training embeddings in {store.path} ({made}), and {copy} ({kept.name}): "
                    f"pre-train {name} again on that dataset (`make demo`, or `lit-safety "
                    "pretrain-backbone`) and embed it again"
                )
            self.backbones[name] = backbone

    @classmethod
    def from_ensemble(cls, ensemble, data_root) -> OnlineEmbedder:
        """The backbones of a fitted ensemble's (or a ``SafetyFilter``'s) members, each checked
        against the embedding store of ``data_root``, the dataset the members were trained on.
        """
        return cls(ensemble.models if hasattr(ensemble, "models") else ensemble.members, data_root)

    @torch.no_grad()
    def __call__(self, views: np.ndarray) -> dict[str, torch.Tensor]:
        images = [Image.fromarray(v) for v in views]
        return {
            name: b(torch.stack([b.preprocess(img) for img in images]))
            for name, b in self.backbones.items()
        }
