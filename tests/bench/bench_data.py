"""Data-side figures: backbone throughput, image decoding, one DataModule epoch at DeepAccident
size.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch
from PIL import Image

from lit_safety.backbones import Preprocess
from tests.bench.record import record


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


def embed_pipeline(
    frames: int = 48, towns: int = 2, workers: int = 2, vit_frames: int = 16
) -> None:
    """``embed`` on 1600x900 JPEGs (DeepAccident's size) against its bound, 1 / (1/forward +
    1/decode): the forward measured bare with every thread, decode-and-preprocess in one
    process times the cores, as if the two shared the machine without loss.
    """
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from lit_safety.backbones import IMAGENET_MEAN, IMAGENET_STD, create_backbone
    from lit_safety.backbones.vit import ViTBackbone, vc1_config
    from lit_safety.data.embedding import embed
    from lit_safety.data.frame_images import FrameImages
    from lit_safety.data.scenarios import read_scenarios
    from tests.fake_deepaccident import FakeSpec, make_fake_deepaccident

    cores = os.cpu_count() or 1
    tmp = Path(tempfile.mkdtemp())
    spec = FakeSpec(
        towns=tuple(f"Town0{i + 1}" for i in range(towns)),
        frames=frames,
        collision_frame=frames // 2,
        split_of_town={f"Town0{i + 1}": "train" for i in range(towns)},
    )
    root = make_fake_deepaccident(tmp / "data", spec, image_size=(1600, 900))
    s = read_scenarios(root)
    vitb = ViTBackbone(vc1_config(), "cls", Preprocess(224, IMAGENET_MEAN, IMAGENET_STD)).freeze()
    vitb.registered_name = "vitb-random"
    print(
        f"embed on 1600x900 JPEGs x {len(s.cameras)} cameras ({len(s.frames)} frames; ViT-B "
        f"{vit_frames}), {cores} cores:"
    )
    small = read_scenarios(
        make_fake_deepaccident(
            tmp / "small",
            FakeSpec(
                towns=("Town01",),
                frames=vit_frames,
                collision_frame=vit_frames // 2,
                split_of_town={"Town01": "train"},
            ),
            image_size=(1600, 900),
        )
    )
    # decoding dominates a small backbone: loader workers; the forward dominates ViT-B: none,
    # so the forward keeps every core
    for model, data, loaders in ((create_backbone("random-vit"), s, workers), (vitb, small, 0)):
        images = len(data.frames) * len(data.cameras)
        x = torch.randn(32, 3, model.preprocess.size, model.preprocess.size)
        with torch.inference_mode():
            forward = 32 / timed(lambda m=model, x=x: m(x), repeat=2)
        frames_ds = FrameImages(data, [model.preprocess], 0, min(len(data.frames), 24))
        decode = (
            len(frames_ds)
            * len(data.cameras)
            / timed(lambda d=frames_ds: [d[i] for i in range(len(d))], 1)
        )
        bound = 1 / (1 / forward + 1 / (decode * cores))
        data.content_hash()  # the images' digests: once per dataset, not the pipeline
        t = time.perf_counter()
        embed(data, model, tmp / "stores", batch_frames=8, workers=loaders, progress=False)
        got = images / (time.perf_counter() - t)
        settings = f"{model.preprocess.size} px, 1600x900 JPEGs, {loaders} loader workers"
        record(f"embed {model.name}", got, "img/s", "bound", bound, settings)
        record(f"embed {model.name}", got, "img/s", "bare forward", forward, settings)
        print(
            f"  {model.name:12s} ({model.preprocess.size} px, {loaders} workers): {got:6.1f} "
            "img/s; bare forward "
            f"{forward:6.1f}, decode+preprocess {decode:5.1f} per process, bound {bound:6.1f} "
            f"img/s: {got / bound:4.0%} of the bound, {got / forward:4.0%} of the forward"
        )
        if loaders:  # the bound takes decoding to scale with the cores: how far it does here
            everything = FrameImages(data, [model.preprocess], 0, len(data.frames))
            t = time.perf_counter()
            for _ in torch.utils.data.DataLoader(everything, batch_size=8, num_workers=loaders):
                pass
            apart = images / (time.perf_counter() - t)
            print(
                f"  {'':12s} decode+preprocess alone in {loaders} workers: {apart:6.1f} img/s "
                f"({apart / decode:.2f}x one process, not {cores}x); against that decode the "
                "bound is "
                f"{1 / (1 / forward + 1 / apart):6.1f} img/s, and embed reaches "
                f"{got * (1 / forward + 1 / apart):4.0%} of it"
            )
    second = create_backbone("random-vit")  # another backbone of the same preprocessing
    second.registered_name = "random-vit-2"
    two = [create_backbone("random-vit"), second]
    t = time.perf_counter()
    for b in two:
        embed(s, b, tmp / "apart", batch_frames=8, workers=workers, progress=False)
    apart = time.perf_counter() - t
    t = time.perf_counter()
    embed(s, two, tmp / "together", batch_frames=8, workers=workers, progress=False)
    together = time.perf_counter() - t
    print(
        f"  two 64 px backbones: one pass {together:.2f} s (each image decoded and preprocessed "
        "once), "
        f"a pass each {apart:.2f} s ({apart / together:.2f}x)"
    )
    shutil.rmtree(tmp, ignore_errors=True)


def datamodule_epoch(
    frames: int = 57_000, cameras: int = 6, dim: int = 768, batch: int = 48
) -> None:
    from torch.utils.data import BatchSampler, DataLoader, RandomSampler

    from lit_safety.data.windows import SegmentWindows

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
        f"SafetyDataModule epoch at DeepAccident size ({frames} frames x {cameras} cameras x "
        f"{dim}, "
        f"{gb:.2f} GB float16, {len(ds)} segments, batch {batch}): {t:.2f} s"
    )


def _memory() -> dict[str, float]:
    """This process's peak RSS, and its RSS and PSS now, in GB (Linux /proc)."""
    import resource

    now = {}
    for line in open("/proc/self/smaps_rollup"):
        key, *rest = line.split()
        if key in ("Rss:", "Pss:"):
            now[key[:-1].lower()] = int(rest[0]) / 1e6
    return {"peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, **now}


def _mapped_pss(name: str) -> float:
    """GB of PSS in this process's mappings of files named ``name``."""
    total, inside = 0, False
    for line in open("/proc/self/smaps"):
        parts = line.split()
        if "-" in parts[0] and len(parts) >= 5:  # a mapping's header line
            inside = parts[-1].endswith(name)
        elif inside and parts[0] == "Pss:":
            total += int(parts[1])
    return total / 1e6


def _result(out, procs) -> dict:
    """A worker's figures; an error naming the worker that died, rather than a wait forever."""
    import queue

    while True:
        try:
            return out.get(timeout=5)
        except queue.Empty:
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"store worker exited with {dead[0].exitcode}") from None


