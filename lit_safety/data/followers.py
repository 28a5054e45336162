"""Cars behind the ego that follow close and react late, so that braking is a real decision.

highway-env's IDM vehicles keep a 1.5 s gap and react at once, so on the embedded default an ego
that brakes is almost never hit from behind (issue: vision-based in effect, item 4). A
``Follower`` keeps a shorter gap and carries out each acceleration it decides a reaction time
later, as a human driver does: while it is close, an ego that brakes hard for no reason is
rear-ended and one that brakes gently is not. ``collect --followers N`` places N of them behind
the ego at each reset; each drops back to its own gap within a few seconds
(experiments/followers.md).

Imported only once an environment is made, since importing highway-env costs about a second.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

GAP_M = (4.0, 10.0)  # bumper-to-bumper gap to the car ahead at the reset, drawn uniformly [m]
EAGER_MS = 10.0  # a follower would drive this much faster than the ego (IDM clips it to the
# lane's speed limit): it closes up [m/s]
CLEAR_M = 4.0  # a vehicle of the scene this close to a follower's place is removed [m]


class Follower(IDMVehicle):
    """IDM at a tailgater's 0.4 s time gap that keeps its lane, each acceleration applied
    ``REACTION_S`` late; until then it holds its speed.
    """

    TIME_WANTED = 0.4  # [s] (IDMVehicle: 1.5)
    DISTANCE_WANTED = 2.0 + IDMVehicle.LENGTH  # [m] centre to centre (IDMVehicle: 5 + length)
    REACTION_S = 1.2  # [s] a driver's perception and reaction time

    def __init__(self, *args, sim_hz: int = 15, **kwargs):
        super().__init__(*args, enable_lane_change=False, **kwargs)
        self.pending = deque([0.0] * max(int(round(self.REACTION_S * sim_hz)), 1))

    def act(self, action=None) -> None:
        super().act(action)  # IDM's acceleration now; it is carried out REACTION_S later
        if self.crashed:
            return
        self.pending.append(float(self.action["acceleration"]))
        self.action["acceleration"] = self.pending.popleft()

    @staticmethod
    def describe() -> dict:
        """What a dataset with followers records of them (``dataset.json``)."""
        return {
            "time_gap_s": Follower.TIME_WANTED,
            "jam_distance_m": Follower.DISTANCE_WANTED,
            "reaction_s": Follower.REACTION_S,
            "max_braking": Follower.ACC_MAX,
            "gap_m": list(GAP_M),
            "faster_than_ego_ms": EAGER_MS,
            "lane_changes": False,
        }


def place_followers(env, n: int, rng: np.random.Generator) -> list[Follower]:
    """``n`` followers in the ego's lane behind it, one behind the other, at the ego's speed.

    Each stands a gap drawn from ``GAP_M`` behind the car ahead of it; a vehicle of the scene
    where one is placed is removed (they would collide at once). A follower that would stand
    before the start of the ego's lane is not placed. Returns the followers placed.
    """
    e = env.unwrapped
    ego, road = e.vehicle, e.road
    lane = road.network.get_lane(ego.lane_index)
    s = lane.local_coordinates(ego.position)[0]
    placed: list[Follower] = []
    for _ in range(n):
        s -= Follower.LENGTH + rng.uniform(*GAP_M)
        if s < 0:
            break
        v = Follower(
            road,
            lane.position(s, 0),
            lane.heading_at(s),
            ego.speed,
            target_lane_index=ego.lane_index,
            target_speed=ego.speed + EAGER_MS,
            sim_hz=e.config["simulation_frequency"],
        )
        road.vehicles = [
            o
            for o in road.vehicles
            if o is ego
            or isinstance(o, Follower)
            or np.linalg.norm(o.position - v.position) > CLEAR_M + o.LENGTH
        ]
        road.vehicles.append(v)
        placed.append(v)
    return placed
