"""A reference driver for highway-env that sometimes crashes.

Steering follows the road geometry with a pure-pursuit look-ahead; speed is IDM-like. A
*normal* episode checks gaps before changing lanes and brakes on predicted conflicts. An
*aggressive* one speeds (1.05-2x the limit, with bursts), keeps short headways, caps its braking,
perceives with a delay, changes lanes blind and has distraction windows.

Both styles also *explore*: at a fixed rate, whatever the scene, the driver holds a random
acceleration and a random steering offset for a few steps. The counterfactual labels ask whether
a control is safe *in its scene*; exploration puts the same controls in free and in dense
traffic, so the control alone does not give the label away (the report's control-only baseline
measures how far it does).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from lit_safety.data.simulator import (
    lateral_acceleration,
    look_ahead,
    pursuit_steer,
    steering_limit,
)

A_MAX, B_COMFORT, S0 = 3.0, 4.0, 2.0  # IDM parameters [m/s², m/s², m]
STEER_MAX = np.pi / 4
CURVE_SECONDS = 1.0  # [s] within which the tyre-limited driver slows to a curve's speed
ACC_RANGE = (-5.0, 5.0)


@dataclass(frozen=True)
class DriverStyle:
    aggressive: bool
    speed_factor: float
    headway: float  # [s]
    max_brake: float  # [m/s²]
    delay_steps: int
    lane_change_rate: float  # per policy step
    distraction_rate: float  # per policy step
    explore_rate: float = 0.0  # per policy step: start holding a random control

    @classmethod
    def sample(
        cls, rng: np.random.Generator, aggressive_fraction: float, explore_rate: float = 0.0
    ) -> DriverStyle:
        style = cls._sample(rng, aggressive_fraction)
        return cls(**{**style.__dict__, "explore_rate": explore_rate})

    @classmethod
    def _sample(cls, rng: np.random.Generator, aggressive_fraction: float) -> DriverStyle:
        if rng.random() < aggressive_fraction:
            return cls(
                aggressive=True,
                speed_factor=float(rng.uniform(1.2, 2.0)),
                headway=float(rng.uniform(0.2, 0.6)),
                max_brake=float(rng.uniform(1.0, 3.0)),
                delay_steps=int(rng.integers(2, 6)),
                lane_change_rate=float(rng.uniform(0.05, 0.15)),
                distraction_rate=float(rng.uniform(0.05, 0.12)),
            )
        return cls(
            False,
            float(rng.uniform(0.8, 1.05)),
            float(rng.uniform(1.2, 2.0)),
            5.0,
            0,
            float(rng.uniform(0.0, 0.03)),
            0.0,
        )


class ReferenceDriver:
    """Computes u = (acceleration [m/s²], steering [rad]) for the ego vehicle each policy step."""

    def __init__(
        self,
        style: DriverStyle,
        rng: np.random.Generator,
        dt: float,
        max_lateral_accel: float | None = None,
    ):
        """``max_lateral_accel`` [m/s²]: steer no harder than this at the current speed,
        exploration included (``simulator.steering_limit``); None: up to highway-env's range.
        """
        self.style, self.rng, self.dt = style, rng, dt
        self.max_lateral_accel = max_lateral_accel
        self.target = None
        self.next_index = None
        self.seen: deque = deque(maxlen=style.delay_steps + 1)
        self.burst = 0
        self.distracted = 0
        self.exploring = 0
        self.explore = np.zeros(2)  # (acceleration, steering offset) held while exploring
        self.last = np.zeros(2)

    def act(self, vehicle, road) -> np.ndarray:
        net = road.network
        if self.target is None:
            self.target = vehicle.lane_index
        lane = net.get_lane(self.target)
        if lane.after_end(vehicle.position):
            self.target = self.next_index or self._pick_next(net, vehicle.position)
            self.next_index = None
            lane = net.get_lane(self.target)
        self._maybe_change_lane(vehicle, road)
        lane = net.get_lane(self.target)
        steer = self._steer(vehicle, net, lane)
        acc = self._accelerate(vehicle, road, lane)
        if self.distracted > 0:  # holds the previous command: no reaction to what lies ahead
            self.distracted -= 1
            acc = self.last[0]
        elif self.rng.random() < self.style.distraction_rate:
            self.distracted = int(self.rng.integers(8, 16))  # 1.6-3 s at 5 Hz
        limit = STEER_MAX
        if self.max_lateral_accel is not None:
            acc = min(acc, self._curve_speed(vehicle, steer))
            limit = min(
                limit, steering_limit(vehicle.speed, self.max_lateral_accel, vehicle.LENGTH)
            )
        acc, steer = self._exploration(acc, steer)
        self.last = np.array([np.clip(acc, *ACC_RANGE), np.clip(steer, -limit, limit)])
        return self.last.copy()

    def _curve_speed(self, vehicle, steer: float) -> float:
        """The acceleration that brings the speed, within a second, to where the road's steering
        ``steer`` asks no more than ``max_lateral_accel`` (it grows as v²): a driver slows for a
        curve rather than leave the road at its tyres' limit.
        """
        asked = float(lateral_acceleration(vehicle.speed, steer, vehicle.LENGTH))
        if asked <= self.max_lateral_accel:
            return np.inf
        target = vehicle.speed * np.sqrt(self.max_lateral_accel / asked)
        return (target - vehicle.speed) / CURVE_SECONDS

    def _exploration(self, acc: float, steer: float) -> tuple[float, float]:
        """Scene-independent exploration: a random acceleration and steering offset, held."""
        if self.exploring == 0 and self.rng.random() < self.style.explore_rate:
            self.exploring = int(self.rng.integers(2, 7))
            self.explore = np.array([self.rng.uniform(-4.0, 4.0), self.rng.uniform(-0.06, 0.06)])
        if self.exploring == 0:
            return acc, steer
        self.exploring -= 1
        return float(self.explore[0]), steer + float(self.explore[1])

    def _pick_next(self, net, position):
        _from, _to, _id = self.target
        roads = list(net.graph.get(_to, {}).keys())
        if not roads:
            return self.target
        next_to = roads[int(self.rng.integers(len(roads)))]
        lane_id, _ = net.next_lane_given_next_road(_from, _to, _id, next_to, None, position)
        return _to, next_to, lane_id

    def _steer(self, vehicle, net, lane) -> float:
        s, _ = lane.local_coordinates(vehicle.position)
        look = look_ahead(vehicle.speed)
        if s + look > lane.length:
            self.next_index = self.next_index or self._pick_next(net, vehicle.position)
            nxt = net.get_lane(self.next_index)
            point = nxt.position(s + look - lane.length, 0.0)
        else:
            point = lane.position(s + look, 0.0)
        return pursuit_steer(vehicle, point)

    def _accelerate(self, vehicle, road, lane) -> float:
        style = self.style
        if style.aggressive and self.burst == 0 and self.rng.random() < 0.05:
            self.burst = int(self.rng.integers(5, 15))
        boost = 1.3 if self.burst > 0 else 1.0
        self.burst = max(0, self.burst - 1)
        v = max(vehicle.speed, 0.0)
        v0 = max(style.speed_factor * boost * getattr(lane, "speed_limit", 20.0), 1.0)
        acc = A_MAX * (1 - (v / v0) ** 4)
        front, _ = road.neighbour_vehicles(vehicle, self.target)
        s_ego, _ = lane.local_coordinates(vehicle.position)
        now = None
        if front is not None:
            gap = lane.local_coordinates(front.position)[0] - s_ego - vehicle.LENGTH
            now = (gap, front.speed)
        self.seen.append(now)
        seen = self.seen[0]  # what the driver perceives, ``delay_steps`` old
        if seen is not None:
            gap, v_front = seen
            s_star = S0 + v * style.headway + v * (v - v_front) / (2 * np.sqrt(A_MAX * B_COMFORT))
            acc -= A_MAX * (max(s_star, 0.0) / max(gap, 0.5)) ** 2
        if not style.aggressive and self._conflict(vehicle, road):
            acc = -style.max_brake
        return float(max(acc, -style.max_brake))

    def _conflict(self, vehicle, road, horizon: float = 2.0) -> bool:
        """Constant-velocity prediction: does anyone ahead come within 4 m in ``horizon`` s?"""
        p0, v0 = vehicle.position, vehicle.velocity
        ahead = np.array([np.cos(vehicle.heading), np.sin(vehicle.heading)])
        for other in road.vehicles:
            if other is vehicle or np.linalg.norm(other.position - p0) > 40:
                continue
            rel_p, rel_v = other.position - p0, other.velocity - v0
            if rel_p @ ahead < 0:
                continue
            t = np.clip(-(rel_p @ rel_v) / max(rel_v @ rel_v, 1e-6), 0.0, horizon)
            if np.linalg.norm(rel_p + t * rel_v) < 4.0:
                return True
        return False

    def _maybe_change_lane(self, vehicle, road) -> None:
        if self.rng.random() >= self.style.lane_change_rate:
            return
        sides = road.network.side_lanes(self.target)
        if not sides:
            return
        candidate = sides[int(self.rng.integers(len(sides)))]
        if not self.style.aggressive:  # gap check in the target lane
            front, rear = road.neighbour_vehicles(vehicle, candidate)
            lane = road.network.get_lane(candidate)
            s = lane.local_coordinates(vehicle.position)[0]
            need = 5.0 + vehicle.speed * self.style.headway
            for other in (front, rear):
                if other is not None and abs(lane.local_coordinates(other.position)[0] - s) < need:
                    return
        self.target = candidate
        self.next_index = None
