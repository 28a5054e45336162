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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from lit_safety.data.labels import DataError, read_revised, segments_from_flags

EGO = "ego_vehicle"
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
COUNTERFACTUAL = (
    "counterfactual"  # per-frame simulator labels: <frame> <action safe> <state safe> <why>
)
LABEL_SOURCES = ("auto", "revised", "counterfactual", "rule")


def town_of(scenario: str) -> str:
    """DeepAccident names scenarios ``Town04_type001_…``; the town is the prefix."""
    return scenario.split("_", 1)[0]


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
        f = self.frames.iloc[row]
        name = f"{f.scenario}_{f.frame:03d}.{self.image_ext}"
        return self.root / f.scenario_type / EGO / camera / f.scenario / name

    def load_image(self, row: int, camera: str) -> Image.Image:
        path = self.image_path(row, camera)
        try:
            img = Image.open(path)
            img.load()
        except FileNotFoundError:
            raise DataError(f"{path}: frame image is missing") from None
        except OSError as e:
            raise DataError(f"{path}: corrupt or truncated image ({e})") from None
        return img.convert("RGB")

    def content_hash(self) -> str:
        """Fingerprint of what embeddings depend on: frame list, controls, cameras, image sizes."""
        h = hashlib.sha256()
        h.update(json.dumps(list(self.cameras)).encode())
        cols = ["scenario_type", "scenario", "frame", "image_bytes"]
        h.update(pd.util.hash_pandas_object(self.frames[cols], index=False).to_numpy().tobytes())
        return h.hexdigest()[:16]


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
    if labels not in LABEL_SOURCES:
        raise DataError(f"labels must be one of {', '.join(LABEL_SOURCES)}, got {labels!r}")
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: dataset folder does not exist")
    info_path = root / DATASET_INFO
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    cameras = tuple(cameras or info.get("cameras") or DEEPACCIDENT_CAMERAS)
    image_ext = info.get("image_ext", "jpg")
    types = sorted(p.name for p in root.iterdir() if (p / EGO / "label").is_dir())
    if not types:
        raise DataError(
            f"{root}: no <scenario_type>/{EGO}/label folders: not a DeepAccident layout"
        )

    split_of = _read_split_files(root)
    frames = pd.concat([_read_type(root, t, cameras, image_ext) for t in types], ignore_index=True)
    frames["split"] = frames.scenario.map(split_of).astype(object)

    revised = sorted(root.glob("*_revised.txt"))
    if labels == "auto":
        has_cf = any((root / t / EGO / COUNTERFACTUAL).is_dir() for t in types)
        labels = "revised" if revised else "counterfactual" if has_cf else "rule"
    if labels == "revised":
        if not revised:
            raise DataError(f"{root}: labels='revised' but no *_revised.txt segment lists there")
        segments = _segments_from_revised(revised, frames, window)
    elif labels == "counterfactual":
        segments = _segments_from_counterfactual(root, frames, window)
    else:
        segments = _segments_from_rule(root, frames, window)
    info = {**info, "labels": labels}
    return ScenarioSet(root, cameras, frames, segments, window, info, image_ext)


