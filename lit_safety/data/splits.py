"""Which split each segment is in, and the embedding stores a job reads, checked against the data.

Without Lightning and without reading an embedding: ``lit-safety data`` counts a dataset's
splits from these, and ``SafetyDataModule.setup`` builds its windows on them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from lit_safety.data.labels import DataError
from lit_safety.data.scenarios import ScenarioSet
from lit_safety.data.store import EmbeddingStore, store_path


def assign_splits(
    segments: pd.DataFrame, val: float, test: float, seed: int, ood_towns: tuple[str, ...]
) -> pd.Series:
    """Split by scenario: OOD towns go to ``ood_test``; the rest is stratified by accident."""
    per_scenario = segments.groupby("scenario").agg(
        town=("town", "first"), accident=("label", "max")
    )
    rng = np.random.default_rng(seed)
    split: dict[str, str] = {}
    for (is_ood, _), group in per_scenario.groupby(
        [per_scenario.town.isin(ood_towns), per_scenario.accident > 0]
    ):
        names = group.index.to_numpy().copy()
        if is_ood:
            split.update(dict.fromkeys(names, "ood_test"))
            continue
        rng.shuffle(names)
        n_val, n_test = int(round(val * len(names))), int(round(test * len(names)))
        for i, name in enumerate(names):
            split[name] = "val" if i < n_val else "test" if i < n_val + n_test else "train"
    return segments.scenario.map(split)


def split_segments(
    scenarios: ScenarioSet,
    *,
    split: str = "auto",
    score_only: bool = False,
    ood_towns=(),
    val_fraction: float = 0.2,
    test_fraction: float = 0.2,
    split_seed: int = 0,
) -> pd.DataFrame:
    """The dataset's segments with their ``split``: its own lists (``files``), a seeded draw
    (``seeded``) or the lists where every scenario has one (``auto``); every segment in ``test``
    for a score-only set; towns in ``ood_towns`` in ``ood_test``.
    """
    segments = scenarios.segments.copy()
    unknown = sorted(set(ood_towns) - set(segments.town))
    if unknown:  # a typo would silently drop the OOD split
        raise DataError(
            f"{scenarios.root}: ood_towns {unknown} are not towns of this dataset; "
            f"its towns: {sorted(set(segments.town))}"
        )
    use_files = split == "files" or (split == "auto" and segments.split.notna().all())
    if score_only:
        segments["split"], use_files = "test", True
    if use_files and segments.split.isna().any():
        raise DataError(f"{scenarios.root}: split='files' but some scenarios are in no split list")
    if not use_files:
        segments["split"] = assign_splits(
            segments, val_fraction, test_fraction, split_seed, tuple(ood_towns)
        )
    elif ood_towns:
        segments.loc[segments.town.isin(ood_towns), "split"] = "ood_test"
    return segments


def check_splits(segments: pd.DataFrame, data, *, score_only: bool, val_fraction: float) -> None:
    """A job that trains needs a train and a val split (a score-only set needs neither)."""
    if score_only:
        return
    if not (segments.split == "train").any():
        raise DataError(
            f"{data}: the train split has no segments (to score members on it, use score_only)"
        )
    if not (segments.split == "val").any():
        raise DataError(f"{data}: the val split has no segments (val_fraction={val_fraction})")


def open_stores(
    scenarios: ScenarioSet, backbones: list[str], store_root: str | None = None
) -> dict[str, EmbeddingStore]:
    """Each backbone's embedding store of this dataset, checked against its frames and against
    each other (one dataset hash); nothing is read into memory.
    """
    stores = {
        b: EmbeddingStore(store_path(scenarios, b, store_root), backbone=b) for b in backbones
    }
    if len({s.dataset_hash for s in stores.values()}) > 1:
        found = "; ".join(f"{s.path} has dataset hash {s.dataset_hash}" for s in stores.values())
        raise DataError(f"embedding stores come from different datasets: {found}")
    for s in stores.values():
        s.check_matches(scenarios)
    return stores
