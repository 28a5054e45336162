"""ViT backbones on transformers' ``ViTModel``: VC-1 (converted from its timm/MAE checkpoint)
and a small seeded random ViT that needs no download.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from lit_safety.backbones.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    MissingWeights,
    Preprocess,
    weights_dir,
)
from lit_safety.config import ConfigError
from lit_safety.errors import DataError
from lit_safety.registry import BACKBONES

if TYPE_CHECKING:  # annotations only: transformers loads when a ViT is built
    from transformers import ViTConfig

VC1_URL = "https://dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth"


# timm block key -> transformers >= 5 ``ViTModel`` key (transformers 4 names in LEGACY_NAMES)
BLOCK_NAMES = {
    "norm1": "layernorm_before",
    "norm2": "layernorm_after",
    "attn.proj": "attention.o_proj",
    "mlp.fc1": "mlp.fc1",
    "mlp.fc2": "mlp.fc2",
}
QKV_NAMES = ("attention.q_proj", "attention.k_proj", "attention.v_proj")
LEGACY_NAMES = {
    "layers.": "encoder.layer.",
    "attention.o_proj": "attention.output.dense",
    "attention.q_proj": "attention.attention.query",
    "attention.k_proj": "attention.attention.key",
    "attention.v_proj": "attention.attention.value",
    "mlp.fc1": "intermediate.dense",
    "mlp.fc2": "output.dense",
}


def timm_vit_to_hf(state: dict[str, torch.Tensor], legacy: bool = False) -> dict[str, torch.Tensor]:
    """Map a timm/MAE ViT state dict onto ``ViTModel`` names; split fused qkv into q, k, v.

    MAE decoder, head and mask-token keys are dropped: VC-1 is used as an encoder only.
    ``legacy`` gives transformers 4 names.
    """
    out = {
        "embeddings.cls_token": state["cls_token"],
        "embeddings.position_embeddings": state["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": state["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": state["patch_embed.proj.bias"],
        "layernorm.weight": state["norm.weight"],
        "layernorm.bias": state["norm.bias"],
    }
    blocks = sorted({int(k.split(".")[1]) for k in state if k.startswith("blocks.")})
    for i in blocks:
        src, dst = f"blocks.{i}.", f"layers.{i}."
        for p in ("weight", "bias"):
            for old, new in BLOCK_NAMES.items():
                out[f"{dst}{new}.{p}"] = state[f"{src}{old}.{p}"]
            for name, t in zip(QKV_NAMES, state[f"{src}attn.qkv.{p}"].chunk(3, dim=0), strict=True):
                out[f"{dst}{name}.{p}"] = t.contiguous()
    if legacy:
        renamed = {}
        for key, value in out.items():
            for a, b in LEGACY_NAMES.items():
                key = key.replace(a, b)
            renamed[key] = value
        out = renamed
    return out


class ViTBackbone(Backbone):
    """Embedding = CLS token after the final LayerNorm, or the mean over tokens."""

    def __init__(self, config: ViTConfig, pool: str, preprocess: Preprocess):
        super().__init__()
        from transformers import ViTModel  # transformers loads in seconds: only for a ViT

        self.model = ViTModel(config, add_pooling_layer=False)
        self.pool = pool
        self.embed_dim = config.hidden_size
        self.preprocess = preprocess

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        tokens = self.model(pixel_values=pixels).last_hidden_state
        return tokens[:, 0] if self.pool == "cls" else tokens.mean(dim=1)


def vc1_config(**overrides) -> ViTConfig:
    base = dict(
        image_size=224,
        patch_size=16,
        hidden_size=768,
        num_hidden_layers=12,
        num_attention_heads=12,
        intermediate_size=3072,
        layer_norm_eps=1e-6,
        qkv_bias=True,
        hidden_act="gelu",
    )
    from transformers import ViTConfig  # transformers loads in seconds: only for a ViT

    return ViTConfig(**{**base, **overrides})


@BACKBONES.register("vc1-vitb")
class VC1(ViTBackbone):
    """VC-1 ViT-B/16 (Majumdar et al. 2023) from its MAE checkpoint file (key ``"model"``)."""

    def __init__(self, weights: str | None = None, config: ViTConfig | None = None):
        config = config or vc1_config()
        super().__init__(config, "cls", Preprocess(config.image_size, IMAGENET_MEAN, IMAGENET_STD))
        path = Path(weights) if weights else weights_dir() / "vc1_vitb.pth"
        if not path.exists():
            raise MissingWeights(
                f"VC-1 weights not found at {path}. Download {VC1_URL} to {weights_dir()}/ "
                "(or pass --weights FILE). lit_safety never downloads weights itself."
            )
        try:  # weights_only: loading a checkpoint never runs code from it
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise DataError(
                f"{path}: holds more than tensors, so it is not loaded ({e}). Save only its "
                "'model' state dict (torch.save({'model': sd}, path)) from a trusted session."
            ) from None
        state = checkpoint.get("model", checkpoint)
        legacy = "encoder.layer.0.layernorm_before.weight" in self.model.state_dict()
        missing, _ = self.model.load_state_dict(timm_vit_to_hf(state, legacy), strict=False)
        if missing:
            raise DataError(f"{path}: converted VC-1 checkpoint lacks {missing[:5]}")


@BACKBONES.register("random-vit")
class RandomViT(ViTBackbone):
    """A small ViT with seeded random weights: an offline default with no download."""

    def __init__(self, weights: str | None = None, image_size: int = 64, seed: int = 0):
        from transformers import ViTConfig  # transformers loads in seconds: only for a ViT

        config = ViTConfig(
            image_size=image_size,
            patch_size=8,
            hidden_size=128,
            num_hidden_layers=4,
            num_attention_heads=4,
            intermediate_size=256,
            layer_norm_eps=1e-6,
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            super().__init__(config, "mean", Preprocess(image_size, (0.5,) * 3, (0.5,) * 3))
        if weights:
            raise ConfigError(
                "random-vit: weights: expected none (its weights are seeded and random), got "
                f"{weights!r}"
            )
