"""Embeddings computed once per (dataset, backbone), so training never touches an image.

A store is a folder: ``embeddings.npy`` (float16 [frames, cameras, D], memory-mapped while it is
written), ``frames.parquet`` (the frame index) and ``manifest.json`` (dataset hash, backbone,
weights hash, preprocessing). The manifest is written last, atomically: a folder without it is
unfinished, and ``embed`` resumes it from ``progress.json``.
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

MANIFEST, PROGRESS, ARRAY, INDEX = (
    "manifest.json",
    "progress.json",
    "embeddings.npy",
    "frames.parquet",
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
    """All cameras of one frame, preprocessed: runs in loader workers."""

    def __init__(self, scenarios: ScenarioSet, preprocess, start: int):
        self.scenarios, self.preprocess, self.start = scenarios, preprocess, start

    def __len__(self) -> int:
        return len(self.scenarios.frames) - self.start

    def __getitem__(self, i: int) -> torch.Tensor:
        row = self.start + i
        return torch.stack(
            [self.preprocess(self.scenarios.load_image(row, c)) for c in self.scenarios.cameras]
        )


def embed(
    scenarios: ScenarioSet,
    backbone,
    root: str | os.PathLike | None = None,
    batch_frames: int = 32,
    workers: int = 2,
    progress: bool = True,
) -> EmbeddingStore:
    """Embed every frame and camera once; a no-op when the store is current, resumable when not.

    One writer per store at a time: a second ``embed`` of the same store waits for the first,
    then finds the store current (before, its fresh start deleted the files the first was writing).
    """
    out = store_path(scenarios, backbone.name, root)
    with file_lock(out.parent / f".{out.name}.lock", what=f"the embedding store {out}"):
        return _embed(scenarios, backbone, out, batch_frames, workers, progress)


def _embed(scenarios, backbone, out: Path, batch_frames: int, workers: int, progress: bool):
    """Embed into ``out``, resuming from its progress file.

    One function (75 lines) on purpose: the resume state (manifest, progress, the memory map)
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
    want = json.loads(json.dumps(want))  # tuples become lists, as they read back from disk
    key = {
        k: want[k] for k in ("dataset_hash", "cameras", "frames", "weights_hash", "preprocessing")
    }
    if (out / MANIFEST).exists():
        have = json.loads((out / MANIFEST).read_text())
        if all(have.get(k) == v for k, v in key.items()):
            return EmbeddingStore(out)
        changed = [k for k, v in key.items() if have.get(k) != v]
        print(f"[embed] {out}: inputs changed ({', '.join(changed)}); embedding again")
    done = 0
    progress_path = out / PROGRESS
    if progress_path.exists() and (out / ARRAY).exists():
        prog = json.loads(progress_path.read_text())
        if prog.get("key") == key:
            done = prog["done"]
    if done == 0:
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        shape = (len(scenarios.frames), len(scenarios.cameras), backbone.embed_dim)
        np.lib.format.open_memmap(out / ARRAY, mode="w+", dtype=np.float16, shape=shape).flush()
        write_json(progress_path, {"key": key, "done": 0})
    array = np.load(out / ARRAY, mmap_mode="r+")
    n_frames, n_cams = array.shape[:2]
    loader = DataLoader(
        _FrameImages(scenarios, backbone.preprocess, done),
        batch_size=batch_frames,
        num_workers=workers,
        persistent_workers=False,
    )
    bar = tqdm(
        total=n_frames,
        initial=done,
        desc=f"embed {backbone.name}",
        unit="frame",
        disable=not progress,
    )
    t0, images = time.time(), 0
    with torch.inference_mode(), worker_errors():
        for pixels in loader:
            b = len(pixels)
            emb = backbone(pixels.flatten(0, 1)).view(b, n_cams, -1).to(torch.float16)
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
    index = scenarios.frames.drop(columns=["split"])
    index.to_parquet(out / (INDEX + ".tmp"), index=False)
    os.replace(out / (INDEX + ".tmp"), out / INDEX)
    write_json(out / MANIFEST, {**want, "seconds": round(time.time() - t0, 2)})
    progress_path.unlink(missing_ok=True)
    return EmbeddingStore(out)
