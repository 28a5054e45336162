"""``SafetyDataModule``: windows of cached embeddings, controls and labels, in memory.

Each batch is a dict: ``embeddings`` {backbone: [B, T, M, D]}, ``controls`` [B, T, m], ``label``
[B] (0 normal, 1 collision, 2 pre-collision), ``state_safe`` and ``action_safe`` [B, T],
``segment`` [B] (row in ``segments``), and ``town`` / ``scenario`` lists. Splits are by scenario
(seeded, stratified by accident, no scenario in two splits); towns in ``ood_towns`` are held out
as ``ood_test``. Batches are gathered with one index per tensor, so an epoch costs about as much
as copying its embeddings once.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import lightning as L
import numpy as np
import pandas as pd
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler

from lit_safety.data.labels import DataError, segment_counts
from lit_safety.data.matching import cached_matched_frames
from lit_safety.data.scenarios import ScenarioSet, read_scenarios
from lit_safety.data.segments import strided_segments
from lit_safety.data.splits import check_splits, open_stores, split_segments
from lit_safety.data.store import layer_norm_stats
from lit_safety.data.windows import SegmentWindows

EVAL_SPLITS = ("val", "test", "ood_test")


SCORING_BATCH = 256  # segments per batch where nothing is learned (val, test)


def whole_batch(batch: dict) -> dict:
    """A ``SegmentWindows`` batch is made whole, tensors and all: the default conversion walked
    every name of it, a third of the loader's time per batch.
    """
    return batch


class SafetyDataModule(L.LightningDataModule):
    def __init__(
        self,
        data: str,
        backbones: list[str] | str = ("random-vit",),
        store_root: str | None = None,
        batch_size: int = 48,
        val_fraction: float = 0.2,
        test_fraction: float = 0.2,
        split_seed: int = 0,
        ood_towns: list[str] | tuple[str, ...] = (),
        split: str = "auto",
        labels: str = "auto",
        window: int = 5,
        cameras: list[str] | None = None,
        score_only: bool = False,
        match_controls: bool = True,
        train_stride: int | None = None,
    ):
        """``split``: ``files`` (the dataset's own train/val/test lists), ``seeded``, or ``auto``.

        ``score_only``: every segment is in ``test``; no train or val split is needed, for scoring
        registered members on a separately collected set (their fitting stays on their own val).

        ``match_controls``: with per-frame (counterfactual) labels, score and train the action
        labels only on control-matched frames (``data/matching.py``), where the controls alone
        do not predict the label.

        ``train_stride``: with per-frame labels, the training split's windows start every
        ``train_stride`` frames of each training scenario (1: every frame) instead of tiling it;
        val and test keep the dataset's segments, so scores and splits are unchanged.
        """
        super().__init__()
        self.save_hyperparameters()
        self.backbones = [backbones] if isinstance(backbones, str) else list(backbones)
        self.scenarios: ScenarioSet | None = None
        self.dt = 0.1  # DeepAccident's 10 Hz, unless the dataset says otherwise
        self.splits: dict[str, SegmentWindows] = {}

    def setup(self, stage: str | None = None) -> None:
        if self.splits:
            return
        hp = self.hparams
        scenarios = read_scenarios(hp.data, hp.cameras, hp.labels, hp.window)
        stores = open_stores(scenarios, self.backbones, hp.store_root)
        segments = split_segments(
            scenarios,
            split=hp.split,
            score_only=hp.score_only,
            ood_towns=hp.ood_towns,
            val_fraction=hp.val_fraction,
            test_fraction=hp.test_fraction,
            split_seed=hp.split_seed,
        )
        self.scenarios = scenarios
        self.dt = float(scenarios.info.get("dt", 0.1))
        frame_labels = scenarios.frame_labels
        if frame_labels is not None and hp.match_controls:
            frame_labels = (*frame_labels, self._matched(scenarios, segments, frame_labels[1]))
        self.build(
            {b: s.load() for b, s in stores.items()},
            torch.from_numpy(scenarios.controls()),
            segments,
            frame_labels,
        )

    def _matched(self, scenarios: ScenarioSet, segments: pd.DataFrame, action_safe) -> np.ndarray:
        """Control-matched frames of the final splits (a score-only set is its own fit)."""
        split = np.full(len(scenarios.frames), None, dtype=object)
        for name, g in segments.groupby("split"):
            split[(g["first"].to_numpy()[:, None] + np.arange(self.hparams.window)).ravel()] = name
        if not (split == "train").any():
            split = np.where(split == None, None, np.where(split == "test", "train", split))  # noqa: E711
        keep = cached_matched_frames(
            scenarios.root / ".matched",
            scenarios.controls(),
            scenarios.frames.scenario.to_numpy(),
            split,
            ~action_safe,
        )
        return keep

    def build(
        self,
        embeddings: dict[str, torch.Tensor],
        controls: torch.Tensor,
        segments: pd.DataFrame,
        frame_labels: tuple[np.ndarray, ...] | None = None,
    ) -> None:
        """Split the segments over in-memory embeddings; ``setup`` calls this after reading disk."""
        hp = self.hparams
        self.segments = segments
        self.embed_dims = {b: int(e.shape[-1]) for b, e in embeddings.items()}
        self.camera_counts = {b: int(e.shape[1]) for b, e in embeddings.items()}
        self.num_cameras = next(iter(self.camera_counts.values()))
        self.control_dim = controls.shape[1]
        check_splits(segments, hp.data, score_only=hp.score_only, val_fraction=hp.val_fraction)
        train_rows = segments.loc[segments.split == "train", "first"].to_numpy()
        if len(train_rows):
            window_rows = (train_rows[:, None] + np.arange(hp.window)).ravel()
            self.control_scale = controls[window_rows].std(0).clamp_min(1e-3)
            # the box a filter's QP searches: the data's own where it records one, else the range
            # the training controls span
            recorded = self.scenarios and self.scenarios.info.get("control_bounds")
            lo, hi = controls[window_rows].min(0).values, controls[window_rows].max(0).values
            self.control_bounds = recorded or [lo.tolist(), hi.tolist()]
        # computed once here, so no batch normalises its embeddings again (``StateEncoder.fuse``)
        stats = {b: layer_norm_stats(e) for b, e in embeddings.items()}
        for name in ("train", *EVAL_SPLITS):
            part = segments[segments.split == name]
            if name == "train" and hp.train_stride and frame_labels is not None and len(part):
                scenario_of_frame = self.scenarios.frames.scenario.to_numpy()
                part = strided_segments(
                    part, scenario_of_frame, frame_labels, hp.window, hp.train_stride
                )
            if len(part):
                self.splits[name] = SegmentWindows(
                    embeddings, controls, part, hp.window, frame_labels, stats
                )
        self.test_split_names = [s for s in ("test", "ood_test") if s in self.splits]

    def summary(self) -> pd.DataFrame:
        return segment_counts(self.segments)

    def loader(self, split: str, shuffle: bool = False) -> DataLoader:
        if split not in self.splits:
            raise DataError(
                f"{self.hparams.data}: split {split!r} has no segments; have {sorted(self.splits)}"
            )
        ds = self.splits[split]
        if (
            shuffle
        ):  # the order follows the global seed, so members with other seeds see other orders
            base = RandomSampler(
                ds, generator=torch.Generator().manual_seed(int(torch.randint(2**31, (1,))))
            )
        else:
            base = SequentialSampler(ds)
        # scoring only counts, so its batches are as large as memory allows: a quarter of the
        # operations of batch 48 (the validation pass each epoch, the test pass each trial)
        size = self.hparams.batch_size if shuffle else max(self.hparams.batch_size, SCORING_BATCH)
        return DataLoader(
            ds,
            sampler=BatchSampler(base, size, drop_last=False),
            batch_size=None,
            collate_fn=whole_batch,
        )

    def train_dataloader(self) -> DataLoader:
        return self.loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self.loader("val")

    def test_dataloader(self) -> list[DataLoader]:
        return [self.loader(s) for s in self.test_split_names]

    def split_fingerprint(self) -> dict:
        """What decides which segment is in which split, and how it is labelled: members record it,
        and an ensemble refuses members whose fingerprints differ from its own data's.
        """
        hp = self.hparams
        labels = self.scenarios.info.get("labels", hp.labels) if self.scenarios else hp.labels
        return {
            "dataset_hash": self.dataset_hash,
            "split": hp.split,
            "split_seed": hp.split_seed,
            "val_fraction": hp.val_fraction,
            "test_fraction": hp.test_fraction,
            "ood_towns": sorted(hp.ood_towns),
            "window": hp.window,
            "labels": labels,
            "match_controls": hp.match_controls,
        }

    @property
    def split_hash(self) -> str:
        text = json.dumps(self.split_fingerprint(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def dataset_hash(self) -> str:
        if self.scenarios is None:
            return getattr(self, "_dataset_hash", "")
        return self.scenarios.content_hash()

    @property
    def root(self) -> Path:
        return Path(self.hparams.data)
