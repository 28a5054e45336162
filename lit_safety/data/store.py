"""Embeddings computed once per (dataset, backbone), so training never touches an image.

A store is a folder: ``embeddings.npy`` (float16 [frames, cameras, D], memory-mapped while it is
written), ``frames.parquet`` (the frame index) and ``manifest.json`` (dataset hash, backbone,
weights hash, preprocessing). The manifest is written last, atomically: a folder without it is
unfinished, and ``embed`` resumes it from ``progress.json`` (one ``progress-<i>of<n>.json`` per
shard when n processes embed it together; ``layout.json`` says for which inputs the array was made).
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from lit_safety.data.labels import DataError
from lit_safety.data.scenarios import ScenarioSet
from lit_safety.locks import file_lock

MANIFEST, PROGRESS, ARRAY, INDEX, LAYOUT = (
    "manifest.json",
    "progress.json",
    "embeddings.npy",
    "frames.parquet",
    "layout.json",
)
FORMAT_VERSION = 1


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    os.replace(tmp, path)


def store_path(
    scenarios: ScenarioSet, backbone: str, root: str | os.PathLike | None = None
) -> Path:
    return Path(root or scenarios.root / "embeddings") / backbone


class EmbeddingStore:
    """A finished store; opening an unfinished or inconsistent one raises ``DataError``."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        manifest = self.path / MANIFEST
        if not manifest.exists():
            hint = (
                " (unfinished: run `lit-safety embed` again to resume)"
                if self.path.exists()
                else ""
            )
            raise DataError(f"{manifest}: no embedding store manifest{hint}")
        self.manifest = json.loads(manifest.read_text())
        if self.manifest.get("format") != FORMAT_VERSION:
            raise DataError(
                f"{manifest}: format {self.manifest.get('format')}, expected {FORMAT_VERSION}"
            )
        self.array = np.load(self.path / ARRAY, mmap_mode="r")
        want = (self.manifest["frames"], len(self.manifest["cameras"]), self.manifest["embed_dim"])
        if self.array.shape != want or self.array.dtype != np.float16:
            raise DataError(
                f"{self.path / ARRAY}: shape {self.array.shape} {self.array.dtype}, "
                f"manifest expects {want} float16"
            )

    @property
    def backbone(self) -> str:
        return self.manifest["backbone"]

    @property
    def dataset_hash(self) -> str:
        return self.manifest["dataset_hash"]

    def check_matches(self, scenarios: ScenarioSet) -> None:
        if self.dataset_hash != scenarios.content_hash():
            raise DataError(
                f"{self.path / MANIFEST}: made from dataset hash {self.dataset_hash}, but "
                f"{scenarios.root} now hashes to {scenarios.content_hash()}; re-run `lit-safety embed`"
            )
        if self.manifest.get("source") != "objects" and list(self.manifest["cameras"]) != list(
            scenarios.cameras
        ):
            raise DataError(
                f"{self.path / MANIFEST}: cameras {self.manifest['cameras']}, dataset uses {list(scenarios.cameras)}"
            )

    def load(self, chunk: int = 8192) -> torch.Tensor:
        """The array as a float16 tensor over the memory map, checked for NaN and Inf.

        Nothing is copied: a batch reads its rows through the OS page cache, which every process
        on the host shares, so N sweep workers hold one copy of the store, not N. The tensor is
        read-only (the map is), and ``SegmentWindows`` only ever indexes it.
        """
        with warnings.catch_warnings():  # torch warns that the mapped array is not writable
            warnings.simplefilter("ignore", UserWarning)
            out = torch.from_numpy(self.array)
        for start in range(0, len(out), chunk):
            block = out[start : start + chunk]
            if not torch.isfinite(block).all():
                bad = start + int((~torch.isfinite(block)).flatten(1).any(1).nonzero()[0])
                raise DataError(f"{self.path / ARRAY}: frame row {bad} holds NaN or Inf embeddings")
        return out


@contextmanager
def worker_errors():
    """A ``DataError`` raised in a DataLoader worker arrives wrapped in the worker's traceback text;
    re-raise it as its own one-line message, the path first.
    """
    try:
        yield
    except DataError as e:
        text = str(e)
        if "Original Traceback" not in text:
            raise
        last = text.strip().splitlines()[-1]
        raise DataError(last.split("DataError: ", 1)[-1]) from None


