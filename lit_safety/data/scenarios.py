"""Read scenarios laid out as DeepAccident lays them out.

``<root>/<scenario_type>/ego_vehicle/<sensor>/<scenario>/<scenario>_<frame:03d>.<ext>`` with
``<root>/<scenario_type>/meta/<scenario>.txt`` and optional ``<root>/{train,val,test}.txt``.
The first line of each frame's label file is the ego control ``u_t``. The highway-env collector
writes the same layout, plus per-frame collision flags in
``<scenario_type>/ego_vehicle/collision/<scenario>.txt``, so one reader serves both sources.
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from lit_safety.data.digests import image_digests
from lit_safety.data.labels import COUNTERFACTUAL, EGO, DataError, read_json_mapping, town_of
from lit_safety.data.segments import (
    read_collision_flags,
    segments_from_counterfactual,
    segments_from_revised,
    segments_from_rule,
)
from lit_safety.errors import read_text

__all__ = [
    "COUNTERFACTUAL",
    "EGO",
    "ScenarioSet",
    "read_collision_flags",
    "read_scenarios",
    "town_of",
]

DEEPACCIDENT_CAMERAS = (
    "Camera_Back",
    "Camera_BackLeft",
    "Camera_BackRight",
    "Camera_Front",
    "Camera_FrontLeft",
    "Camera_FrontRight",
)
SPLITS = ("train", "val", "test")
DATASET_INFO = "dataset.json"  # written by the collector; DeepAccident has none
LABEL_SOURCES = ("auto", "revised", "counterfactual", "rule")


def frame_number(path_stem: str, scenario: str) -> int:
    tail = path_stem[len(scenario) + 1 :]
    if not path_stem.startswith(scenario + "_") or not tail.isdigit():
        raise DataError(f"{path_stem}: expected a file name {scenario}_<frame number>")
    return int(tail)


@dataclass
class ScenarioSet:
    """Frames and labelled segments of one dataset; images are read lazily."""

    root: Path
    cameras: tuple[str, ...]
    frames: (
        pd.DataFrame
    )  # scenario_type, scenario, town, frame, u0..u{m-1}, split[, state_safe, action_safe]
    segments: pd.DataFrame  # scenario, town, split, first (row in frames), label
    window: int
    info: dict = field(default_factory=dict)
    image_ext: str = "jpg"
    images: list = field(default_factory=list)  # (path under root, size, mtime_ns) per image

    @property
    def name(self) -> str:
        return self.info.get("name", self.root.name)

    @property
    def control_dim(self) -> int:
        return sum(c.startswith("u") and c[1:].isdigit() for c in self.frames.columns)

    @property
    def frame_labels(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-frame (state safe, action safe) where the labels are per frame (counterfactual)."""
        if "state_safe" not in self.frames:
            return None
        return self.frames.state_safe.to_numpy(bool), self.frames.action_safe.to_numpy(bool)

    @property
    def accident_scenarios(self) -> int:
        return int(self.segments.groupby("scenario").label.max().gt(0).sum())

    def controls(self) -> np.ndarray:
        return np.array(self.frames[[f"u{i}" for i in range(self.control_dim)]], dtype=np.float32)

    def image_path(self, row: int, camera: str) -> Path:
        scenario, frame, stype = (c[row] for c in self._path_columns())
        return (
            self.root / stype / EGO / camera / scenario / f"{scenario}_{frame:03d}.{self.image_ext}"
        )

    def _path_columns(self) -> tuple:
        """The frame table's scenario, frame and type as plain arrays, made once per table: a
        pandas ``iloc`` row costs about 100 µs, as much as decoding the image (embed reads one
        per image).
        """
        cached = getattr(self, "_columns", None)
        if cached is None or cached[0] is not self.frames:
            f = self.frames
            cached = (f, (f.scenario.to_numpy(), f.frame.to_numpy(), f.scenario_type.to_numpy()))
            self._columns = cached
        return cached[1]

    def load_image(self, row: int, camera: str, draft=None) -> Image.Image:
        """The frame's image as RGB; ``draft(size) -> (w, h) | None`` lets a JPEG decode at a
        reduced scale (``Preprocess.draft_request``).
        """
        path = self.image_path(row, camera)
        try:
            img = Image.open(path)
            if draft is not None and img.format == "JPEG" and (request := draft(img.size)):
                img.draft("RGB", request)
            img.load()
        except FileNotFoundError:
            raise DataError(f"{path}: frame image is missing") from None
        except OSError as e:
            raise DataError(f"{path}: corrupt or truncated image ({e})") from None
        return img.convert("RGB")

    def content_hash(self) -> str:
        """Fingerprint of what embeddings depend on: frame list, cameras and every image's bytes
        (digests cached by size and mtime, ``data/digests.py``).
        """
        if getattr(self, "_content_hash", None) is None:
            h = hashlib.sha256()
            h.update(json.dumps(list(self.cameras)).encode())
            cols = ["scenario_type", "scenario", "frame", "image_bytes"]
            h.update(
                pd.util.hash_pandas_object(self.frames[cols], index=False).to_numpy().tobytes()
            )
            h.update("".join(image_digests(self.root, self.images)).encode())
            self._content_hash = h.hexdigest()[:16]
        return self._content_hash


