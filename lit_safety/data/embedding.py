"""``embed``: fill embedding stores (``store.py``) from a dataset's images, resumably.

Several backbones are embedded in one pass: each image is decoded once (JPEG draft mode to the
size the backbones need), each distinct preprocessing runs once, and every backbone's store
advances together. Each store keeps its own lock, progress file and manifest, so a pass killed
at any point resumes, and each store is byte for byte what embedding it alone would give.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from lit_safety.data.frame_images import FrameImages, worker_errors
from lit_safety.data.labels import DataError, read_json_mapping
from lit_safety.data.scenarios import ScenarioSet
from lit_safety.data.store import (
    ARRAY,
    FORMAT_VERSION,
    INDEX,
    LAYOUT,
    MANIFEST,
    PROGRESS,
    EmbeddingStore,
    read_progress,
    store_path,
    write_json,
)
from lit_safety.errors import ConfigError
from lit_safety.locks import file_lock
from lit_safety.progress import progress_bar

PRECISIONS = {"32": None, "16-mixed": torch.float16, "bf16-mixed": torch.bfloat16}


def embed(
    scenarios: ScenarioSet,
    backbone,
    root: str | os.PathLike | None = None,
    batch_frames: int = 32,
    workers: int = 2,
    progress: bool = True,
    device: str = "cpu",
    shard: tuple[int, int] = (0, 1),
    precision: str = "auto",
):
    """Embed every frame and camera once; a no-op when the store is current, resumable when not.

    ``backbone``: one backbone (returns its store) or a list (returns a list of stores), embedded
    in one pass over the images.

    ``shard`` (i, n): embed only the i-th of n frame ranges, so that n processes, on one machine
    or on several that share the folder, fill one store together. Each shard keeps its own
    progress file; the last to finish writes the index and the manifest and returns the store,
    the others return None. One writer per shard at a time: a second ``embed`` of the same shard
    waits for the first, then finds its work done.

    ``precision``: ``32``, ``16-mixed`` or ``bf16-mixed`` (the backbone under ``torch.autocast``),
    or ``auto``: 16-mixed on CUDA where the backbone allows it, else 32. Mixed precision is part
    of the store's key, so changing it embeds again.
    """
    i, n = shard
    if not 0 <= i < n:
        raise ConfigError(f"shard {i}/{n}: expected 0 <= i < n")
    backbones = list(backbone) if isinstance(backbone, list | tuple) else [backbone]
    dev = torch.device(device)
    part = "" if n == 1 else f".{i}of{n}"
    outs = {b.name: store_path(scenarios, b.name, root) for b in backbones}
    with ExitStack() as locks:
        for _, out in sorted(outs.items()):  # one lock order: no deadlock
            what = f"the embedding store {out}" + (f" (shard {i}/{n})" if n > 1 else "")
            locks.enter_context(file_lock(out.parent / f".{out.name}{part}.lock", what=what))
        jobs = [
            _prepare(scenarios, b, outs[b.name], shard, resolve_precision(precision, dev, b))
            for b in backbones
        ]
        pending = [j for j in jobs if isinstance(j, _Job)]
        for start in sorted({j.done for j in pending}):  # stores that resume from one frame
            group = [j for j in pending if j.done == start]
            _advance(scenarios, group, batch_frames, workers, progress, dev, shard)
        stores = [
            j if isinstance(j, EmbeddingStore) else _finish(scenarios, j, shard, dev) for j in jobs
        ]
    return stores if isinstance(backbone, list | tuple) else stores[0]


def resolve_precision(precision: str, device: torch.device, backbone) -> str:
    if precision == "auto":
        mixed_ok = getattr(backbone, "mixed_precision", True)
        return "16-mixed" if device.type == "cuda" and mixed_ok else "32"
    if precision not in PRECISIONS:
        raise ConfigError(
            f"precision {precision!r}: expected auto or one of {', '.join(PRECISIONS)}"
        )
    return precision


def shard_range(frames: int, shard: tuple[int, int]) -> tuple[int, int]:
    """The frames [start, stop) of shard i of n: n nearly equal, contiguous ranges."""
    i, n = shard
    return frames * i // n, frames * (i + 1) // n


@dataclass
class _Job:
    """One store's share of a pass: what it is keyed on, and how far this shard has got."""

    backbone: object
    out: Path
    want: dict  # the manifest to write
    key: dict  # what the array depends on
    precision: str
    frames: int
    start: int
    stop: int
    done: int
    progress_path: Path
    seconds: float = 0.0

    @property
    def layout_lock(self) -> Path:
        return self.out.parent / f".{self.out.name}.layout.lock"


