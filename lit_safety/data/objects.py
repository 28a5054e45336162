"""A ground-truth reference "backbone": the label files' object lines instead of images.

The authors' earlier code had such a baseline; beside the vision members it shows how much of
the label the scene itself explains. Per frame: the ego speed and, for the k nearest objects,
(x, y, vx, vy) in the ego frame (scaled) and a presence flag, stored as an embedding store with
one pseudo-camera so that the DataModule and every method read it like any other.
"""

from __future__ import annotations

import json
import os

import numpy as np

from lit_safety.data.labels import DataError
from lit_safety.data.scenarios import EGO, ScenarioSet
from lit_safety.data.store import (
    ARRAY,
    FORMAT_VERSION,
    INDEX,
    MANIFEST,
    EmbeddingStore,
    store_path,
    write_json,
)
from lit_safety.errors import read_text

OBJECTS = "objects"
SPEED_SCALE = 20.0  # [m/s]: the object features hold speeds divided by it


def ego_speed(features: np.ndarray) -> np.ndarray:
    """[frames] the ego's speed in m/s, from object features [frames, 1 + 5k] (column 0)."""
    return features[:, 0] * SPEED_SCALE


def frame_objects(path, k: int) -> np.ndarray:
    """The features of one label file (its first line is the control)."""
    return lines_objects(read_text(path).splitlines()[1:], k, path)


def lines_objects(lines, k: int = 8, source="object lines") -> np.ndarray:
    """[1 + 5k] float32 features of DeepAccident object lines: a label file's, or those the
    closed loop writes of the live scene (``views.object_lines``), so both read the same numbers.
    ``source`` names them in an error (a label file's lines are numbered from its second line).
    """
    ego_speed, others = 0.0, []
    for i, line in enumerate(lines, start=2):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 13:
            raise DataError(
                f"{source}:{i}: expected 'cls x y z l w h yaw vx vy id n_lidar_pts visible', got "
                f"{line!r}"
            )
        try:
            x, y, vx, vy, oid = values = [float(parts[j]) for j in (1, 2, 8, 9, 10)]
        except ValueError:
            values = [float("nan")]
        if not np.isfinite(values).all():
            raise DataError(
                f"{source}:{i}: x, y, vx, vy and id must be finite numbers, got {line!r}"
            )
        if int(oid) == -100:
            ego_speed = float(np.hypot(vx, vy))
        else:
            others.append((np.hypot(x, y), x / 50, y / 50, vx / SPEED_SCALE, vy / SPEED_SCALE, 1.0))
    others.sort()
    feats = np.zeros((k, 5), np.float32)
    for j, o in enumerate(others[:k]):
        feats[j] = o[1:]
    return np.concatenate([[ego_speed / SPEED_SCALE], feats.ravel()]).astype(np.float32)


def label_path(scenarios: ScenarioSet, row):
    """The label file of frame ``row`` (an ``itertuples`` row of ``scenarios.frames``)."""
    return (
        scenarios.root
        / row.scenario_type
        / EGO
        / "label"
        / row.scenario
        / f"{row.scenario}_{row.frame:03d}.txt"
    )


def frames_objects(scenarios: ScenarioSet, rows=None, k: int = 8) -> np.ndarray:
    """[frames, 1 + 5k] float32 object features of ``rows`` (positions in
    ``frames``; all if None).
    """
    f = scenarios.frames if rows is None else scenarios.frames.iloc[list(rows)]
    return np.stack([frame_objects(label_path(scenarios, r), k) for r in f.itertuples()])


def build_object_store(scenarios: ScenarioSet, root=None, k: int = 8) -> EmbeddingStore:
    out = store_path(scenarios, OBJECTS, root)
    want = {"dataset_hash": scenarios.content_hash(), "k": k}
    if (out / MANIFEST).exists():
        have = json.loads((out / MANIFEST).read_text())
        if (
            have.get("dataset_hash") == want["dataset_hash"]
            and have.get("preprocessing", {}).get("k") == k
        ):
            return EmbeddingStore(out)
    out.mkdir(parents=True, exist_ok=True)
    f = scenarios.frames
    feats = frames_objects(scenarios, k=k)[:, None].astype(np.float16)
    np.save(out / (ARRAY + ".tmp.npy"), feats)
    os.replace(out / (ARRAY + ".tmp.npy"), out / ARRAY)
    f.drop(columns=["split"]).to_parquet(out / (INDEX + ".tmp"), index=False)
    os.replace(out / (INDEX + ".tmp"), out / INDEX)
    write_json(
        out / MANIFEST,
        {
            "format": FORMAT_VERSION,
            "dataset": scenarios.name,
            "dataset_root": str(scenarios.root),
            "dataset_hash": want["dataset_hash"],
            "cameras": [OBJECTS],
            "frames": len(f),
            "backbone": OBJECTS,
            "embed_dim": int(feats.shape[-1]),
            "weights_hash": "label-object-lines",
            "source": OBJECTS,
            "preprocessing": {"k": k, "features": "ego speed; k nearest (x, y, vx, vy, present)"},
        },
    )
    return EmbeddingStore(out)
