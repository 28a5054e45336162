"""Segments and their labels from each source: the authors' lists, the collision-flag rule, and
the simulator's counterfactual labels (which stay per frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from lit_safety.data.labels import (
    COUNTERFACTUAL,
    EGO,
    DataError,
    read_revised,
    segments_from_flags,
    town_of,
)
from lit_safety.errors import read_text


def segments_from_revised(files: list[Path], frames: pd.DataFrame, window: int) -> pd.DataFrame:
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
    for i, line in enumerate(read_text(path).splitlines(), start=1):
        parts = line.split()
        if len(parts) != 2 or not parts[0].isdigit() or parts[1] not in ("0", "1"):
            raise DataError(f"{path}:{i}: expected '<frame> <0|1>', got {line!r}")
        flags[int(parts[0])] = int(parts[1])
    missing = [f for f in frames if f not in flags]
    if missing:
        raise DataError(f"{path}: no collision flag for frames {missing[:5]}")
    return np.array([flags[f] for f in frames])


def segments_from_rule(root: Path, frames: pd.DataFrame, window: int) -> pd.DataFrame:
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


def read_counterfactual_lines(path: Path) -> dict[int, tuple[bool, bool, str]]:
    """A collector's counterfactual label file: frame -> (state safe, action safe, failure),
    the failure "" where the action is safe (the file's "-").
    """
    if not path.exists():
        raise DataError(f"{path}: no counterfactual labels; collect with labels=counterfactual")
    out = {}
    for i, line in enumerate(read_text(path).splitlines(), start=1):
        parts = line.split()
        if len(parts) != 4 or not parts[0].isdigit() or {parts[1], parts[2]} - {"0", "1"}:
            raise DataError(
                f"{path}:{i}: expected '<frame> <action safe 0|1> <state safe 0|1> <failure>', "
                f"got {line!r}"
            )
        frame = int(parts[0])
        labels = (parts[2] == "1", parts[1] == "1", "" if parts[3] == "-" else parts[3])
        if frame in out and out[frame][:2] != labels[:2]:
            raise DataError(f"{path}:{i}: frame {frame} is labelled again, differently")
        out[frame] = labels
    return out


def _read_counterfactual(path: Path, frames: list[int]) -> np.ndarray:
    """[frames, 2] (state safe, action safe) from a collector's counterfactual label file."""
    out = read_counterfactual_lines(path)
    missing = [f for f in frames if f not in out]
    if missing:
        raise DataError(f"{path}: no counterfactual label for frames {missing[:5]}")
    return np.array([out[f][:2] for f in frames], dtype=bool)


def segments_from_counterfactual(root: Path, frames: pd.DataFrame, window: int) -> pd.DataFrame:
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


def strided_segments(
    segments: pd.DataFrame, scenario_of_frame: np.ndarray, frame_labels, window: int, stride: int
) -> pd.DataFrame:
    """The scenarios of ``segments`` tiled again into windows that start every ``stride`` frames
    (1: every frame), for training on per-frame labels: a window is a view of its frames, and
    the tiling of the label files is one choice of windows among ``window``.

    Each new segment keeps its scenario's town and split; its summary label is computed as in
    ``segments_from_counterfactual``. The index continues after the largest existing one, so
    segment ids stay unique.
    """
    state_safe, action_safe = frame_labels[0], frame_labels[1]
    out = []
    for scenario, g in segments.groupby("scenario", sort=False):
        rows = np.flatnonzero(scenario_of_frame == scenario)
        lo, hi = rows.min(), rows.max() + 1
        if hi - lo != len(rows):
            raise DataError(f"scenario {scenario}: its frames are not contiguous")
        town, split = g.town.iloc[0], g.split.iloc[0]
        for first in range(lo, hi - window + 1, stride):
            s, a = state_safe[first : first + window], action_safe[first : first + window - 1]
            label = 1 if not s.all() else 2 if not a.all() else 0
            out.append((scenario, town, split, first, label))
    dense = pd.DataFrame(out, columns=["scenario", "town", "split", "first", "label"])
    dense.index = np.arange(len(dense)) + (int(segments.index.max()) + 1 if len(segments) else 0)
    return dense
