"""highway-env's traffic, cheaper to copy and to step: the scene copy a counterfactual rollout
runs in, and intersection rules that predict each vehicle once per check.

Imported by ``simulator`` only once an environment is made or a rollout runs, since importing
highway-env costs about a second.
"""

from __future__ import annotations

import copy

import numpy as np
from highway_env.road.regulation import RegulatedRoad


def sandbox(env, radius: float):
    """A copy of the scene that a rollout may change: far vehicles dropped, no observation.

    highway-env's ``__deepcopy__`` skips the viewer; the road network, which never changes after
    a reset, is shared rather than copied (its lanes were most of a copy's cost). The other
    vehicles' lane-change logic is quadratic in their number, hence the radius.
    """
    road = env.unwrapped.road
    sim = copy.deepcopy(env.unwrapped, {id(road.network): road.network})
    ego = sim.vehicle
    sim.road.record_history = False
    cache: dict = {}
    kept = []
    for v in sim.road.vehicles:
        if v is not ego and np.linalg.norm(v.position - ego.position) > radius:
            continue
        if v is not ego:
            v.on_state_update = lambda v=v: _local_lane_update(v, cache)
        kept.append(v)
    sim.road.vehicles = kept
    return sim


def _nearby_lanes(network, lane_index, cache: dict) -> list:
    """The lanes of a vehicle's road and of the roads it leads to."""
    _from, _to, _ = lane_index
    key = (_from, _to)
    if key not in cache:
        edges = [(_from, _to), *((_to, nxt) for nxt in network.graph.get(_to, {}))]
        cache[key] = [(a, b, i) for a, b in edges for i in range(len(network.graph[a][b]))]
    return cache[key]


def _local_lane_update(vehicle, cache: dict) -> None:
    """``on_state_update`` for the other vehicles of a rollout: the closest lane among the nearby
    ones, not among every lane of the network (highway-env's cost per vehicle and step).
    """
    net = vehicle.road.network
    lanes = _nearby_lanes(net, vehicle.lane_index, cache)
    d = [net.get_lane(i).distance_with_heading(vehicle.position, vehicle.heading) for i in lanes]
    vehicle.lane_index = lanes[int(np.argmin(d))]
    vehicle.lane = net.get_lane(vehicle.lane_index)


def speed_up_regulation(road) -> None:
    """Give an intersection's ``RegulatedRoad`` the same rules at a fraction of their cost."""
    if type(road) is RegulatedRoad:
        road.__class__ = PredictOnceRoad


# a road's predictions during one conflict check; kept off the road, which the ego's prediction
# deep-copies
_PREDICTIONS: dict[int, dict] = {}


class _Prediction:
    """What ``RegulatedRoad.is_conflict_possible`` reads of a vehicle: its size and trajectory."""

    def __init__(self, vehicle, trajectory):
        self.LENGTH, self.WIDTH, self.trajectory = vehicle.LENGTH, vehicle.WIDTH, trajectory

    def predict_trajectory_constant_speed(self, times):
        return self.trajectory


class PredictOnceRoad(RegulatedRoad):
    """highway-env's ``RegulatedRoad``, whose conflict check predicts each vehicle once per check.

    The library predicts both vehicles of every pair, and the ego's prediction (a plain
    ``Vehicle``'s) deep-copies the whole road: an intersection episode cost 1.6x any other. Here
    each vehicle's own prediction is made once per check. A check changes only the target speeds
    and colours of the vehicles it makes yield, which no prediction reads (it extrapolates the
    position, speed and lane), and the pairwise test is the library's own: the answers are the
    library's.
    """

    def enforce_road_rules(self) -> None:
        _PREDICTIONS[id(self)] = {}
        try:
            super().enforce_road_rules()
        finally:
            del _PREDICTIONS[id(self)]

    def is_conflict_possible(self, v1, v2, horizon: int = 3, step: float = 0.25) -> bool:
        times = np.arange(step, horizon, step)
        return RegulatedRoad.is_conflict_possible(
            self._predicted(v1, times), self._predicted(v2, times), horizon, step
        )

    def _predicted(self, vehicle, times) -> _Prediction:
        cache = _PREDICTIONS[id(self)]
        if id(vehicle) not in cache:
            cache[id(vehicle)] = _Prediction(
                vehicle, vehicle.predict_trajectory_constant_speed(times)
            )
        return cache[id(vehicle)]
