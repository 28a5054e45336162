"""Data-side figures: backbone throughput, image decoding, one DataModule epoch at DeepAccident size."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch
from PIL import Image

from lit_safety.backbones import Preprocess


def timed(fn, repeat=3):
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def backbone_throughput(batch: int = 16) -> None:
    from transformers import CLIPVisionConfig

    from lit_safety.backbones import IMAGENET_MEAN, IMAGENET_STD, create_backbone
    from lit_safety.backbones.autoencoder import conv_encoder
    from lit_safety.backbones.clip import CLIP
    from lit_safety.backbones.vit import ViTBackbone, vc1_config

    ae = conv_encoder(256).eval()
    models = {
        "random-vit (64 px)": (create_backbone("random-vit"), 64),
        "ae-conv (64 px)": (ae, 64),
        "clip-vit-b32 (224 px, random weights)": (CLIP(config=CLIPVisionConfig()).freeze(), 224),
        "vc1-vitb (224 px, random weights)": (
            ViTBackbone(vc1_config(), "cls", Preprocess(224, IMAGENET_MEAN, IMAGENET_STD)).freeze(),
            224,
        ),
    }
    print(f"backbone throughput, forward only, batch {batch}, {torch.get_num_threads()} threads:")
    for name, (model, size) in models.items():
        x = torch.randn(batch, 3, size, size)
        with torch.inference_mode():
            t = timed(lambda m=model, x=x: m(x), repeat=2)
        print(f"  {name:40s} {batch / t:8.1f} images/s")


def decode_throughput(n: int = 24) -> None:
    rng = np.random.default_rng(0)
    img = Image.fromarray(rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8))
    import io

    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=90)
    data = buf.getvalue()
    prep = Preprocess(224, (0.5,) * 3, (0.5,) * 3)

    def with_draft():
        for _ in range(n):
            prep(Image.open(io.BytesIO(data)))

    def full_decode():
        for _ in range(n):
            im = Image.open(io.BytesIO(data)).convert("RGB")
            im.load()
            prep(im)

    a, b = timed(with_draft, 1), timed(full_decode, 1)
    print(
        f"1600x900 JPEG -> 224 px tensor, one process: {n / a:.0f} images/s with JPEG draft "
        f"decoding, {n / b:.0f} images/s decoding in full ({b / a:.1f}x)"
    )


def datamodule_epoch(
    frames: int = 57_000, cameras: int = 6, dim: int = 768, batch: int = 48
) -> None:
    from torch.utils.data import BatchSampler, DataLoader, RandomSampler

    from lit_safety.data.datamodule import SegmentWindows

    emb = torch.randn(frames, cameras, dim).to(torch.float16)
    controls = torch.randn(frames, 2)
    first = np.arange(0, frames - 5, 5)
    segs = pd.DataFrame({"first": first, "label": first % 3, "town": "Town01", "scenario": "s"})
    ds = SegmentWindows({"vc1-vitb": emb}, controls, segs, 5)
    loader = DataLoader(ds, sampler=BatchSampler(RandomSampler(ds), batch, False), batch_size=None)

    def epoch():
        for b in loader:
            b["embeddings"]["vc1-vitb"].sum()

    t = timed(epoch, 2)
    gb = emb.numel() * 2 / 1e9
    print(
        f"SafetyDataModule epoch at DeepAccident size ({frames} frames x {cameras} cameras x {dim}, "
        f"{gb:.2f} GB float16, {len(ds)} segments, batch {batch}): {t:.2f} s"
    )


def main() -> None:
    torch.manual_seed(0)
    backbone_throughput()
    decode_throughput()
    datamodule_epoch()


if __name__ == "__main__":
    main()
