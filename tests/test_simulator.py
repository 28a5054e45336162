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
from lit_safety.filter.policies import Policy, Step

CF = Counterfactual()


def scene(gap: float, ego_speed: float):
    """A highway with the ego at ``ego_speed`` and one stopped car ``gap`` metres ahead, no one else."""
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
    df = pd.DataFrame([
        {"filter": "none", "seed": 1, "collided": False, "off_road": False, "progress": 100.0},
        {"filter": "brake", "seed": 1, "collided": False, "off_road": False, "progress": 30.0},
        {"filter": "slow", "seed": 1, "collided": False, "off_road": False, "progress": 60.0},
        {"filter": "crash", "seed": 1, "collided": True, "off_road": True, "progress": 10.0},
    ])  # fmt: skip
    got = dict(zip(df["filter"], mark_failures(df, 0.5).failure, strict=True))
    assert got == {"none": "none", "brake": "stall", "slow": "none", "crash": "collision"}


def test_advance_brakes_to_a_stop_not_into_reverse():
    env = scene(500.0, 2.0)
    for _ in range(5):
        advance(env, np.array([-5.0, 0.0]))
    assert env.unwrapped.vehicle.speed == pytest.approx(0.0, abs=0.2)


def test_collected_counterfactual_labels_reach_the_segments(tmp_path):
    cfg = CollectConfig(out=str(tmp_path / "hw"), scenario_types=["merge"], episodes_per_type=1, seconds=2.0,
                        view_size=16, workers=1)  # fmt: skip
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