# datasets read inside ``shared_reads``, by (root, cameras, labels, window); None outside it
_SHARED: dict | None = None


@contextmanager
def shared_reads():
    """Within it, a dataset read again with the same arguments is the ``ScenarioSet`` already
    read, not its 19k label files and 94k images indexed again (2.2 s on the demo's data): for a
    job that reads one dataset through several datamodules and writes none of it (the ensembles
    build reads it once per backbone). The set is shared, so its own caches (its content hash,
    its object lines) are computed once too.
    """
    global _SHARED
    outer = _SHARED
    if outer is None:
        _SHARED = {}
    try:
        yield
    finally:
        if outer is None:
            _SHARED = None


def read_scenarios(
    root: str | os.PathLike,
    cameras: tuple[str, ...] | list[str] | None = None,
    labels: str = "auto",
    window: int = 5,
) -> ScenarioSet:
    """Index a DeepAccident-layout dataset and label its segments.

    ``labels`` is ``revised`` (the authors' ``{split}_revised.txt`` lists), ``counterfactual``
    (the simulator's per-frame labels, the embedded default), ``rule`` (per-frame collision flags
    and ``labels.segments_from_flags``) or ``auto`` (the lists when present, else the
    counterfactual labels when present, else the rule).
    """
    if _SHARED is None:
        return _read_scenarios(Path(root), cameras, labels, window)
    key = (str(Path(root).resolve()), None if cameras is None else tuple(cameras), labels, window)
    if key not in _SHARED:
        _SHARED[key] = _read_scenarios(Path(root), cameras, labels, window)
    return _SHARED[key]


def _read_scenarios(root: Path, cameras, labels: str, window: int) -> ScenarioSet:
    if labels not in LABEL_SOURCES:
        raise DataError(f"labels must be one of {', '.join(LABEL_SOURCES)}, got {labels!r}")
    if not root.is_dir():
        raise DataError(f"{root}: dataset folder does not exist")
    info_path = root / DATASET_INFO
    info = read_json_mapping(info_path) if info_path.exists() else {}
    cameras = tuple(cameras or info.get("cameras") or DEEPACCIDENT_CAMERAS)
    image_ext = info.get("image_ext", "jpg")
    types = sorted(p.name for p in root.iterdir() if (p / EGO / "label").is_dir())
    if not types:
        raise DataError(
            f"{root}: no <scenario_type>/{EGO}/label folders: not a DeepAccident layout"
        )

    split_of = _read_split_files(root)
    images: list = []
    frames = pd.concat(
        [_read_type(root, t, cameras, image_ext, images) for t in types], ignore_index=True
    )
    check_split_lists(root, split_of, frames.scenario.unique())
    frames["split"] = frames.scenario.map(split_of).astype(object)

    revised = sorted(root.glob("*_revised.txt"))
    if labels == "auto":
        has_cf = any((root / t / EGO / COUNTERFACTUAL).is_dir() for t in types)
        labels = "revised" if revised else "counterfactual" if has_cf else "rule"
    if labels == "revised":
        if not revised:
            raise DataError(f"{root}: labels='revised' but no *_revised.txt segment lists there")
        segments = segments_from_revised(revised, frames, window)
    elif labels == "counterfactual":
        segments = segments_from_counterfactual(root, frames, window)
    else:
        segments = segments_from_rule(root, frames, window)
    info = {**info, "labels": labels}
    return ScenarioSet(root, cameras, frames, segments, window, info, image_ext, images)


