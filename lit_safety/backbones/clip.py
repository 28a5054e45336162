"""CLIP ViT-B/32's vision tower (Radford et al. 2021) via transformers' ``CLIPVisionModel``."""

from __future__ import annotations

import os

import torch

from lit_safety.backbones.base import (
    CLIP_MEAN,
    CLIP_STD,
    Backbone,
    MissingWeights,
    Preprocess,
)
from lit_safety.registry import BACKBONES

CLIP_HUB_ID = "openai/clip-vit-base-patch32"


@BACKBONES.register("clip-vit-b32")
class CLIP(Backbone):
    """Embedding = mean over all output tokens (768-d), as in the authors' PVR-CBF code."""

    def __init__(self, weights: str | None = None, config=None):
        super().__init__()
        from transformers import CLIPVisionConfig, CLIPVisionModel

        if config is not None:  # tests: a tiny randomly initialised tower
            self.model = CLIPVisionModel(config)
        else:
            source = weights or CLIP_HUB_ID
            offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false")
            try:
                self.model = CLIPVisionModel.from_pretrained(source, local_files_only=offline)
            except OSError as e:
                raise MissingWeights(
                    f"CLIP weights not found ({source}): {e}. Put a saved CLIPVisionModel in a "
                    f"folder and pass --weights DIR, or, online, run "
                    f"`huggingface-cli download {CLIP_HUB_ID}` to fill the Hugging Face cache."
                ) from None
        cfg: CLIPVisionConfig = self.model.config
        self.embed_dim = cfg.hidden_size
        self.preprocess = Preprocess(cfg.image_size, CLIP_MEAN, CLIP_STD)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixels).last_hidden_state.mean(dim=1)
