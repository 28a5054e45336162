"""``SegmentWindows``: the batches members train and score on, gathered from a store's rows."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import torch

from lit_safety.data.labels import COLLISION, NORMAL


class SegmentWindows(torch.utils.data.Dataset):
    """Indexed by a list of segment positions; returns the whole batch at once."""

    def __init__(
        self,
        embeddings: dict[str, torch.Tensor],
        controls: torch.Tensor,
        segments: pd.DataFrame,
        window: int,
        frame_labels: tuple[np.ndarray, ...] | None = None,
        stats: dict[str, torch.Tensor] | None = None,
    ):
        """``stats``: each backbone's per-frame LayerNorm statistics (``layer_norm_stats``).

        ``frame_labels``: per-frame (state safe, action safe[, action scored]); else from the
        segment label. Unscored actions (not control-matched) count in no loss and no score.
        """
        self.embeddings, self.controls, self.segments = embeddings, controls, segments
        self.stats = stats or {}
        first = torch.tensor(np.array(segments["first"]), dtype=torch.long)
        self.rows = first[:, None] + torch.arange(window)
        self.label = torch.tensor(np.array(segments.label), dtype=torch.long)
        if frame_labels is None:
            self.state_safe = (self.label != COLLISION)[:, None].expand(-1, window)
            self.action_safe = (self.label == NORMAL)[:, None].expand(-1, window)
        else:
            self.state_safe = torch.from_numpy(frame_labels[0])[self.rows]
            self.action_safe = torch.from_numpy(frame_labels[1])[self.rows]
        scored = frame_labels[2] if frame_labels is not None and len(frame_labels) > 2 else None
        self.action_scored = (
            torch.ones_like(self.action_safe, dtype=torch.bool)
            if scored is None
            else torch.from_numpy(np.asarray(scored, bool))[self.rows]
        )
        self.ids = torch.tensor(np.array(segments.index), dtype=torch.long)
        # as arrays once: pandas column access on every batch costs more than the batch's rows
        self.towns, self.scenario_names = segments.town.to_numpy(), segments.scenario.to_numpy()

    def __len__(self) -> int:
        return len(self.segments)

    def subset(self, keep: np.ndarray) -> SegmentWindows:
        """The same windows for the segments where ``keep`` [S] bool is True (the same store)."""
        part = copy.copy(self)
        mask = torch.as_tensor(np.asarray(keep, bool))
        for attr in ("rows", "label", "state_safe", "action_safe", "action_scored", "ids"):
            setattr(part, attr, getattr(self, attr)[mask])
        part.segments = self.segments[mask.numpy()]
        part.towns, part.scenario_names = (
            self.towns[mask.numpy()],
            self.scenario_names[mask.numpy()],
        )
        return part

    def __getitem__(self, idx) -> dict:
        idx = torch.as_tensor(idx, dtype=torch.long)
        rows = self.rows[idx]
        return {
            # index_select on the flat rows: 2.4x faster than advanced indexing of the store
            "embeddings": {
                k: v.index_select(0, rows.flatten()).unflatten(0, rows.shape).float()
                for k, v in self.embeddings.items()
            },
            "embedding_stats": {k: v[rows] for k, v in self.stats.items()},
            "controls": self.controls[rows],
            "label": self.label[idx],
            "state_safe": self.state_safe[idx],
            "action_safe": self.action_safe[idx],
            "action_scored": self.action_scored[idx],
            "segment": self.ids[idx],
            "town": self.towns[idx.numpy()].tolist(),
            "scenario": self.scenario_names[idx.numpy()].tolist(),
        }
