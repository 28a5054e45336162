"""Segment labels: 0 normal, 1 collision, 2 pre-collision (paper Section 5.1).

| label | state  | action |
| ----- | ------ | ------ |
| 0     | safe   | safe   |
| 1     | unsafe | unsafe |
| 2     | safe   | unsafe |

Two sources give them: the authors' ``{split}_revised.txt`` lists, used as they are, and the
rule below applied to per-frame collision flags (the highway-env collector writes those).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lit_safety.errors import DataError, read_text

NORMAL, COLLISION, PRE_COLLISION = 0, 1, 2
LABEL_NAMES = {NORMAL: "normal", COLLISION: "collision", PRE_COLLISION: "pre-collision"}
REVISED_COLUMNS = ("type", "agent", "trajectory", "start", "end", "collision")


EGO = "ego_vehicle"
COUNTERFACTUAL = (
    "counterfactual"  # per-frame simulator labels: <frame> <action safe> <state safe> <why>
)


def town_of(scenario: str) -> str:
    """DeepAccident names scenarios ``Town04_type001_…``; the town is the prefix."""
    return scenario.split("_", 1)[0]


def read_json_mapping(path) -> dict:
    """A JSON file that holds one mapping (``dataset.json``, a store's manifest); anything else
    is a ``DataError`` naming the file.
    """
    try:
        value = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(value, dict):
        raise DataError(f"{path}: expected a JSON mapping, got a {type(value).__name__}")
    return value


def state_is_safe(label: np.ndarray) -> np.ndarray:
    return np.asarray(label) != COLLISION


def action_is_safe(label: np.ndarray) -> np.ndarray:
    return np.asarray(label) == NORMAL


def segment_counts(segments) -> pd.DataFrame:
    """Segments per label (columns), split and town (rows)."""
    table = segments.assign(n=1).pivot_table(
        index=["split", "town"], columns="label", values="n", aggfunc="sum", fill_value=0
    )
    return table.rename(columns=LABEL_NAMES)


def segments_from_flags(flags: np.ndarray, window: int = 5) -> list[tuple[int, int]]:
    """(first frame index, label) of each ``window``-frame segment of one scenario.

    The first collision frame c starts one collision segment [c, c+window); the ``window``
    frames before it form the pre-collision segment (safe states, unsafe controls); the frames
    before those are tiled backwards into normal segments. A scenario without a collision is
    tiled from its first frame. One collision segment per accident keeps labels 1 and 2 equally
    frequent, as in the authors' lists.
    """
    flags = np.asarray(flags).astype(bool)
    n = len(flags)
    hits = np.flatnonzero(flags)
    if len(hits) == 0:
        return [(s, NORMAL) for s in range(0, n - window + 1, window)]
    c = int(hits[0])
    out: list[tuple[int, int]] = []
    if c + window <= n:
        out.append((c, COLLISION))
    if c - window >= 0:
        out.append((c - window, PRE_COLLISION))
    out += [(s, NORMAL) for s in range(c - 2 * window, -1, -window)]
    return sorted(out)


@dataclass(frozen=True)
class RevisedRow:
    source: str  # "file:line", for error messages
    split: str
    scenario_type: str
    agent: str
    scenario: str
    start: int
    end: int
    label: int


def read_revised(path: Path) -> list[RevisedRow]:
    """Parse one authors' segment list, ``{split}_revised.txt``.

    Columns are ``type agent trajectory start end collision``; ``start`` and ``end`` are frame
    numbers, both included. A header line naming the columns is allowed.
    """
    split = path.name.removesuffix("_revised.txt")
    rows = []
    for i, line in enumerate(read_text(path).splitlines(), start=1):
        parts = line.split()
        if not parts or tuple(parts) == REVISED_COLUMNS:
            continue
        where = f"{path}:{i}"
        if len(parts) != 6:
            raise DataError(
                f"{where}: expected 6 columns {' '.join(REVISED_COLUMNS)}, got {len(parts)}: "
                f"{line!r}"
            )
        try:
            start, end, label = int(parts[3]), int(parts[4]), int(parts[5])
        except ValueError:
            raise DataError(
                f"{where}: start, end and collision must be integers: {line!r}"
            ) from None
        if label not in LABEL_NAMES:
            raise DataError(f"{where}: collision must be 0, 1 or 2, got {label}")
        if end < start:
            raise DataError(f"{where}: end {end} is before start {start}")
        rows.append(RevisedRow(where, split, parts[0], parts[1], parts[2], start, end, label))
    return rows
