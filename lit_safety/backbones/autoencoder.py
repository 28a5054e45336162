"""A small convolutional autoencoder, pre-trained by the platform on collected frames.

It is the offline backbone that has really been trained: a few minutes on CPU, with no download,
of reconstruction and, where the label files give them, of regressing the objects around the ego
(``pretrain(targets=...)``). ``pretrain`` writes safetensors weights plus a JSON
config; ``ae-conv`` loads them and embeds with the encoder.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from lit_safety.backbones.base import (
    KEPT_WEIGHTS,
    Backbone,
    MissingWeights,
    Preprocess,
    weights_dir,
)
from lit_safety.data.objects import frames_objects
from lit_safety.errors import DataError
from lit_safety.progress import progress_bar
from lit_safety.registry import BACKBONES

AE_NAME = "ae-conv"


def conv_encoder(latent: int, width: int = 32) -> nn.Sequential:
    layers, c = [], 3
    for w in (width, 2 * width, 4 * width, 4 * width):  # 64 -> 4 pixels
        layers += [nn.Conv2d(c, w, 4, stride=2, padding=1), nn.GELU()]
        c = w
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(c * 16, latent))


def conv_decoder(latent: int, width: int = 32) -> nn.Sequential:
    c = 4 * width
    layers: list[nn.Module] = [nn.Linear(latent, c * 16), nn.Unflatten(1, (c, 4, 4))]
    for w in (4 * width, 2 * width, width):
        layers += [nn.ConvTranspose2d(c, w, 4, stride=2, padding=1), nn.GELU()]
        c = w
    return nn.Sequential(*layers, nn.ConvTranspose2d(c, 3, 4, stride=2, padding=1))


def default_path() -> Path:
    return weights_dir() / f"{AE_NAME}.safetensors"


def write_weights(out: Path, state: dict[str, torch.Tensor], config: dict) -> Path:
    """The encoder's state dict as safetensors and its config as JSON beside it, each written
    atomically, the weights last: a reader that finds them finds their config.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp))
    tmp_cfg = out.with_suffix(".json.tmp")
    tmp_cfg.write_text(json.dumps(config, indent=2))
    os.replace(tmp_cfg, out.with_suffix(".json"))
    os.replace(tmp, out)
    return out


@BACKBONES.register(AE_NAME)
class ConvAutoencoder(Backbone):
    def __init__(self, weights: str | None = None):
        super().__init__()
        path = Path(weights) if weights else default_path()
        config_path = path.with_suffix(".json")
        if not (path.exists() and config_path.exists()):
            raise MissingWeights(
                f"{AE_NAME} has no weights at {path} (with {config_path.name}). Pre-train it on "
                "collected frames with `lit-safety pretrain-backbone --data DATASET_DIR` (a few "
                "minutes on CPU)."
            )
        cfg = json.loads(config_path.read_text())
        self.config = cfg
        self.encoder = conv_encoder(cfg["latent"])
        self.encoder.load_state_dict(load_file(path, device="cpu"))
        self.embed_dim = cfg["latent"]
        self.preprocess = Preprocess(cfg["image_size"], (0.5,) * 3, (0.5,) * 3)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.encoder(pixels)

    def keep_weights(self, folder: Path) -> None:
        # a store's folder is made afresh when its weights change, so a copy there is this one
        if not (Path(folder) / KEPT_WEIGHTS).exists():
            write_weights(Path(folder) / KEPT_WEIGHTS, self.encoder.state_dict(), self.config)


