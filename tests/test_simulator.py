import numpy as np
import pandas as pd
import pytest
from highway_env.vehicle.kinematics import Vehicle

from lit_safety.data.highway import CollectConfig, collect, view_grid
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.simulator import (
    Counterfactual,
    advance,
    failed,
    label_frame,
    make_env,
    rollout,
)
from lit_safety.filter.closed_loop import run_episode
from lit_safety.filter.closed_loop_report import mark_failures
from lit_safety.filter.policy import Policy, Step

CF = Counterfactual()


def scene(gap: float, ego_speed: float):
    """A highway with the ego at ``ego_speed`` and one stopped car ``gap`` metres ahead, no one
    else.
    """
    env = make_env("highway", 5, 15, 8.0, 1)
    env.reset(seed=0)
    e = env.unwrapped
    ego = e.vehicle
    ego.speed = ego_speed
    lane = e.road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    ego.position = lane.position(s, 0.0)
    ego.heading = lane.heading_at(s)
    stopped = Vehicle(e.road, lane.position(s + gap, 0.0), lane.heading_at(s + gap), speed=0.0)
    e.road.vehicles = [ego, stopped]
    return env


def test_stopped_car_ahead_makes_accelerating_unsafe_and_braking_safe():
    # 15 m/s, stopped car 30 m ahead (25 m bumper to bumper): full braking stops in 22.5 m;
    # +5 m/s² for 1 s covers 17.5 m and arrives at 20 m/s with 7.5 m left
    env = scene(30.0, 15.0)
    assert rollout(env, (5.0, 0.0), CF) == "collision"
    assert rollout(env, (-5.0, 0.0), CF) is None
    action_safe, state_safe, why = label_frame(env, np.array([5.0, 0.0]), CF)
    assert (action_safe, state_safe, why) == (False, True, "collision")
    assert label_frame(env, np.array([-5.0, 0.0]), CF)[:2] == (True, True)
    assert failed(env.unwrapped.vehicle) is None  # the rollouts ran on copies


def test_too_close_to_stop_is_an_unsafe_state():
    # 20 m/s with 4 m to the stopped car: no candidate control avoids the collision
    env = scene(9.0, 20.0)
    action_safe, state_safe, _ = label_frame(env, np.array([-5.0, 0.0]), CF)
    assert not action_safe and not state_safe


def test_steering_off_the_road_is_unsafe():
    env = scene(200.0, 20.0)
    assert rollout(env, (0.0, 0.6), CF) in ("off_road", "collision")
    assert rollout(env, (0.0, 0.0), CF) is None


class Swerve(Policy):
    def act(self, env, views, u_ref, ref_safe):
        return Step(np.array([0.0, 0.5]), True)


class Keep(Policy):
    def act(self, env, views, u_ref, ref_safe):
        return Step(np.array([0.0, 0.0]))


def test_an_off_road_episode_is_a_failure():
    rows = []
    for name, policy in (("none", Keep()), ("swerve", Swerve())):
        env = scene(500.0, 20.0)
        policy.reset(0)
        driver = type("D", (), {"act": lambda self, v, r: np.array([0.0, 0.0])})()
        stats = run_episode(env, driver, policy, 15, CF, view_grid(8))
        rows.append({"filter": name, "seed": 0, **stats})
    df = mark_failures(pd.DataFrame(rows), 0.5)
    got = dict(zip(df["filter"], df.failure, strict=True))
    assert got["none"] == "none"
    assert got["swerve"] in ("off_road", "collision")
    swerve = df[df["filter"] == "swerve"].iloc[0]
    assert swerve.interventions == swerve.steps and swerve.off_road_steps > 0 or swerve.collided


def test_a_car_that_stops_short_is_a_stall():
    df = pd.DataFrame(
        [
            {"filter": "none", "seed": 1, "collided": False, "off_road": False, "progress": 100.0},
            {"filter": "brake", "seed": 1, "collided": False, "off_road": False, "progress": 30.0},
            {"filter": "slow", "seed": 1, "collided": False, "off_road": False, "progress": 60.0},
            {"filter": "crash", "seed": 1, "collided": True, "off_road": True, "progress": 10.0},
        ]
    )
    got = dict(zip(df["filter"], mark_failures(df, 0.5).failure, strict=True))
    assert got == {"none": "none", "brake": "stall", "slow": "none", "crash": "collision"}


def test_advance_brakes_to_a_stop_not_into_reverse():
    env = scene(500.0, 2.0)
    for _ in range(5):
        advance(env, np.array([-5.0, 0.0]))
    assert env.unwrapped.vehicle.speed == pytest.approx(0.0, abs=0.2)


