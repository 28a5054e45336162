"""Raw pixels (a worked example of a backbone plugin): the image shrunk to 8 x 8, flattened.

A baseline with nothing learned: a member on it shows what the trained and pretrained encoders
add. It needs no weights, so ``weights`` must stay unset.
"""

from __future__ import annotations

import torch

from lit_safety.backbones.base import Backbone, Preprocess
from lit_safety.errors import ConfigError
from lit_safety.registry import BACKBONES


@BACKBONES.register("pixels")
class Pixels(Backbone):
    def __init__(self, weights: str | None = None, size: int = 8):
        super().__init__()
        if weights is not None:
            raise ConfigError(f"pixels has no weights to load (got {weights!r})")
        self.embed_dim = 3 * size * size
        self.preprocess = Preprocess(size, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), resample="box")

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return pixels.flatten(1)
