"""highway-env's closest-lane lookup with the same answer from a few lanes, not every lane.

Every vehicle asks for its closest lane at every simulation step
(``RoadNetwork.get_closest_lane_index``), and the library measures the distance to every lane of
the network: 32 on a roundabout, 20 at an intersection. A lane's weighted distance,
|r| + how far s lies outside [0, length] (+ the heading's angle, never negative), is the length
of a path from the position to the lane's centre line, so it is at least the Euclidean distance
to the centre line's bounding box (less a sine lane's amplitude). Only the lanes whose bound is
within the smallest distance found can be closest, and among them the first closest in the
network's order is the library's answer, ties included. Other lane kinds are always measured.
"""

from __future__ import annotations

import math
import weakref

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

# a lane is skipped only when its bound exceeds the best distance by this much more than the
# rounding of either (distances are metres, rounded near 1e-13 of their size)
SLACK = 1e-9
# below this many lanes, measuring them all costs less than the bounds (highway: 4, merge: 9;
# roundabout 32, intersection and exit 20; make bench SUITES=simulator)
MIN_LANES = 12


class LaneBounds:
    """Each lane of a network, in the network's order, with its centre line's bounding box."""

    def __init__(self, network: RoadNetwork):
        self.indexes, self.lanes, boxes = [], [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
                    boxes.append(_box(lane))
        box = np.array(boxes, float).reshape(-1, 5)
        self.centre, self.half, self.amplitude = box[:, 0:2], box[:, 2:4], box[:, 4]

    def closest(self, position, heading) -> tuple | None:
        """The library's answer, or None where a distance that is not finite (a position or
        heading that is not) leaves it to the library.
        """
        gap = np.abs(np.asarray(position, float) - self.centre)
        gap -= self.half
        np.maximum(gap, 0.0, out=gap)  # per axis, how far outside the box
        bound = np.sqrt(np.einsum("ij,ij->i", gap, gap)) - self.amplitude
        first = int(bound.argmin())
        best = self.lanes[first].distance_with_heading(position, heading)
        if not math.isfinite(best):
            return None
        near = np.flatnonzero(bound <= best + SLACK * (1.0 + abs(best))).tolist()
        if len(near) == 1:
            return self.indexes[first]
        distances = [
            best if i == first else self.lanes[i].distance_with_heading(position, heading)
            for i in near
        ]
        if any(d != d for d in distances):
            return None
        return self.indexes[near[min(range(len(near)), key=distances.__getitem__)]]


def _box(lane) -> tuple[float, float, float, float, float]:
    """(x centre, y centre, x half-width, y half-width, amplitude) of a box around a lane's
    centre line: the point of it nearest a position is at most the lane's distance away.
    """
    if isinstance(lane, StraightLane):  # a sine lane: within its amplitude of its straight axis
        (x0, y0), (x1, y1) = lane.start, lane.end
        amplitude = abs(lane.amplitude) if isinstance(lane, SineLane) else 0.0
        return (x0 + x1) / 2, (y0 + y1) / 2, abs(x1 - x0) / 2, abs(y1 - y0) / 2, amplitude
    if isinstance(lane, CircularLane):  # the whole circle's box holds any arc of it
        (cx, cy), r = lane.center, abs(lane.radius)
        return cx, cy, r, r, 0.0
    return 0.0, 0.0, math.inf, math.inf, 0.0  # another kind: a bound of 0, always measured


# a network's bounds, made at its first lookup (its lanes never change after a reset); not an
# attribute, so that the copies highway-env makes of a road do not copy them
_BOUNDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class BoundedRoadNetwork(RoadNetwork):
    """A ``RoadNetwork`` whose closest-lane lookup measures only the lanes that can be closest."""

    @classmethod
    def adopt(cls, network: RoadNetwork) -> None:
        """Make ``network`` one of these in place, if it has enough lanes to gain from it."""
        lanes = sum(len(ls) for to_dict in network.graph.values() for ls in to_dict.values())
        if lanes >= MIN_LANES:
            network.__class__ = cls

    def get_closest_lane_index(self, position, heading=None):
        bounds = _BOUNDS.get(self)
        if bounds is None:
            bounds = _BOUNDS[self] = LaneBounds(self)
        index = bounds.closest(position, heading)  # None: a position or heading not finite
        return super().get_closest_lane_index(position, heading) if index is None else index