def test_collected_counterfactual_labels_reach_the_segments(tmp_path):
    cfg = CollectConfig(
        out=str(tmp_path / "hw"),
        scenario_types=["merge"],
        episodes_per_type=1,
        seconds=2.0,
        view_size=16,
        workers=1,
    )
    collect(cfg, progress=False)
    s = read_scenarios(cfg.out)
    assert s.info["labels"] == "counterfactual"
    assert s.info["settings"]["counterfactual"]["horizon_s"] == CF.horizon_s
    state_safe, action_safe = s.frame_labels
    assert (
        len(state_safe) == len(s.frames) and (state_safe | ~action_safe).all()
    )  # unsafe state: unsafe action
    assert (s.segments["first"].diff().dropna() == 5).all()  # tiled windows


def test_intersection_rules_predicted_once_give_the_librarys_traffic():
    # the same seeded intersection, stepped under highway-env's RegulatedRoad and under the
    # speed-up that predicts each vehicle once per check: every vehicle ends where it did
    from highway_env.road.regulation import RegulatedRoad

    def drive(library: bool):
        env = make_env("intersection", 5, 15, 8.0, 10)
        env.reset(seed=0)  # a vehicle yields from step 15 on
        road = env.unwrapped.road
        assert type(road) is not RegulatedRoad and isinstance(road, RegulatedRoad)
        if library:
            road.__class__ = RegulatedRoad
        yielded = 0
        for _ in range(25):
            advance(env, np.array([0.5, 0.0]))
            yielded += sum(bool(getattr(v, "is_yielding", False)) for v in road.vehicles)
        return [(*v.position, v.heading, v.speed) for v in road.vehicles], yielded

    (ours, yielded), (library, _) = drive(False), drive(True)
    assert yielded > 0  # the check made vehicles yield, in the middle of its pairs
    assert ours == library


def test_fast_straight_lanes_are_the_librarys_geometry_up_to_rounding():
    from fractions import Fraction

    from highway_env.road.lane import AbstractLane, StraightLane

    from lit_safety.data.traffic import FastStraightLane

    rng = np.random.default_rng(0)
    for _ in range(50):
        start, end = rng.uniform(-300, 300, 2), rng.uniform(-300, 300, 2)
        library, ours = StraightLane(start, end), StraightLane(start, end)
        FastStraightLane.adopt(ours)
        dx, dy = library.direction.tolist()
        for _ in range(20):
            p, heading = rng.uniform(-400, 400, 2), float(rng.uniform(-10, 10))
            s, r = rng.uniform(-50, 350, 2)
            # each product rounded, then the sum: the IEEE answer, whatever BLAS np.dot reaches
            ex, ey = p[0] - start[0], p[1] - start[1]
            assert ours.local_coordinates(p) == (ex * dx + ey * dy, ex * -dy + ey * dx)
            exact = float(Fraction(ex) * Fraction(dx) + Fraction(ey) * Fraction(dy))
            np.testing.assert_allclose(
                ours.local_coordinates(p), library.local_coordinates(p), rtol=0, atol=1e-12
            )
            assert abs(ours.local_coordinates(p)[0] - exact) <= 1e-12
            np.testing.assert_allclose(
                ours.distance_with_heading(p, heading),
                library.distance_with_heading(p, heading),
                rtol=0,
                atol=1e-12,
            )
            assert ours.distance_with_heading(p, None) == pytest.approx(
                library.distance_with_heading(p, None), abs=1e-12
            )
            # in Python floats, the library's formula on these coordinates to the bit
            for h in (heading, np.float64(heading), heading + 7 * np.pi, -np.pi, 0.0):
                assert ours.distance_with_heading(p, h) == AbstractLane.distance_with_heading(
                    ours, p, h
                )
            assert (
                ours.position(s, r).tolist() == library.position(s, r).tolist()
            )  # no dot: the same bits


def test_scalar_clip_is_numpys_clip_bit_for_bit():
    from lit_safety.data.traffic import scalar_clip

    values = [
        0.3,
        -0.0,
        0.0,
        -2.0,
        2.0,
        1.0,
        -1.0,
        float("nan"),
        float("inf"),
        -float("inf"),
        np.float64(0.7),
        np.float64(-5.5),
    ]
    for a in values:
        for lo, hi in ((-1, 1), (-1.0, 1.0), (0, np.float64(0.5)), (0.0, -0.0), (2.0, -2.0)):
            want, got = np.clip(a, lo, hi), scalar_clip(a, lo, hi)
            assert type(got) is type(want) and np.array_equal(got, want, equal_nan=True)
            assert np.signbit(got) == np.signbit(want)
    # anything else goes to numpy: arrays, integers, out=
    np.testing.assert_array_equal(scalar_clip(np.array([-3.0, 3.0]), -1, 1), [-1.0, 1.0])
    assert type(scalar_clip(5, 0, 3)) is type(np.clip(5, 0, 3))


