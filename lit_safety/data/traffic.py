"""highway-env's traffic, cheaper to copy and to step: the scene copy a counterfactual rollout
runs in, and intersection rules that predict each vehicle once per check.

Imported by ``simulator`` only once an environment is made or a rollout runs, since importing
highway-env costs about a second.
"""

from __future__ import annotations

import copy
import math
import types

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from lit_safety.data.closest_lane import BoundedRoadNetwork


def sandbox(env, radius: float):
    """A copy of the scene that a rollout may change: far vehicles dropped, no observation.

    highway-env's ``__deepcopy__`` skips the viewer; the road network, which never changes after
    a reset, is shared rather than copied (its lanes were most of a copy's cost). The other
    vehicles' lane-change logic is quadratic in their number, hence the radius.
    """
    road = env.unwrapped.road
    everyone = road.vehicles
    if COPY_NEAR_ONLY:  # the far vehicles are not copied only to be dropped
        road.vehicles = _near(everyone, env.unwrapped.vehicle, radius)
    try:
        sim = copy.deepcopy(env.unwrapped, {id(road.network): road.network})
    finally:
        road.vehicles = everyone
    if not COPY_NEAR_ONLY:
        sim.road.vehicles = _near(sim.road.vehicles, sim.vehicle, radius)
    sim.road.record_history = False
    cache: dict = {}
    for v in sim.road.vehicles:
        if v is not sim.vehicle:
            v.on_state_update = lambda v=v: _local_lane_update(v, cache)
    return sim


def _near(vehicles: list, ego, radius: float) -> list:
    return [v for v in vehicles if v is ego or np.linalg.norm(v.position - ego.position) <= radius]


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
    vehicle.lane_index = lanes[min(range(len(d)), key=d.__getitem__)]  # the first closest
    vehicle.lane = net.get_lane(vehicle.lane_index)


class FastStraightLane(StraightLane):
    """highway-env's ``StraightLane`` in Python floats, without numpy's cost per call on
    2-vectors. Every vehicle looks up its closest lane among all lanes at every simulation step
    (the library's ``distance_with_heading``, over these coordinates), and the IDM traffic
    projects positions onto lanes (``make bench SUITES=simulator`` measures it with
    ``scalar_clip``).

    Not always the library's last bits: its ``np.dot`` goes through BLAS, which on x86 with FMA
    fuses the second multiply-add; here each product is rounded, the same on every machine. The
    coordinates differ by under 1e-12 m, and the benchmark's episodes write the same bytes.
    """

    @classmethod
    def adopt(cls, lane: StraightLane) -> None:
        """Make ``lane`` one of these in place; it keeps its geometry, as Python floats too."""
        lane.__class__ = cls
        (sx, sy), (dx, dy) = lane.start.tolist(), lane.direction.tolist()
        lane._xy = (sx, sy, dx, dy)

    def local_coordinates(self, position) -> tuple[float, float]:
        sx, sy, dx, dy = self._xy
        ex, ey = float(position[0]) - sx, float(position[1]) - sy
        return ex * dx + ey * dy, ex * -dy + ey * dx  # direction_lateral = (-dy, dx)

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        sx, sy, dx, dy = self._xy
        lon, lat = float(longitudinal), float(lateral)
        return np.array([sx + lon * dx + lat * -dy, sy + lon * dy + lat * dx])

    def distance_with_heading(self, position, heading, heading_weight: float = 1.0):
        """``AbstractLane.distance_with_heading`` in Python floats: the same operations on the
        same values (numpy's and Python's ``%`` agree, the sign of a zero aside, which the
        ``- pi`` after it erases), to the bit, without four calls and a numpy scalar per lane.
        """
        if heading is None:
            return self.distance(position)
        s, r = self.local_coordinates(position)
        turn = float(heading) - float(self.heading)
        angle = abs((turn + math.pi) % (2 * math.pi) - math.pi)  # highway_env.utils.wrap_to_pi
        return abs(r) + max(s - self.length, 0) + max(0 - s, 0) + heading_weight * angle


_F64, _NUMBERS = np.float64, (float, int, np.float64)


def scalar_clip(a, a_min, a_max, *args, **kwargs):
    """``np.clip`` with numpy's own rule for one float (max, then min; a NaN kept), at a tenth of
    its cost: IDM vehicles clip several scalars per vehicle and step, a sixth of a rollout.
    """
    t = type(a)
    if (
        (t is float or t is _F64)
        and not args
        and not kwargs
        and type(a_min) in _NUMBERS
        and type(a_max) in _NUMBERS
    ):
        v = a if (a != a or a >= a_min) else a_min  # numpy's max, then min: ties and NaN keep a
        v = v if (v != v or v <= a_max) else a_max
        return _F64(v)
    return np.clip(a, a_min, a_max, *args, **kwargs)


# all on; off only for the benchmark's baselines (``tests/bench/bench_simulator.py``)
COPY_NEAR_ONLY = True  # a rollout's scene copy: the vehicles within its radius only
PREDICT_ONCE = True  # intersection rules
FAST_GEOMETRY = True  # straight lanes in Python floats, scalar clips
BOUNDED_LANES = True  # the closest-lane lookup measures only the lanes that can be closest
SHARED_ROAD_PREDICTION = True  # the ego's predicted trajectory copies the ego, not its road
NEAR_COLLISIONS = True  # the collision check skips the pairs its own pre-check calls far


