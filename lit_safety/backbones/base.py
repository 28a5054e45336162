"""What every backbone is: a frozen image encoder with its own preprocessing.

Every backbone maps a batch of preprocessed images to one embedding per image, carries its own
preprocessing, and reports a hash of its weights so that embedding stores record what made them.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn

from lit_safety.errors import UserError

KEPT_WEIGHTS = "weights.safetensors"  # a store's own copy of what made it (``keep_weights``)
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)


def weights_dir() -> Path:
    """Where local weights live: ``$LIT_SAFETY_WEIGHTS``, else ``~/.cache/lit_safety/weights``."""
    default = Path.home() / ".cache" / "lit_safety" / "weights"
    return Path(os.environ.get("LIT_SAFETY_WEIGHTS", default))


class MissingWeights(UserError, FileNotFoundError):
    """A backbone's weights are not on this machine; the message says how to get them."""


@dataclass(frozen=True)
class Preprocess:
    """Resize the short side, centre-crop, scale to [0, 1], normalise: runs in loader workers."""

    size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    resample: str = "bicubic"

    def draft_request(self, size: tuple[int, int]) -> tuple[int, int] | None:
        """The size to ask a JPEG decoder for (``Image.draft``: the smallest DCT scale at least
        this big), or None where the image is less than twice the target: decoding at 1/2, 1/4
        or 1/8 scale costs a fraction of a full decode (11 against 28 ms at 1600x900).
        """
        w, h = size
        scale = self.size / min(w, h)
        if scale >= 0.5:
            return None
        return max(self.size, round(w * scale)), max(self.size, round(h * scale))

    def __call__(self, img: Image.Image) -> torch.Tensor:
        if img.format == "JPEG" and (request := self.draft_request(img.size)):
            img.draft("RGB", request)
        w, h = img.size
        scale = self.size / min(w, h)
        nw, nh = max(self.size, round(w * scale)), max(self.size, round(h * scale))
        if (nw, nh) != (w, h):
            img = img.resize((nw, nh), getattr(Image.Resampling, self.resample.upper()))
        left, top = (nw - self.size) // 2, (nh - self.size) // 2
        img = img.crop((left, top, left + self.size, top + self.size))
        x = torch.from_numpy(np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0)
        mean, std = torch.tensor(self.mean), torch.tensor(self.std)
        return ((x - mean) / std).permute(2, 0, 1).contiguous()


class Backbone(nn.Module):
    """A frozen image encoder: ``forward(pixels [N, 3, S, S]) -> [N, embed_dim]``."""

    registered_name: str = ""  # set by ``BACKBONES.register``
    embed_dim: int = 0
    preprocess: Preprocess

    @property
    def name(self) -> str:
        """The registry key it was built from: stores and members record it."""
        return self.registered_name

    def freeze(self) -> Backbone:
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    def keep_weights(self, folder: Path) -> None:
        """Write these weights into ``folder`` (a store this backbone made, as ``KEPT_WEIGHTS``)
        where they are a local file that another pre-training can replace (``ae-conv``'s, in a
        folder that every clone shares): the store then carries what made it. Published weights
        (CLIP, VC-1) are the same everywhere and are not copied. A copy already there is kept.
        """

    def weights_hash(self) -> str:
        h = hashlib.sha256()
        for key, value in sorted(self.state_dict().items()):
            h.update(key.encode())
            h.update(value.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    def describe(self) -> dict:
        return {
            "backbone": self.name,
            "embed_dim": self.embed_dim,
            "weights_hash": self.weights_hash(),
            "preprocessing": asdict(self.preprocess),
        }