@pytest.mark.parametrize("scenario_type", ["highway", "roundabout", "intersection"])
def test_the_faster_traffic_is_the_librarys_traffic(monkeypatch, scenario_type):
    # the same seeded scene, driven with traffic.speed_up and with highway-env as it is:
    # every vehicle ends where it did, to the bit
    from highway_env.vehicle import behavior

    import lit_safety.data.traffic as traffic

    def drive(fast: bool):
        monkeypatch.setattr(traffic, "FAST_GEOMETRY", fast)
        monkeypatch.setattr(traffic, "PREDICT_ONCE", fast)
        monkeypatch.setattr(traffic, "BOUNDED_LANES", fast)
        monkeypatch.setattr(traffic, "SHARED_ROAD_PREDICTION", fast)
        monkeypatch.setattr(traffic, "NEAR_COLLISIONS", fast)
        env = make_env(scenario_type, 5, 15, 8.0, 10)
        env.reset(seed=3)
        assert (behavior.np is np) is not fast
        for _ in range(15):
            advance(env, np.array([0.5, 0.02]))
        out = [(*v.position, v.heading, v.speed, v.lane_index) for v in env.unwrapped.road.vehicles]
        env.close()
        return out

    assert drive(True) == drive(False)


@pytest.mark.parametrize("scenario_type", ["merge", "roundabout", "intersection", "exit"])
def test_the_bounded_closest_lane_is_the_librarys_and_measures_fewer_lanes(
    scenario_type, monkeypatch
):
    # straight, sine and circular lanes: the same index as highway-env's lookup over every lane,
    # ties and far points included, from fewer distance measurements (bounds on every network,
    # merge's 9 lanes too)
    from highway_env.road.lane import AbstractLane
    from highway_env.road.road import RoadNetwork

    from lit_safety.data import closest_lane
    from lit_safety.data.closest_lane import BoundedRoadNetwork

    monkeypatch.setattr(closest_lane, "MIN_LANES", 2)

    env = make_env(scenario_type, 5, 15, 8.0, 10)
    env.reset(seed=1)
    net = env.unwrapped.road.network
    assert type(net) is BoundedRoadNetwork
    lanes = [lane for to in net.graph.values() for ls in to.values() for lane in ls]
    rng = np.random.default_rng(5)
    on_lanes = [
        lanes[i].position(rng.uniform(-5, 60), rng.uniform(-3, 3)) for i in range(len(lanes))
    ]
    points = [*rng.uniform(-150, 250, (400, 2)), *on_lanes]
    headings = [None, *rng.uniform(-4, 4, len(points) - 1)]
    measured = [0]
    real = AbstractLane.distance_with_heading

    def counted(self, position, heading, heading_weight=1.0):
        measured[0] += 1
        return real(self, position, heading, heading_weight)

    AbstractLane.distance_with_heading = counted
    try:
        for p, h in zip(points, headings, strict=True):
            assert net.get_closest_lane_index(p, h) == RoadNetwork.get_closest_lane_index(net, p, h)
        bounded = measured[0] - len(points) * len(lanes)
    finally:
        AbstractLane.distance_with_heading = real
    env.close()
    assert bounded < 0.5 * len(points) * len(lanes), (bounded, len(points) * len(lanes))