def _prepare(scenarios, backbone, out: Path, shard: tuple[int, int], precision: str):
    """The store if it is current; else its array laid out and its resume point read."""
    want = {
        "format": FORMAT_VERSION,
        "dataset": scenarios.name,
        "dataset_root": str(scenarios.root),
        "dataset_hash": scenarios.content_hash(),
        "cameras": list(scenarios.cameras),
        "frames": len(scenarios.frames),
        **backbone.describe(),
    }
    if precision != "32":  # full-precision stores keep the key they always had
        want["precision"] = precision
    want = json.loads(json.dumps(want))  # tuples become lists, as they read back from disk
    keyed = ("dataset_hash", "cameras", "frames", "weights_hash", "preprocessing", "precision")
    key = {k: want[k] for k in keyed if k in want}
    if (out / MANIFEST).exists():
        have = json.loads((out / MANIFEST).read_text())
        changed = [k for k in keyed if have.get(k) != key.get(k)]
        if not changed:
            backbone.keep_weights(out)  # a store made before stores kept them gets its copy
            return EmbeddingStore(out)
        print(f"[embed] {out}: inputs changed ({', '.join(changed)}); embedding again")
    shape = (len(scenarios.frames), len(scenarios.cameras), backbone.embed_dim)
    out.parent.mkdir(parents=True, exist_ok=True)
    job = _Job(
        backbone,
        out,
        want,
        key,
        precision,
        shape[0],
        *shard_range(shape[0], shard),
        0,
        _progress_path(out, shard),
    )
    with file_lock(job.layout_lock, what=f"the layout of {out}"):
        _layout(out, key, shape, shard[1])
    job.done = job.start
    prog = read_progress(job.progress_path)
    if prog.get("key") == key:
        if not job.start <= prog["done"] <= job.stop:
            raise DataError(
                f"{job.progress_path}: done {prog['done']} lies outside this pass's frames "
                f"[{job.start}, {job.stop}]; delete it to embed this store from the start"
            )
        job.done = prog["done"]
    if job.done == job.start:
        write_json(job.progress_path, {"key": key, "done": job.done})
    return job


def _layout(out: Path, key: dict, shape: tuple, n: int) -> None:
    """The array for ``key``, created once for every shard (under the store's layout lock): kept
    if it was made for the same inputs and shard count, else made afresh.
    """
    layout = {"key": key, "shards": n, "shape": list(shape)}
    path = out / LAYOUT
    have = read_json_mapping(path) if path.exists() and (out / ARRAY).exists() else None
    if have is not None and not {"key", "shards"} <= set(have):
        raise DataError(f"{path}: expected {{key, shards, shape}}, got {have!r}; delete {out}")
    if have is not None and have["key"] == key:
        if have["shards"] != n:
            raise DataError(
                f"{out}: being embedded in {have['shards']} shards; run the other shards "
                f"with --shard i/{have['shards']}, or delete the folder to start again"
            )
        return
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    np.lib.format.open_memmap(out / ARRAY, mode="w+", dtype=np.float16, shape=shape).flush()
    write_json(path, layout)