class _FrameImages(Dataset):
    """All cameras of frames ``start`` .. ``stop - 1``, preprocessed: runs in loader workers."""

    def __init__(self, scenarios: ScenarioSet, preprocess, start: int, stop: int):
        self.scenarios, self.preprocess, self.start, self.stop = scenarios, preprocess, start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> torch.Tensor:
        row = self.start + i
        return torch.stack(
            [self.preprocess(self.scenarios.load_image(row, c)) for c in self.scenarios.cameras]
        )


def shard_range(frames: int, shard: tuple[int, int]) -> tuple[int, int]:
    """The frames [start, stop) of shard i of n: n nearly equal, contiguous ranges."""
    i, n = shard
    return frames * i // n, frames * (i + 1) // n


def _progress_path(out: Path, shard: tuple[int, int]) -> Path:
    return out / (PROGRESS if shard[1] == 1 else f"progress-{shard[0]}of{shard[1]}.json")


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
) -> EmbeddingStore | None:
    """Embed every frame and camera once; a no-op when the store is current, resumable when not.

    ``precision``: ``32``, ``16-mixed`` or ``bf16-mixed`` (the backbone under ``torch.autocast``),
    or ``auto``: 16-mixed on CUDA where the backbone allows it, else 32. Mixed precision is part
    of the store's key, so changing it embeds again.

    ``shard`` (i, n): embed only the i-th of n frame ranges, so that n processes, on one machine
    or on several that share the folder, fill one store together. Each shard keeps its own
    progress file; the last to finish writes the index and the manifest and returns the store,
    the others return None. One writer per shard at a time: a second ``embed`` of the same shard
    waits for the first, then finds its work done.
    """
    i, n = shard
    if not 0 <= i < n:
        raise ValueError(f"shard {i}/{n}: expected 0 <= i < n")
    precision = resolve_precision(precision, torch.device(device), backbone)
    out = store_path(scenarios, backbone.name, root)
    part = "" if n == 1 else f".{i}of{n}"
    what = f"the embedding store {out}" + (f" (shard {i}/{n})" if n > 1 else "")
    with file_lock(out.parent / f".{out.name}{part}.lock", what=what):
        return _embed(scenarios, backbone, out, batch_frames, workers, progress,
                      torch.device(device), shard, precision)  # fmt: skip


PRECISIONS = {"32": None, "16-mixed": torch.float16, "bf16-mixed": torch.bfloat16}


def resolve_precision(precision: str, device: torch.device, backbone) -> str:
    if precision == "auto":
        mixed_ok = getattr(backbone, "mixed_precision", True)
        return "16-mixed" if device.type == "cuda" and mixed_ok else "32"
    if precision not in PRECISIONS:
        raise ValueError(
            f"precision {precision!r}: expected auto or one of {', '.join(PRECISIONS)}"
        )
    return precision


def _layout(out: Path, key: dict, shape: tuple, n: int) -> None:
    """The array for ``key``, created once for every shard (under the store's layout lock): kept
    if it was made for the same inputs and shard count, else made afresh.
    """
    layout = {"key": key, "shards": n, "shape": list(shape)}
    path = out / LAYOUT
    have = json.loads(path.read_text()) if path.exists() and (out / ARRAY).exists() else None
    if have is not None and have["key"] == key:
        if have["shards"] != n:
            raise DataError(f"{out}: being embedded in {have['shards']} shards; run the other shards "
                            f"with --shard i/{have['shards']}, or delete the folder to start again")  # fmt: skip
        return
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    np.lib.format.open_memmap(out / ARRAY, mode="w+", dtype=np.float16, shape=shape).flush()
    write_json(path, layout)


