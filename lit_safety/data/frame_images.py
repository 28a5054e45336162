"""What loader workers do for ``embed``: read each frame's images once and preprocess them."""

from __future__ import annotations

from contextlib import contextmanager

import torch
from torch.utils.data import Dataset

from lit_safety.data.labels import DataError
from lit_safety.data.scenarios import ScenarioSet


class FrameImages(Dataset):
    """All cameras of frames ``start`` .. ``stop - 1``, for each distinct preprocessing: runs in
    loader workers. An image is read once, at the JPEG draft size the preprocessings need.
    """

    def __init__(self, scenarios: ScenarioSet, preprocesses: list, start: int, stop: int):
        self.scenarios, self.preprocesses = scenarios, preprocesses
        self.start, self.stop = start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        row, out = self.start + i, [[] for _ in self.preprocesses]
        for camera in self.scenarios.cameras:
            decoded = {}  # the draft size depends on the target size only: one decode per size
            for p, views in zip(self.preprocesses, out, strict=True):
                if p.size not in decoded:
                    decoded[p.size] = self.scenarios.load_image(row, camera, p.draft_request)
                views.append(p(decoded[p.size]))
        return tuple(torch.stack(views) for views in out)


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