def _advance(
    scenarios,
    jobs: list[_Job],
    batch_frames: int,
    workers: int,
    progress: bool,
    device: torch.device,
    shard: tuple[int, int],
) -> None:
    """Embed frames [done, stop) into every job's array (all at one ``done``), a batch at a time;
    each batch is flushed and its progress recorded before the next, so a kill loses at most it
    (a flush per batch measured no slower than one every 2 s).
    """
    done, stop = jobs[0].done, jobs[0].stop
    if done >= stop:
        return
    preprocesses = list(dict.fromkeys(j.backbone.preprocess for j in jobs))  # each distinct once
    which = [preprocesses.index(j.backbone.preprocess) for j in jobs]
    loader = DataLoader(
        FrameImages(scenarios, preprocesses, done, stop),
        batch_size=batch_frames,
        num_workers=workers,
        persistent_workers=False,
        pin_memory=device.type == "cuda",
    )
    arrays = [np.load(j.out / ARRAY, mmap_mode="r+") for j in jobs]
    models = [j.backbone.to(device) for j in jobs]
    label = "embed " + "+".join(j.backbone.name for j in jobs)
    label += f" {shard[0]}/{shard[1]}" if shard[1] > 1 else ""
    bar = progress_bar(
        total=stop - jobs[0].start,
        initial=done - jobs[0].start,
        desc=label,
        unit="frame",
        disable=not progress,
    )
    t0, images = time.time(), 0
    with torch.inference_mode(), worker_errors(), _threads_beside(workers, device):
        for batch in loader:
            b = len(batch[0])
            for job, model, array, k in zip(jobs, models, arrays, which, strict=True):
                array[done : done + b] = _forward(scenarios, model, job, batch[k], device, done)
                array.flush()
            done += b
            for job in jobs:  # after every array holds the batch
                job.done = done
                write_json(job.progress_path, {"key": job.key, "done": done})
            images += b * len(scenarios.cameras)
            bar.update(b)
            bar.set_postfix(img_s=f"{images / max(time.time() - t0, 1e-9):.0f}")
    bar.close()
    for job in jobs:
        job.seconds = time.time() - t0


def _forward(scenarios, model, job: _Job, pixels: torch.Tensor, device, row: int) -> np.ndarray:
    """[b, cameras, 3, S, S] -> float16 [b, cameras, D], refusing NaN, Inf and float16 overflow."""
    b, cams = pixels.shape[:2]
    dtype = PRECISIONS[job.precision]
    pixels = pixels.to(device, non_blocking=True).flatten(0, 1)
    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        emb = model(pixels)
    emb = emb.view(b, cams, -1).to("cpu", torch.float16)
    if not torch.isfinite(emb).all():
        row += int((~torch.isfinite(emb)).flatten(1).any(1).nonzero()[0])
        raise DataError(
            f"{model.name} gave NaN/Inf embeddings (or values beyond float16) for frame "
            f"{scenarios.image_path(row, scenarios.cameras[0])}"
        )
    return emb.numpy()


def _finish(scenarios, job: _Job, shard: tuple[int, int], device) -> EmbeddingStore | None:
    """With every shard's frames done, the index and then the manifest (last, atomically)."""
    out = job.out
    with file_lock(job.layout_lock, what=f"the layout of {out}"):
        for j in range(shard[1]):  # every shard done: this one completes the store
            path = _progress_path(out, (j, shard[1]))
            prog = read_progress(path)
            if (
                prog.get("key") != job.key
                or prog.get("done") != shard_range(job.frames, (j, shard[1]))[1]
            ):
                print(
                    f"[embed] {out}: shard {shard[0]}/{shard[1]} done; the store is complete when "
                    "every shard is (the last one writes its manifest)"
                )
                return None
        index = scenarios.frames.drop(columns=["split"])
        index.to_parquet(out / (INDEX + ".tmp"), index=False)
        os.replace(out / (INDEX + ".tmp"), out / INDEX)
        job.backbone.keep_weights(out)  # before the manifest: a complete store has them
        write_json(
            out / MANIFEST, {**job.want, "seconds": round(job.seconds, 2), "device": str(device)}
        )
        for j in range(shard[1]):
            _progress_path(out, (j, shard[1])).unlink(missing_ok=True)
        (out / LAYOUT).unlink(missing_ok=True)
    return EmbeddingStore(out)


def _progress_path(out: Path, shard: tuple[int, int]) -> Path:
    return out / (PROGRESS if shard[1] == 1 else f"progress-{shard[0]}of{shard[1]}.json")


@contextmanager
def _threads_beside(workers: int, device: torch.device):
    """On the CPU, the forward keeps the cores the loader workers leave: torch's idle threads
    spin, and two of them beside two decoding workers on 2 cores ran 1.5x slower than one.
    (A backbone whose forward dominates wants ``workers=0``: every core for the forward.)
    """
    before = torch.get_num_threads()
    if device.type == "cpu" and workers > 0:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) - workers))
    try:
        yield
    finally:
        torch.set_num_threads(before)
