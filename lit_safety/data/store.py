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
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from lit_safety.data.labels import DataError, read_json_mapping
from lit_safety.data.scenarios import ScenarioSet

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


def read_progress(path: Path) -> dict:
    """An embedding pass's progress record (``{"key": {...}, "done": frames}``), or {} where
    there is none; anything else is a ``DataError`` naming the file (never a silent restart).
    """
    if not path.exists():
        return {}
    prog = read_json_mapping(path)
    ok = isinstance(prog.get("key"), dict) and isinstance(prog.get("done"), int)
    if not ok or prog["done"] < 0:
        raise DataError(
            f"{path}: expected {{key: mapping, done: frames >= 0}}, got {prog!r}; delete it to "
            "embed this store from the start"
        )
    return prog


def store_path(
    scenarios: ScenarioSet, backbone: str, root: str | os.PathLike | None = None
) -> Path:
    return Path(root or scenarios.root / "embeddings") / backbone


MANIFEST_KEYS = (
    "format",
    "backbone",
    "dataset_hash",
    "frames",
    "cameras",
    "embed_dim",
    "weights_hash",
)


class EmbeddingStore:
    """A finished store; opening an unfinished or inconsistent one raises ``DataError``.

    ``backbone``: the backbone the caller reads it as (its folder's name); a store whose
    manifest names another (a store copied into the wrong folder) is refused.
    """

    def __init__(self, path: str | os.PathLike, backbone: str | None = None):
        self.path = Path(path)
        manifest = self.path / MANIFEST
        if not manifest.exists():
            hint = (
                " (unfinished: run `lit-safety embed` again to resume)"
                if self.path.exists()
                else ""
            )
            raise DataError(f"{manifest}: no embedding store manifest{hint}")
        self.manifest = read_json_mapping(manifest)
        if self.manifest.get("format") != FORMAT_VERSION:
            raise DataError(
                f"{manifest}: format {self.manifest.get('format')}, expected {FORMAT_VERSION}"
            )
        missing = [k for k in MANIFEST_KEYS if k not in self.manifest]
        if missing:
            raise DataError(f"{manifest}: missing key(s) {missing}")
        if backbone is not None and self.manifest["backbone"] != backbone:
            raise DataError(
                f"{manifest}: backbone {self.manifest['backbone']!r}, but it is read as the "
                f"{backbone!r} store; embed {backbone} into it again"
            )
        try:
            self.array = np.load(self.path / ARRAY, mmap_mode="r")
        except FileNotFoundError:
            raise DataError(f"{self.path / ARRAY}: missing; run `lit-safety embed` again") from None
        except ValueError as e:  # truncated, or an object array that cannot be memory-mapped
            raise DataError(f"{self.path / ARRAY}: not a readable float16 array ({e})") from None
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
                f"{scenarios.root} now hashes to {scenarios.content_hash()}; re-run `lit-safety "
                "embed`"
            )
        if self.manifest.get("source") != "objects" and list(self.manifest["cameras"]) != list(
            scenarios.cameras
        ):
            raise DataError(
                f"{self.path / MANIFEST}: cameras {self.manifest['cameras']}, dataset uses "
                f"{list(scenarios.cameras)}"
            )
        self.check_index(scenarios)

    def check_index(self, scenarios: ScenarioSet) -> None:
        """Row i of the array is frame i of the dataset: the store's frame index says so."""
        path, cols = self.path / INDEX, ["scenario", "frame"]
        try:
            index = pd.read_parquet(path, columns=cols)
        except FileNotFoundError:
            raise DataError(f"{path}: missing; run `lit-safety embed` again") from None
        except Exception as e:  # noqa: BLE001 (pyarrow's errors for a damaged file vary)
            raise DataError(f"{path}: not a readable frame index ({type(e).__name__})") from None
        mine = scenarios.frames[cols]
        same = len(index) == len(mine) and all(
            (index[c].astype(str).to_numpy() == mine[c].astype(str).to_numpy()).all() for c in cols
        )
        if not same:
            raise DataError(
                f"{path}: its {len(index)} rows are not the dataset's {len(mine)} frames in "
                "order; run `lit-safety embed` again"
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


def stale_stores(scenarios: ScenarioSet, root: str | os.PathLike | None = None) -> list[str]:
    """The finished stores under ``root`` (default: DATA/embeddings) made from another dataset
    hash than ``scenarios`` has now: each needs ``lit-safety embed`` again.
    """
    folder = Path(root) if root else scenarios.root / "embeddings"
    return [
        path.name
        for path in sorted(folder.glob("*"))
        if (path / MANIFEST).exists()
        and EmbeddingStore(path, backbone=path.name).dataset_hash != scenarios.content_hash()
    ]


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