def _read_split_files(root: Path) -> dict[str, str]:
    """{scenario: split} of the split lists; a scenario listed twice is refused, naming both
    places (in two splits it would be a train/test leak).
    """
    out: dict[str, str] = {}
    where: dict[str, str] = {}
    for split in SPLITS:
        path = root / f"{split}.txt"
        if not path.exists():
            continue
        for i, line in enumerate(read_text(path).splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise DataError(
                    f"{path}:{i}: expected '<scenario_type> <scenario_name>', got {line!r}"
                )
            if parts[1] in where:
                raise DataError(
                    f"{path}:{i}: scenario {parts[1]} is already listed at {where[parts[1]]}: "
                    "a scenario belongs to one split"
                )
            out[parts[1]], where[parts[1]] = split, f"{path.name}:{i}"
    return out


def check_split_lists(root: Path, split_of: dict[str, str], scenarios) -> None:
    """Every listed scenario exists, and where lists exist every scenario is in one: a missing
    one would otherwise send the split to a seeded redraw of all of them.
    """
    if not split_of:
        return
    known = set(scenarios)
    ghosts = sorted(set(split_of) - known)
    if ghosts:
        raise DataError(
            f"{root}: the split lists name {len(ghosts)} scenario(s) the dataset does not have: "
            f"{', '.join(ghosts[:5])}{' …' if len(ghosts) > 5 else ''}"
        )
    unlisted = sorted(known - set(split_of))
    if unlisted:
        raise DataError(
            f"{root}: {len(unlisted)} scenario(s) are in no split list (train.txt, val.txt, "
            f"test.txt): {', '.join(unlisted[:5])}{' …' if len(unlisted) > 5 else ''}; list "
            "them, or remove the lists to split by seed"
        )


def _read_type(
    root: Path, scenario_type: str, cameras: tuple[str, ...], ext: str, images: list
) -> pd.DataFrame:
    """The frames of one scenario type; appends (path, size, mtime_ns) of
    each image to ``images``.
    """
    ego = root / scenario_type / EGO
    for cam in cameras:
        if not (ego / cam).is_dir():
            raise DataError(f"{ego / cam}: camera folder is missing (cameras asked for: {cameras})")
    rows = []
    for scenario in sorted(os.listdir(ego / "label")):
        meta = root / scenario_type / "meta" / f"{scenario}.txt"
        if not meta.exists():
            raise DataError(f"{meta}: meta file is missing for scenario {scenario}")
        label_dir = ego / "label" / scenario
        files = sorted(p for p in label_dir.iterdir() if p.suffix == ".txt")
        if not files:
            raise DataError(f"{label_dir}: no label files")
        sizes = {cam: _image_sizes(ego / cam / scenario, ext) for cam in cameras}
        for path in files:
            frame = frame_number(path.stem, scenario)
            u = _read_control(path)
            total = 0
            for cam in cameras:
                stat = sizes[cam].get(frame)
                if stat is None:
                    want = ego / cam / scenario / f"{path.stem}.{ext}"
                    raise DataError(f"{want}: frame image is missing (label file {path} exists)")
                total += stat[0]
                images.append(
                    (f"{scenario_type}/{EGO}/{cam}/{scenario}/{stat[2]}", stat[0], stat[1])
                )
            rows.append((scenario_type, scenario, town_of(scenario), frame, *u, total))
    m = len(rows[0]) - 5 if rows else 2
    cols = [
        "scenario_type",
        "scenario",
        "town",
        "frame",
        *[f"u{i}" for i in range(m)],
        "image_bytes",
    ]
    return pd.DataFrame(rows, columns=cols)


def _image_sizes(folder: Path, ext: str) -> dict[int, tuple[int, int, str]]:
    """Frame -> (size, mtime_ns, file name) of one camera's images of one scenario."""
    if not folder.is_dir():
        raise DataError(f"{folder}: camera folder for this scenario is missing")
    scenario = folder.name
    out = {}
    for entry in os.scandir(folder):
        if entry.name.endswith("." + ext):
            st = entry.stat()
            out[frame_number(entry.name.rsplit(".", 1)[0], scenario)] = (
                st.st_size,
                st.st_mtime_ns,
                entry.name,
            )
    return out


def _read_control(path: Path) -> tuple[float, ...]:
    first = read_text(path).partition("\n")[0]
    try:
        values = tuple(float(v) for v in first.split())
    except ValueError:
        values = ()
    if len(values) != 2 or not np.all(np.isfinite(values)):
        raise DataError(
            f"{path}: line 1 must be the ego control 'vx vy' (two numbers), got {first!r}"
        )
    return values