def pretrain(
    images: torch.Tensor,
    out: Path | None = None,
    latent: int = 256,
    epochs: int = 6,
    batch_size: int = 128,
    lr: float = 2e-3,
    seed: int = 0,
    progress: bool = True,
    targets: torch.Tensor | None = None,
    targets_weight: float = 1.0,
) -> Path:
    """Train encoder and decoder on ``images`` [N, 3, 64, 64] (preprocessed) by reconstruction.

    ``targets`` [F, K] (F frames, N = F·M images, a frame's M cameras in a row): a head on the
    frame's M latents also regresses them, weighted by ``targets_weight``. Reconstruction spends
    the latent on the road, which fills the image; the few pixels of a car barely move the error,
    yet where the cars are and how fast they go decide the labels. The head is dropped after
    training: the backbone stays an image encoder, one camera at a time.
    """
    out = Path(out) if out else default_path()
    group = 1 if targets is None else len(images) // len(targets)
    if targets is not None and len(targets) * group != len(images):
        raise ValueError(
            f"{len(images)} images are not a whole number of cameras for {len(targets)} target rows"
        )
    torch.manual_seed(seed)
    enc, dec = conv_encoder(latent), conv_decoder(latent)
    head = (
        None
        if targets is None
        else nn.Sequential(
            nn.Linear(latent * group, 256), nn.GELU(), nn.Linear(256, targets.shape[1])
        )
    )
    params = [*enc.parameters(), *dec.parameters(), *(head.parameters() if head else [])]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    frames, per_batch = len(images) // group, max(1, batch_size // group)
    steps = epochs * int(np.ceil(frames / per_batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    bar = progress_bar(total=steps, desc=f"pretrain {AE_NAME}", disable=not progress)
    t0, loss, obj_sum = time.time(), torch.tensor(0.0), 0.0
    for _ in range(epochs):
        obj_sum = 0.0  # the last epoch's mean objects error is recorded: one batch is noisy
        for idx in torch.randperm(frames, generator=gen).split(per_batch):
            x = images[(idx[:, None] * group + torch.arange(group)).flatten()]
            z = enc(x)
            loss = nn.functional.mse_loss(dec(z), x)
            total = loss
            if head is not None:
                obj = nn.functional.mse_loss(head(z.view(len(idx), -1)), targets[idx])
                total = loss + targets_weight * obj
                obj_sum += obj.item() * len(idx)
            opt.zero_grad()
            total.backward()
            opt.step()
            sched.step()
            bar.update()
            bar.set_postfix(mse=f"{loss.item():.4f}")
    bar.close()
    cfg = {
        "latent": latent,
        "image_size": 64,
        "epochs": epochs,
        "seed": seed,
        "images": len(images),
        "final_mse": loss.item(),
        "objects_weight": 0.0 if targets is None else targets_weight,
        "seconds": round(time.time() - t0, 1),
    }
    if head is not None:
        cfg["final_objects_mse"] = obj_sum / frames
    return write_weights(out, enc.state_dict(), cfg)


def pretrain_on(
    scenarios,
    out: Path | None = None,
    max_frames: int = 3000,
    epochs: int = 6,
    seed: int = 0,
    progress: bool = True,
    log=print,
    scenario_names=None,
    objects_weight: float = 1.0,
) -> Path:
    """Pre-train on ``max_frames`` randomly chosen frames (every camera) of a dataset.

    ``scenario_names`` limits the frames to those scenarios: the training split, so that no
    val, test or OOD image shapes the features that the members are scored on. The names are
    recorded in the weights' JSON. ``objects_weight`` > 0 also regresses each frame's label-file
    object lines (``objects.frames_objects``: the ego speed and the nearest objects' positions
    and velocities) from its cameras; 0 trains by reconstruction only.
    """
    rng = np.random.default_rng(seed)
    frames = scenarios.frames
    pool = (
        np.flatnonzero(frames.scenario.isin(scenario_names))
        if scenario_names is not None
        else np.arange(len(frames))
    )
    if len(pool) == 0:
        raise DataError(f"{scenarios.root}: no frames in the scenarios to pre-train on")
    rows = rng.choice(pool, size=min(max_frames, len(pool)), replace=False)
    used = sorted(set(frames.scenario.iloc[rows]))
    prep = Preprocess(64, (0.5,) * 3, (0.5,) * 3)
    images = torch.stack(
        [prep(scenarios.load_image(int(r), c)) for r in rows for c in scenarios.cameras]
    )
    log(
        f"[pretrain-backbone] {len(images)} images from {len(rows)} frames of {len(used)} "
        f"scenarios of {scenarios.root}"
    )
    targets = None
    if objects_weight:
        targets = torch.from_numpy(frames_objects(scenarios, rows))
    path = pretrain(
        images,
        out,
        epochs=epochs,
        seed=seed,
        progress=progress,
        targets=targets,
        targets_weight=objects_weight,
    )
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta["dataset"] = str(scenarios.root)
    meta["scenarios"] = used
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, meta_path)
    return path