def _store_worker(path: str, copy: bool, epochs: int, barrier, out) -> None:
    """One sweep worker's view of a store: load it, then ``epochs`` of shuffled batches of 48."""
    from lit_safety.data.store import ARRAY, EmbeddingStore
    from lit_safety.data.windows import SegmentWindows

    torch.set_num_threads(1)
    before = _memory()["pss"]  # the interpreter, torch and the project, before any store
    emb = EmbeddingStore(path).load()
    emb = emb.clone() if copy else emb  # the old load(): a private copy of the whole array
    n = len(emb)
    first = np.arange(0, n - 5, 5)
    segs = pd.DataFrame({"first": first, "label": first % 3, "town": "Town01", "scenario": "s"})
    ds = SegmentWindows({"b": emb}, torch.zeros(n, 2), segs, 5)
    barrier.wait()  # every worker holds its store before any trains
    rng = np.random.default_rng(0)
    for _ in range(epochs):
        for idx in np.array_split(rng.permutation(len(ds)), len(ds) // 48):
            ds[idx]["embeddings"]["b"].sum()
    barrier.wait()  # and is alive while each measures: PSS splits what they share
    got = {**_memory(), "before": before, "mapped": _mapped_pss(ARRAY)}
    barrier.wait()
    out.put(got)


def store_memory(frames: int = 57_000, cameras: int = 6, dim: int = 768) -> None:
    """Peak RSS and PSS per worker, 1 and 2 workers, training from the memory-mapped store
    against the private copy every worker held before (the baseline), in the same run."""
    import json
    import multiprocessing as mp
    import tempfile
    from pathlib import Path

    from lit_safety.data.store import ARRAY, FORMAT_VERSION, MANIFEST

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "store"
        path.mkdir()
        arr = np.lib.format.open_memmap(path / ARRAY, "w+", np.float16, (frames, cameras, dim))
        for s in range(0, frames, 4096):
            arr[s : s + 4096] = np.random.default_rng(s).standard_normal(
                (min(4096, frames - s), cameras, dim)
            )
        arr.flush()
        del arr
        (path / MANIFEST).write_text(
            json.dumps(
                {
                    "format": FORMAT_VERSION,
                    "backbone": "synthetic",
                    "dataset_hash": "synthetic",
                    "weights_hash": "synthetic",
                    "frames": frames,
                    "embed_dim": dim,
                    "cameras": [f"c{i}" for i in range(cameras)],
                }
            )
        )
        gb = frames * cameras * dim * 2 / 1e9
        print(
            f"store memory, {frames} frames x {cameras} x {dim} float16 ({gb:.2f} GB), one epoch "
            "per worker:"
        )
        ctx = mp.get_context("spawn")
        for copy in (True, False):
            for n in (1, 2):
                barrier, out = ctx.Barrier(n), ctx.Queue()
                args = (str(path), copy, 1, barrier, out)
                procs = [ctx.Process(target=_store_worker, args=args) for _ in range(n)]
                for p in procs:
                    p.start()
                got = [_result(out, procs) for _ in procs]
                for p in procs:
                    p.join()
                label = "private copy (before)" if copy else "memory map (now)"
                print(
                    f"  {label}, {n} worker(s): per worker peak RSS "
                    f"{max(g['peak_rss'] for g in got):.2f} GB, PSS "
                    f"{max(g['pss'] for g in got):.2f} GB; "
                    f"PSS of all workers {sum(g['pss'] for g in got):.2f} GB, of which the mapped "
                    "store "
                    f"{sum(g['mapped'] for g in got):.2f} GB",
                    flush=True,
                )


def main() -> None:
    torch.manual_seed(0)
    backbone_throughput()
    decode_throughput()
    datamodule_epoch()
    store_memory()  # before the embedding bench, whose models the forked workers would inherit
    embed_pipeline()


if __name__ == "__main__":
    main()