def _embed(scenarios, backbone, out: Path, batch_frames: int, workers: int, progress: bool,
           device: torch.device, shard: tuple[int, int], precision: str = "32"):  # fmt: skip
    """Embed this shard's frames into ``out``, resuming from its progress file; the last shard
    to finish completes the store.

    One function (80 lines) on purpose: the resume state (manifest, progress, the memory map)
    and the loop that advances it are read together, as one crash-safe procedure.
    """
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
    key = {
        k: want[k] for k in ("dataset_hash", "cameras", "frames", "weights_hash", "preprocessing")
    }
    if "precision" in want:
        key["precision"] = want["precision"]
    if (out / MANIFEST).exists():
        have = json.loads((out / MANIFEST).read_text())
        if all(have.get(k) == v for k, v in key.items()) and have.get("precision") == key.get(
            "precision"
        ):
            return EmbeddingStore(out)
        changed = [k for k, v in key.items() if have.get(k) != v]
        print(f"[embed] {out}: inputs changed ({', '.join(changed)}); embedding again")
    shape = (len(scenarios.frames), len(scenarios.cameras), backbone.embed_dim)
    out.parent.mkdir(parents=True, exist_ok=True)
    layout_lock = out.parent / f".{out.name}.layout.lock"
    with file_lock(layout_lock, what=f"the layout of {out}"):
        _layout(out, key, shape, shard[1])
    start, stop = shard_range(shape[0], shard)
    done, progress_path = start, _progress_path(out, shard)
    if progress_path.exists():
        prog = json.loads(progress_path.read_text())
        if prog.get("key") == key:
            done = prog["done"]
    if done == start:
        write_json(progress_path, {"key": key, "done": done})
    array = np.load(out / ARRAY, mmap_mode="r+")
    n_cams = array.shape[1]
    cuda = device.type == "cuda"
    loader = DataLoader(_FrameImages(scenarios, backbone.preprocess, done, stop), batch_size=batch_frames,
                        num_workers=workers, persistent_workers=False, pin_memory=cuda)  # fmt: skip
    label = f"embed {backbone.name}" + (f" {shard[0]}/{shard[1]}" if shard[1] > 1 else "")
    bar = tqdm(
        total=stop - start, initial=done - start, desc=label, unit="frame", disable=not progress
    )
    backbone = backbone.to(device)
    t0, images = time.time(), 0
    dtype = PRECISIONS[precision]
    with torch.inference_mode(), worker_errors():
        for pixels in loader:
            b = len(pixels)
            pixels = pixels.to(device, non_blocking=True).flatten(0, 1)
            with torch.autocast(
                device.type, dtype=dtype or torch.float32, enabled=dtype is not None
            ):
                emb = backbone(pixels)
            emb = emb.view(b, n_cams, -1).to("cpu", torch.float16)
            if not torch.isfinite(emb).all():
                row = done + int((~torch.isfinite(emb)).flatten(1).any(1).nonzero()[0])
                raise DataError(
                    f"{backbone.name} gave NaN/Inf embeddings (or values beyond float16) for frame "
                    f"{scenarios.image_path(row, scenarios.cameras[0])}"
                )
            array[done : done + b] = emb.numpy()
            array.flush()
            done += b
            write_json(progress_path, {"key": key, "done": done})
            images += b * n_cams
            bar.update(b)
            bar.set_postfix(img_s=f"{images / max(time.time() - t0, 1e-9):.0f}")
    bar.close()
    del array
    with file_lock(layout_lock, what=f"the layout of {out}"):
        for j in range(shard[1]):  # every shard done: this one completes the store
            path = _progress_path(out, (j, shard[1]))
            prog = json.loads(path.read_text()) if path.exists() else {}
            if (
                prog.get("key") != key
                or prog.get("done") != shard_range(shape[0], (j, shard[1]))[1]
            ):
                print(f"[embed] {out}: shard {shard[0]}/{shard[1]} done; the store is complete when "
                      "every shard is (the last one writes its manifest)")  # fmt: skip
                return None
        index = scenarios.frames.drop(columns=["split"])
        index.to_parquet(out / (INDEX + ".tmp"), index=False)
        os.replace(out / (INDEX + ".tmp"), out / INDEX)
        write_json(
            out / MANIFEST, {**want, "seconds": round(time.time() - t0, 2), "device": str(device)}
        )
        for j in range(shard[1]):
            _progress_path(out, (j, shard[1])).unlink(missing_ok=True)
        (out / LAYOUT).unlink(missing_ok=True)
    return EmbeddingStore(out)


@torch.no_grad()
def layer_norm_stats(
    embeddings: torch.Tensor, eps: float = 1e-5, chunk: int = 2048
) -> torch.Tensor:
    """[N, M, D] (any float dtype, memory-mapped is fine) -> [N, M, 2] float32 (mean, 1/std),
    the statistics the members' ``nn.LayerNorm`` (eps 1e-5) computes, read in chunks so no copy
    of the store is made; ``StateEncoder.fuse`` takes them instead of normalising each batch.
    """
    out = torch.empty(*embeddings.shape[:-1], 2)
    for i in range(0, len(embeddings), chunk):
        part = embeddings[i : i + chunk].float()
        _, mean, rstd = torch.native_layer_norm(part, part.shape[-1:], None, None, eps)
        out[i : i + chunk, ..., 0], out[i : i + chunk, ..., 1] = mean[..., 0], rstd[..., 0]
    return out