def _read_split_files(root: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for split in SPLITS:
        path = root / f"{split}.txt"
        if not path.exists():
            continue
        for i, line in enumerate(path.read_text().splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise DataError(
                    f"{path}:{i}: expected '<scenario_type> <scenario_name>', got {line!r}"
                )
            out[parts[1]] = split
    return out


def _read_type(root: Path, scenario_type: str, cameras: tuple[str, ...], ext: str) -> pd.DataFrame:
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
                size = sizes[cam].get(frame)
                if size is None:
                    want = ego / cam / scenario / f"{path.stem}.{ext}"
                    raise DataError(f"{want}: frame image is missing (label file {path} exists)")
                total += size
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


def _image_sizes(folder: Path, ext: str) -> dict[int, int]:
    if not folder.is_dir():
        raise DataError(f"{folder}: camera folder for this scenario is missing")
    scenario = folder.name
    out = {}
    for entry in os.scandir(folder):
        if entry.name.endswith("." + ext):
            out[frame_number(entry.name.rsplit(".", 1)[0], scenario)] = entry.stat().st_size
    return out


def _read_control(path: Path) -> tuple[float, ...]:
    with open(path) as fh:
        first = fh.readline()
    try:
        values = tuple(float(v) for v in first.split())
    except ValueError:
        values = ()
    if len(values) != 2 or not np.all(np.isfinite(values)):
        raise DataError(
            f"{path}: line 1 must be the ego control 'vx vy' (two numbers), got {first!r}"
        )
    return values


def _segments_from_revised(files: list[Path], frames: pd.DataFrame, window: int) -> pd.DataFrame:
    row_of = {(s, f): i for i, (s, f) in enumerate(zip(frames.scenario, frames.frame, strict=True))}
    out = []
    for path in files:
        for r in read_revised(path):
            if r.end - r.start + 1 != window:
                raise DataError(
                    f"{r.source}: segment spans {r.end - r.start + 1} frames, expected {window}"
                )
            rows = [row_of.get((r.scenario, f)) for f in range(r.start, r.end + 1)]
            if None in rows:
                missing = r.start + rows.index(None)
                raise DataError(
                    f"{r.source}: frame {missing} of {r.scenario} does not exist in the dataset"
                )
            if rows != list(range(rows[0], rows[0] + window)):
                raise DataError(
                    f"{r.source}: frames {r.start}..{r.end} of {r.scenario} are not consecutive"
                )
            out.append((r.scenario, town_of(r.scenario), r.split, rows[0], r.label))
    return pd.DataFrame(out, columns=["scenario", "town", "split", "first", "label"])


def read_collision_flags(path: Path, frames: list[int]) -> np.ndarray:
    if not path.exists():
        raise DataError(
            f"{path}: no per-frame collision flags; give the authors' *_revised.txt lists instead"
        )
    flags = {}
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if len(parts) != 2 or not parts[0].isdigit() or parts[1] not in ("0", "1"):
            raise DataError(f"{path}:{i}: expected '<frame> <0|1>', got {line!r}")
        flags[int(parts[0])] = int(parts[1])
    missing = [f for f in frames if f not in flags]
    if missing:
        raise DataError(f"{path}: no collision flag for frames {missing[:5]}")
    return np.array([flags[f] for f in frames])


def _segments_from_rule(root: Path, frames: pd.DataFrame, window: int) -> pd.DataFrame:
    out = []
    for (stype, scenario), g in frames.groupby(["scenario_type", "scenario"], sort=False):
        path = root / stype / EGO / "collision" / f"{scenario}.txt"
        fr = g.frame.to_list()
        if fr != list(range(fr[0], fr[0] + len(fr))):
            raise DataError(
                f"{root / stype / EGO / 'label' / scenario}: frame numbers are not consecutive"
            )
        flags = read_collision_flags(path, fr)
        split = g.split.iloc[0]
        for start, label in segments_from_flags(flags, window):
            out.append((scenario, town_of(scenario), split, int(g.index[start]), label))
    return pd.DataFrame(out, columns=["scenario", "town", "split", "first", "label"])


def _read_counterfactual(path: Path, frames: list[int]) -> np.ndarray:
    """[frames, 2] (state safe, action safe) from a collector's counterfactual label file."""
    if not path.exists():
        raise DataError(f"{path}: no counterfactual labels; collect with labels=counterfactual")
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if len(parts) != 4 or not parts[0].isdigit() or {parts[1], parts[2]} - {"0", "1"}:
            raise DataError(
                f"{path}:{i}: expected '<frame> <action safe 0|1> <state safe 0|1> <failure>', got {line!r}"
            )
        out[int(parts[0])] = (parts[2] == "1", parts[1] == "1")
    missing = [f for f in frames if f not in out]
    if missing:
        raise DataError(f"{path}: no counterfactual label for frames {missing[:5]}")
    return np.array([out[f] for f in frames], dtype=bool)


def _segments_from_counterfactual(root: Path, frames: pd.DataFrame, window: int) -> pd.DataFrame:
    """Tile each scenario into ``window``-frame segments; labels stay per frame.

    A segment's summary label (for stratified splits and counts) is 1 if a state in it is
    unsafe, else 2 if an action of its first T-1 frames is unsafe, else 0.
    """
    labels = np.zeros((len(frames), 2), dtype=bool)
    out = []
    for (stype, scenario), g in frames.groupby(["scenario_type", "scenario"], sort=False):
        path = root / stype / EGO / COUNTERFACTUAL / f"{scenario}.txt"
        lab = _read_counterfactual(path, g.frame.to_list())
        labels[g.index.to_numpy()] = lab
        split = g.split.iloc[0]
        for start in range(0, len(g) - window + 1, window):
            seg = lab[start : start + window]
            label = 1 if not seg[:, 0].all() else 2 if not seg[:-1, 1].all() else 0
            out.append((scenario, town_of(scenario), split, int(g.index[start]), label))
    frames["state_safe"], frames["action_safe"] = labels[:, 0], labels[:, 1]
    return pd.DataFrame(out, columns=["scenario", "town", "split", "first", "label"])
