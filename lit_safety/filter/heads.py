"""Every member's constraint (a, b) and barrier B at the last frame of a window, in one call.

The filter's per-step cost is the members' heads: each re-encodes the window and, for a CBF,
takes ∇B. ``MemberHeads`` evaluates the members that share a shape together (``stacked.py``)
and any other one at a time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lit_safety.filter.stacked import StackedGroup, group_key


@dataclass
class HeadValues:
    a: np.ndarray  # [N, B, K, m]: K rows, the most any member has (``MemberHeads``)
    b: np.ndarray  # [N, B, K]
    barrier: np.ndarray  # [N, B]: B(x) of each CBF member, NaN for a member with no barrier


class MemberHeads:
    """Members grouped by shape (``stacked.StackedGroup``); the rest one at a time."""

    def __init__(self, members, stack: bool = True):

        self.members = list(members)
        groups: dict[tuple, list[int]] = {}
        self.single = []
        for i, m in enumerate(self.members):
            key = group_key(m) if stack else None
            if key is None:
                self.single.append(i)
            else:
                groups.setdefault(key, []).append(i)
        self.groups = [
            (idx, StackedGroup([self.members[i] for i in idx])) for idx in groups.values()
        ]
        # per group, the features of the frames in the window (``StackedGroup.encode``)
        self.frames: list[dict] = [{} for _ in self.groups]
        # every member in one stack, in order (the recipe's pools): its arrays are the answer
        self.one_stack = (
            not self.single
            and len(self.groups) == 1
            and self.groups[0][0] == list(range(len(self.members)))
        )

    def __call__(self, batch: dict) -> HeadValues:
        """K is the most rows any member gives; one with fewer repeats its last row (the same
        constraint). ``batch["frame_ids"]``, where given (a key per window position, unique
        to its frame: ``OnlineFilter`` gives them), lets the stacked members encode each frame
        once while it stays in the window.
        """
        n, size = len(self.members), len(batch["controls"])
        if self.one_stack:
            ga, gb, gbar = self.groups[0][1](batch, self.frames[0])
            f32 = np.float32  # as the assembly below gives them
            return HeadValues(
                ga.numpy().astype(f32, copy=False),
                gb.numpy().astype(f32, copy=False),
                gbar.numpy().astype(f32, copy=False),
            )
        barrier = np.full((n, size), np.nan, np.float32)
        parts = []  # (member indices, a [.., B, K_i, m], b [.., B, K_i])
        for (idx, group), frames in zip(self.groups, self.frames, strict=True):
            ga, gb, gbar = group(batch, frames)
            parts.append((idx, ga.numpy(), gb.numpy()))
            barrier[idx] = gbar.numpy()
        for i in self.single:
            model = self.members[i]
            x = model.encode(batch)[:, -1]
            ai, bi = model.constraints(x)
            parts.append((i, ai.detach().numpy(), bi.detach().numpy()))
            if model.has_barrier:
                barrier[i] = model.barrier(x).detach().numpy()
        k = max(p[1].shape[-2] for p in parts)
        a = np.empty((n, size, k, parts[0][1].shape[-1]), np.float32)
        b = np.empty((n, size, k), np.float32)
        for i, ai, bi in parts:
            a[i], b[i] = ai[..., -1:, :], bi[..., -1:]
            a[i, ..., : ai.shape[-2], :], b[i, ..., : bi.shape[-1]] = ai, bi
        return HeadValues(a, b, barrier)