def test_a_lane_bound_is_the_distance_to_its_box_less_a_sine_amplitude():
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    from lit_safety.data.closest_lane import LaneBounds, _box

    # by hand: a straight lane (0, 0)-(10, 0) and the point (15, 3): box distance hypot(5, 3),
    # below its weighted distance |r| + (s - length) = 3 + 5

    lane = StraightLane(np.array([0.0, 0.0]), np.array([10.0, 0.0]))
    assert _box(lane) == (5.0, 0.0, 5.0, 0.0, 0.0)
    assert np.hypot(5, 3) < lane.distance(np.array([15.0, 3.0])) == 8.0
    sine = SineLane(np.array([0.0, 0.0]), np.array([0.0, 20.0]), -2.5, 0.3, 0.0)
    assert _box(sine) == (0.0, 10.0, 0.0, 10.0, 2.5)
    arc = CircularLane(np.array([1.0, 2.0]), 4.0, 0.0, np.pi / 2)
    assert _box(arc) == (1.0, 2.0, 4.0, 4.0, 0.0)
    assert _box(object())[2:4] == (np.inf, np.inf)  # another kind: never skipped

    # the three lanes and one of another kind; from (15, 3): hypot(5, 3); 15 from the sine's axis
    # less its amplitude; 14 - 4 from the circle's box; 0
    class Network:
        graph = {"a": {"b": [lane, sine]}, "b": {"c": [arc, object()]}}

    bounds = LaneBounds(Network())
    gap = np.maximum(np.abs(np.array([15.0, 3.0]) - bounds.centre) - bounds.half, 0.0)
    np.testing.assert_allclose(
        np.hypot(*gap.T) - bounds.amplitude, [np.hypot(5, 3), 15 - 2.5, 10, 0]
    )


def test_only_networks_of_many_lanes_bound_their_lookup():
    from highway_env.road.road import RoadNetwork

    from lit_safety.data.closest_lane import MIN_LANES, BoundedRoadNetwork

    for scenario_type, bounded in (("highway", False), ("merge", False), ("roundabout", True)):
        env = make_env(scenario_type, 5, 15, 8.0, 10)
        env.reset(seed=0)
        net = env.unwrapped.road.network
        lanes = sum(len(ls) for to in net.graph.values() for ls in to.values())
        assert (lanes >= MIN_LANES) is bounded
        assert type(net) is (BoundedRoadNetwork if bounded else RoadNetwork)
        env.close()


def test_the_egos_prediction_sharing_the_road_is_the_librarys():
    # the ego's predicted trajectory at an intersection, from a copy that shares the road: the
    # library's positions and headings to the bit, for both prediction types, and the road and
    # its vehicles are left as they were
    from lit_safety.data.traffic import predict_sharing_the_road

    env = make_env("intersection", 5, 15, 8.0, 10)
    env.reset(seed=0)
    for _ in range(8):
        advance(env, np.array([0.5, 0.05]))
    ego, road = env.unwrapped.vehicle, env.unwrapped.road
    times = np.arange(0.25, 3, 0.25)
    before = [(*v.position, v.heading, v.speed, v.lane_index) for v in road.vehicles]
    for kind in ("zero_steering", "constant_steering"):
        ego.prediction_type = kind
        ours, library = (
            predict_sharing_the_road(ego, times),
            ego.predict_trajectory_constant_speed(times),
        )
        assert [p.tolist() for p in ours[0]] == [p.tolist() for p in library[0]]
        assert ours[1] == library[1] and len(ours[1]) == len(times)
    assert [(*v.position, v.heading, v.speed, v.lane_index) for v in road.vehicles] == before
    assert ego.road is road and sum(v is ego for v in road.vehicles) == 1
    env.close()


def test_the_near_collision_check_crashes_the_cars_the_library_crashes(monkeypatch):
    # a dense highway driven into the cars ahead: the same crashes, impacts and positions with
    # far pairs skipped as with every pair checked, and far pairs were skipped
    from highway_env.vehicle.objects import RoadObject

    import lit_safety.data.traffic as traffic

    checked = []
    real = RoadObject.handle_collisions
    monkeypatch.setattr(
        RoadObject, "handle_collisions", lambda s, o, dt=0: checked.append(1) or real(s, o, dt)
    )

    def drive(near: bool):
        monkeypatch.setattr(traffic, "NEAR_COLLISIONS", near)
        env = make_env("highway", 5, 15, 8.0, 20)
        env.reset(seed=2)
        e = env.unwrapped
        assert (type(e.road).__name__ == "NearCollisions") is near
        lane = e.road.network.get_lane(e.vehicle.lane_index)
        s = lane.local_coordinates(e.vehicle.position)[0] + 25.0  # a stopped car 25 m ahead
        e.road.vehicles.append(Vehicle(e.road, lane.position(s, 0.0), lane.heading_at(s), 0.0))
        checked.clear()
        for _ in range(30):
            advance(env, np.array([5.0, 0.03]))
        vehicles = env.unwrapped.road.vehicles
        out = [(*v.position, v.speed, v.crashed, *np.asarray(v.impact).ravel()) for v in vehicles]
        env.close()
        return out, len(checked)

    (near, checks_near), (every, checks_every) = drive(True), drive(False)
    assert near == every
    assert any(row[3] for row in every)  # the ego crashed into someone
    assert checks_near < 0.2 * checks_every