def _numpy_for_vehicles(fast: bool) -> None:
    """highway-env's vehicle modules read ``np.clip`` through their module's ``np``."""
    from highway_env.vehicle import behavior, controller

    for module in (behavior, controller):
        if fast and module.np is np:
            fast_np = types.ModuleType("numpy")
            fast_np.__dict__.update(np.__dict__, clip=scalar_clip)
            module.np = fast_np
        elif not fast:
            module.np = np


def speed_up(road) -> None:
    """The same traffic at a fraction of highway-env's cost, once a road is built: straight lanes in
    Python floats, scalar clips, intersection rules that predict each vehicle once, a
    closest-lane lookup that measures only the lanes that can be closest, and a collision check
    that skips far pairs.
    """
    _numpy_for_vehicles(FAST_GEOMETRY)
    if PREDICT_ONCE and type(road) is RegulatedRoad:
        road.__class__ = PredictOnceRoad
    if BOUNDED_LANES and type(road.network) is RoadNetwork:
        BoundedRoadNetwork.adopt(road.network)
    if NEAR_COLLISIONS and type(road) in NEAR_COLLISIONS_OF:
        road.__class__ = NEAR_COLLISIONS_OF[type(road)]
    if not FAST_GEOMETRY:
        return
    for to_dict in road.network.graph.values():
        for lanes in to_dict.values():
            for lane in lanes:
                if type(lane) is StraightLane:
                    FastStraightLane.adopt(lane)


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
            plain = type(vehicle).predict_trajectory_constant_speed is (
                Vehicle.predict_trajectory_constant_speed
            )
            if SHARED_ROAD_PREDICTION and plain:
                trajectory = predict_sharing_the_road(vehicle, times)
            else:
                trajectory = vehicle.predict_trajectory_constant_speed(times)
            cache[id(vehicle)] = _Prediction(vehicle, trajectory)
        return cache[id(vehicle)]


def predict_sharing_the_road(vehicle, times) -> tuple[list[np.ndarray], list[float]]:
    """``Vehicle.predict_trajectory_constant_speed`` (the ego's, a plain kinematic vehicle), whose
    copy of the vehicle shares its road instead of deep-copying it, every vehicle and lane with it
    (5 ms a prediction at an intersection). Stepping the copy only reads the road: its closest
    lane. The same positions and headings, to the bit (tests/test_simulator.py).
    """
    if vehicle.prediction_type == "zero_steering":
        action = {"acceleration": 0.0, "steering": 0.0}
    elif vehicle.prediction_type == "constant_steering":
        action = {"acceleration": 0.0, "steering": vehicle.action["steering"]}
    else:
        raise ValueError("Unknown predition type")
    copied = copy.deepcopy(vehicle, {id(vehicle.road): vehicle.road})
    copied.act(action)
    positions, headings = [], []
    for dt in np.diff(np.concatenate(([0.0], times))):
        copied.step(dt)
        positions.append(copied.position.copy())
        headings.append(copied.heading)
    return positions, headings


class NearCollisions(Road):
    """``Road.step`` whose pairwise collision check skips the pairs that the library's own
    spherical pre-check (``RoadObject._is_colliding``) would call far.

    That pre-check compares ``np.linalg.norm`` of the offset with (d_1 + d_2) / 2 + v_1 dt for
    every pair at every simulation step (20 vehicles: 190 pairs, 1.5 µs each). Here the squared
    offset in Python floats is compared with that reach, squared and widened by 1e-9: a pair
    that passes is far by the library's norm too, whatever its last bits, and a far pair has no
    effect in ``handle_collisions``. Positions and speeds do not change while collisions are
    checked, so they are read once. Vehicles of a kind that checks collisions its own way are
    always checked.
    """

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        vehicles = self.vehicles
        xy = [v.position.tolist() for v in vehicles]
        for i, vehicle in enumerate(vehicles):
            plain = type(vehicle).handle_collisions is RoadObject.handle_collisions and (
                type(vehicle)._is_colliding is RoadObject._is_colliding
            )
            (x, y), moved = xy[i], vehicle.speed * dt
            for j in range(i + 1, len(vehicles)):
                other = vehicles[j]
                if plain:
                    reach = (vehicle.diagonal + other.diagonal) / 2 + moved
                    dx, dy = xy[j][0] - x, xy[j][1] - y
                    if reach < 0 or dx * dx + dy * dy > reach * reach * (1 + 1e-9):
                        continue
                vehicle.handle_collisions(other, dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)


class RegulatedNearCollisionsRoad(RegulatedRoad, NearCollisions):
    pass


class PredictOnceNearCollisionsRoad(PredictOnceRoad, NearCollisions):
    pass


# the road classes that ``speed_up`` gives the near-collision check, by the class they replace
NEAR_COLLISIONS_OF = {
    Road: NearCollisions,
    RegulatedRoad: RegulatedNearCollisionsRoad,
    PredictOnceRoad: PredictOnceNearCollisionsRoad,
}
