"""Frozen vision backbones behind one registry: ``create_backbone(name, weights=...)``.

A backbone is one file in this folder that registers a ``Backbone`` subclass with
``@BACKBONES.register("name")``; the registry imports the folder's modules on first use.
"""

from __future__ import annotations

from lit_safety.backbones.base import (
    CLIP_MEAN,
    CLIP_STD,
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    MissingWeights,
    Preprocess,
    weights_dir,
)
from lit_safety.registry import BACKBONES

__all__ = [
    "BACKBONES",
    "CLIP_MEAN",
    "CLIP_STD",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Backbone",
    "MissingWeights",
    "Preprocess",
    "backbone_names",
    "create_backbone",
    "weights_dir",
]


def create_backbone(name: str, weights: str | None = None, **kwargs) -> Backbone:
    """Build a registered backbone, frozen and in eval mode."""
    return BACKBONES.get(name)(weights=weights, **kwargs).freeze()


def backbone_names() -> list[str]:
    return BACKBONES.names()
