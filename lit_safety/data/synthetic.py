"""Synthetic embedding windows where the right answer is known: for tests and benchmarks.

Each segment has a hidden distance d to an obstacle, written into every camera's embedding
along a fixed direction, plus noise. d < 0 is a collision (label 1). In the band 0 <= d < 1 the
control decides: pushing forward (u0 = +1) is pre-collision (label 2), backing off (u0 = -1) is
normal. Far away (d >= 1) everything is normal. A constant classifier scores 0.5 balanced
accuracy; the true rule needs both the image and the control.

With ``steer=True`` the band's control is the steering's size instead: steering hard either
way (u1 = ±1, the side at random each frame) is pre-collision, straight ahead is normal. No
single hyperplane a·u + b >= 0 separates that (it rules out one side only); two do.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd
import torch

from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.data.labels import COLLISION, NORMAL, PRE_COLLISION
from lit_safety.data.splits import assign_splits


def synthetic_windows(
    segments: int,
    cameras: int = 3,
    dim: int = 16,
    window: int = 5,
    seed: int = 0,
    towns: int = 4,
    noise: float = 0.3,
    steer: bool = False,
    low: float = -1.0,
):
    """``low``: the least distance d (uniform on [low, 2)); above -1, fewer collisions."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(low, 2.0, segments)
    push = rng.random(segments) < 0.5
    label = np.where(d < 0, COLLISION, np.where((d < 1) & push, PRE_COLLISION, NORMAL))
    band = (d >= 0) & (d < 1)
    free = rng.uniform(-1, 1, segments)
    u0 = free if steer else np.where(band, np.where(push, 1.0, -1.0), free)
    u1 = np.where(band & push, 1.0, 0.0) if steer else np.zeros(segments)
    direction = rng.normal(size=(cameras, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    frames = segments * window
    emb = rng.standard_normal((frames, cameras, dim), dtype=np.float32)
    emb *= noise
    shift = 2.0 * np.repeat(d, window)
    for i in range(0, frames, 4096):  # in chunks: no float64 temporary of the whole array
        emb[i : i + 4096] += (shift[i : i + 4096, None, None] * direction[None]).astype(np.float32)
    # the side is drawn per frame: the state, which sees u_{t-1}, cannot tell it for u_t
    side = np.where(rng.random(frames) < 0.5, -1.0, 1.0) if steer else 1.0
    controls = np.stack(
        [np.repeat(u0, window), side * np.repeat(u1, window)], 1
    ) + 0.1 * rng.normal(size=(frames, 2))
    seg = pd.DataFrame(
        {
            "scenario": [f"syn{i:06d}" for i in range(segments)],
            "town": [f"town{i % towns}" for i in range(segments)],
            "first": np.arange(segments) * window,
            "label": label,
        }
    )
    return (
        torch.from_numpy(emb.astype(np.float16)),
        torch.from_numpy(controls.astype(np.float32)),
        seg,
    )


class SyntheticDataModule(SafetyDataModule):
    """A ``SafetyDataModule`` over ``synthetic_windows``; split by scenario as the real one."""

    def __init__(
        self,
        segments: int = 600,
        cameras: int = 3,
        dim: int = 16,
        seed: int = 0,
        backbone: str = "synthetic",
        batch_size: int = 48,
        ood_towns=(),
        steer: bool = False,
        low: float = -1.0,
        noise: float = 0.3,
        **kw,
    ):
        """``steer``, ``low`` and ``noise``: as ``synthetic_windows``."""
        super().__init__(
            data=f"synthetic:{segments}x{cameras}x{dim}:{seed}"
            + (f":steer:{low}" if steer else "")
            + (f":noise:{noise}" if noise != 0.3 else ""),
            backbones=[backbone],
            batch_size=batch_size,
            ood_towns=ood_towns,
            split_seed=seed,
            **kw,
        )
        self.size = (segments, cameras, dim, seed)
        self.rule = {"steer": steer, "low": low, "noise": noise}

    def setup(self, stage: str | None = None) -> None:
        if self.splits:
            return

        segments, cameras, dim, seed = self.size
        emb, controls, seg = synthetic_windows(
            segments, cameras, dim, self.hparams.window, seed, **self.rule
        )
        hp = self.hparams
        seg["split"] = assign_splits(
            seg, hp.val_fraction, hp.test_fraction, hp.split_seed, tuple(hp.ood_towns)
        )
        key = self.size if not self.rule["steer"] else (*self.size, self.rule["low"])
        key = key if self.rule["noise"] == 0.3 else (*key, "noise", self.rule["noise"])
        self._dataset_hash = hashlib.sha256(repr(key).encode()).hexdigest()[:16]
        self.build({self.backbones[0]: emb}, controls, seg)
