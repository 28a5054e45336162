import numpy as np
import pytest

from lit_safety.data import driver as driver_mod
from lit_safety.data.highway import CAMERAS, CollectConfig, collect, view_grid
from lit_safety.data.labels import COLLISION, PRE_COLLISION, segments_from_flags
from lit_safety.data.scenarios import read_collision_flags, read_scenarios
from lit_safety.data.simulator import IND_TYPES, OOD_TYPES


def small_collection(out, **settings) -> CollectConfig:
    """A collection small enough for a test: one merge episode of 1 s at 16 px, one process."""
    return CollectConfig(
        out=str(out),
        **{
            "scenario_types": ["merge"],
            "episodes_per_type": 1,
            "seconds": 1.0,
            "view_size": 16,
            "workers": 1,
            **settings,
        },
    )


def test_view_grid_geometry():
    g = view_grid(5)
    front, back = g[0], g[1]
    assert g.shape == (5, 5, 5, 2)
    np.testing.assert_allclose(front[0, 2], [27.0, 0.0])  # top centre is 27 m ahead
    np.testing.assert_allclose(front[-1, 2], [-3.0, 0.0])
    np.testing.assert_allclose(back[0, 2], [-27.0, 0.0], atol=1e-9)  # rear camera looks back


def test_collector_writes_every_scenario_type_in_the_reader_layout(tmp_path):
    cfg = CollectConfig(
        out=str(tmp_path / "hw"),
        scenario_types=[*IND_TYPES, *OOD_TYPES],
        episodes_per_type=1,
        seconds=2.0,
        view_size=32,
        workers=1,
    )
    result = collect(cfg, progress=False)
    assert result["new_episodes"] == 8
    s = read_scenarios(cfg.out)
    assert s.cameras == CAMERAS
    assert set(s.frames.town) == {*IND_TYPES, *OOD_TYPES}
    assert s.frames.groupby("scenario").size().min() >= 10
    assert s.load_image(0, "Camera_Front").size == (32, 32)
    assert np.isfinite(s.controls()).all()
    assert collect(cfg, progress=False)["new_episodes"] == 0  # finished scenarios are kept


def test_forced_collision_is_labelled_by_the_rule(tmp_path, monkeypatch):
    # flooring the throttle on a dense highway rear-ends someone within a few seconds
    monkeypatch.setattr(driver_mod.ReferenceDriver, "act", lambda self, v, r: np.array([5.0, 0.0]))
    cfg = CollectConfig(
        out=str(tmp_path / "hw"),
        scenario_types=["highway"],
        episodes_per_type=1,
        seconds=10.0,
        view_size=16,
        vehicles=40,
        workers=1,
        after_crash_frames=6,
        labels="rule",
    )
    collect(cfg, progress=False)
    s = read_scenarios(cfg.out)
    assert s.info["labels"] == "rule"
    (stype,) = set(s.frames.scenario_type)
    assert stype == "highway_accident"
    name = s.frames.scenario.iloc[0]
    flags = read_collision_flags(
        tmp_path / "hw" / stype / "ego_vehicle" / "collision" / f"{name}.txt", list(s.frames.frame)
    )
    c = int(np.argmax(flags))
    assert flags[c:].all() and not flags[:c].any()  # crashed stays crashed
    assert len(flags) == c + 7  # the collector keeps after_crash_frames frames after the crash
    got = [(int(s.frames.frame[r["first"]]), int(r["label"])) for _, r in s.segments.iterrows()]
    assert got == segments_from_flags(flags, 5)
    assert (c, COLLISION) in got and (c - 5, PRE_COLLISION) in got


def test_interrupted_collection_redoes_the_half_written_scenario(tmp_path, monkeypatch):
    cfg = small_collection(tmp_path / "hw", episodes_per_type=2)
    collect(cfg, progress=False)
    s = read_scenarios(cfg.out)
    # simulate a kill between moving the frames and the meta file of episode 1
    meta = next((tmp_path / "hw").glob("merge_*/meta/merge_ep00001.txt"))
    meta.unlink()
    assert collect(cfg, progress=False)["new_episodes"] == 1
    again = read_scenarios(cfg.out)
    assert len(again.frames) == len(s.frames) and again.content_hash() == s.content_hash()


def test_changed_settings_are_refused(tmp_path):
    cfg = small_collection(tmp_path / "hw")
    collect(cfg, progress=False)
    cfg.view_size = 32
    with pytest.raises(ValueError, match="other settings"):
        collect(cfg, progress=False)


def test_bicycle_lateral_acceleration_and_its_steering_limit_by_hand():
    from lit_safety.data.simulator import lateral_acceleration, steering_limit

    # v = 10 m/s, 8 m/s², L = 5 m: sin β = 8·5 / (2·100) = 0.2, tan β = 0.2 / √0.96, and
    # δ = atan(2 tan β) = atan(0.408248...) = 0.387597 rad
    delta = steering_limit(10.0, 8.0)
    assert delta == pytest.approx(np.arctan(0.4 / np.sqrt(0.96)), abs=1e-12)
    assert delta == pytest.approx(0.387597, abs=1e-6)
    assert lateral_acceleration(10.0, delta) == pytest.approx(8.0, abs=1e-12)
    assert lateral_acceleration(10.0, -delta) == pytest.approx(8.0, abs=1e-12)  # |v ψ̇|
    # small angles: v² tan(δ) / L
    assert lateral_acceleration(20.0, 1e-4) == pytest.approx(400 * 1e-4 / 5, rel=1e-6)
    assert steering_limit(1.0, 8.0) == pytest.approx(np.pi / 2)  # 8·5/2 > 1: nothing reaches it
    assert steering_limit(0.0, 8.0) == pytest.approx(np.pi / 2)


def _lateral_of_collection(tmp_path, limit):
    from lit_safety.data.objects import frames_objects
    from lit_safety.data.simulator import lateral_acceleration

    cfg = CollectConfig(
        out=str(tmp_path / f"hw-{limit}"),
        scenario_types=["roundabout", "highway"],
        episodes_per_type=2,
        seconds=4.0,
        view_size=16,
        workers=1,
        labels="rule",
        max_lateral_accel=limit,
    )
    collect(cfg, progress=False)
    s = read_scenarios(cfg.out)
    speed = frames_objects(s, k=0)[:, 0] * 20.0
    return lateral_acceleration(speed, s.frames.u1.to_numpy()), cfg


def test_a_tyre_limited_driver_never_steers_past_its_limit(tmp_path):
    """The same episodes (same seeds): without a limit the aggressive, exploring driver asks
    more than 4 m/s² somewhere; with ``max_lateral_accel: 4`` never (to the label files'
    5 decimals)."""
    free, _ = _lateral_of_collection(tmp_path, None)
    limited, cfg = _lateral_of_collection(tmp_path, 4.0)
    assert free.max() > 6.0
    assert limited.max() <= 4.0 + 1e-2
    assert cfg.settings()["max_lateral_accel"] == 4.0
    assert "max_lateral_accel" not in CollectConfig(out="x").settings()  # old datasets' hash
    from lit_safety.data.collect_config import replay_settings

    assert replay_settings(cfg.out)["max_lateral_accel"] == 4.0
    with pytest.raises(Exception, match="max_lateral_accel"):
        CollectConfig(out=str(tmp_path / "bad"), max_lateral_accel=0.0).check()


def test_a_close_follower_rear_ends_an_ego_that_brakes_hard_but_not_one_that_brakes_gently(
    monkeypatch,
):
    """An ego at 25 m/s alone on the highway, a follower 3 m behind (reaction 1.2 s): holding
    -5 m/s² for the counterfactual's second gets it hit from behind; -2 m/s² and keeping the
    speed do not. Without the follower, -5 m/s² is safe: the follower made braking a decision.
    Followers come from their own stream: the scene ahead is the one without them."""
    import lit_safety.data.followers as followers
    from lit_safety.data.simulator import Counterfactual, rollout

    monkeypatch.setattr(followers, "GAP_M", (3.0, 3.0))
    cf, outcomes = Counterfactual(), {}
    for n in (0, 1):
        env = CollectConfig(out="unused", vehicles=0, followers=n).start("highway", 0)
        e = env.unwrapped
        behind = [v for v in e.road.vehicles if v is not e.vehicle]
        assert len(behind) == n and all(isinstance(v, followers.Follower) for v in behind)
        if n:
            lane = e.road.network.get_lane(e.vehicle.lane_index)
            gap = lane.local_coordinates(e.vehicle.position)[0]
            gap -= lane.local_coordinates(behind[0].position)[0] + behind[0].LENGTH
            assert gap == pytest.approx(3.0) and behind[0].speed == e.vehicle.speed
        outcomes[n] = {u: rollout(env, u, cf) for u in ((-5.0, 0.0), (-2.0, 0.0), (0.0, 0.0))}
        env.close()
    assert outcomes[0] == {(-5.0, 0.0): None, (-2.0, 0.0): None, (0.0, 0.0): None}
    assert outcomes[1] == {(-5.0, 0.0): "collision", (-2.0, 0.0): None, (0.0, 0.0): None}


def test_a_follower_carries_out_each_acceleration_its_reaction_time_late(tmp_path):
    import json

    import lit_safety.data.followers as followers

    env = CollectConfig(out="unused", vehicles=0, followers=1).start("highway", 0)
    e = env.unwrapped
    f = next(v for v in e.road.vehicles if isinstance(v, followers.Follower))
    delay = round(followers.Follower.REACTION_S * e.config["simulation_frequency"])
    decided, applied = [], []
    for _ in range(delay + 5):
        f.act()
        applied.append(f.action["acceleration"])
        decided.append(f.pending[-1])
    env.close()
    assert applied[:delay] == [0.0] * delay  # its speed held until it reacts
    assert applied[delay:] == decided[:5]  # then what it decided, a reaction time late
    assert CollectConfig(out="x").settings().get("followers") is None  # old datasets' hash
    made = CollectConfig(out="x", followers=2).settings()
    assert (
        made["followers"] == 2 and made["follower"]["reaction_s"] == followers.Follower.REACTION_S
    )
    (tmp_path / "dataset.json").write_text(json.dumps({"settings": made}))
    assert CollectConfig.of_dataset(tmp_path).followers == 2  # the closed loop replays them
    with pytest.raises(Exception, match="followers"):
        CollectConfig(out="x", followers=-1).check()


def test_label_mix_by_hand():
    from lit_safety.data.label_mix import label_mix

    # 4 frames: safe, unsafe by collision, unsafe off the road, unsafe by collision
    table = label_mix(
        action_safe=[True, False, False, False],
        failure=["", "collision", "off_road", "collision"],
        acceleration=[-4.0, 1.0, 1.0, 3.0],
        lateral=[1.0, 2.0, 9.0, 20.0],
    )
    everything = table.iloc[0]
    assert (everything.frames, everything["unsafe actions %"]) == (4, 75.0)
    assert (everything["collision %"], everything["off_road %"]) == (50.0, 25.0)
    by_bin = table.set_index(["group", "bin"])
    low = by_bin.loc[("lateral acceleration asked [m/s²]", "[0, 4]")]
    assert (low.frames, low["unsafe actions %"], low["collision %"]) == (2, 50.0, 50.0)
    high = by_bin.loc[("lateral acceleration asked [m/s²]", "(16, inf]")]
    assert (high.frames, high["unsafe actions %"]) == (1, 100.0)
    middle = by_bin.loc[("acceleration [m/s²]", "(0, 2]")]
    assert (middle.frames, middle["collision %"], middle["off_road %"]) == (2, 50.0, 50.0)
    empty = by_bin.loc[("lateral acceleration asked [m/s²]", "(4, 8]")]
    assert empty.frames == 0 and np.isnan(empty["unsafe actions %"])


def test_a_tyre_limited_driver_slows_for_a_curve_by_hand():
    """Where the road's steering asks 32 m/s² at 20 m/s, a driver held to 8 m/s² aims at the
    speed where it asks 8: 20·√(8/32) = 10 m/s, reached in a second (-10 m/s²)."""
    from types import SimpleNamespace

    from lit_safety.data.simulator import steering_limit

    style = driver_mod.DriverStyle(False, 1.0, 1.5, 5.0, 0, 0.0, 0.0)
    driver = driver_mod.ReferenceDriver(style, np.random.default_rng(0), 0.2, max_lateral_accel=8.0)
    car = SimpleNamespace(speed=20.0, LENGTH=5.0)
    assert driver._curve_speed(car, steering_limit(20.0, 32.0)) == pytest.approx(-10.0, abs=1e-9)
    assert driver._curve_speed(car, steering_limit(20.0, 7.9)) == np.inf


def test_growing_the_training_episodes_keeps_every_val_and_test_scenario(tmp_path):
    from lit_safety.data.highway import split_of, write_split_files

    splits = [split_of(e, 10, train=5, val=2) for e in range(10)]
    assert splits == ["test"] * 3 + ["val"] * 2 + ["train"] * 5
    grown = [split_of(e, 13, train=8, val=2) for e in range(13)]
    assert grown[:5] == splits[:5] and grown[5:] == ["train"] * 8
    # fewer episodes than train + val: train first, then val, test gets none
    assert [split_of(e, 6, train=5, val=2) for e in range(6)] == ["val"] + ["train"] * 5
    assert {split_of(e, 3, train=5, val=2) for e in range(3)} == {"train"}

    def lists(types, train):
        for stype, total in types.items():
            for e in range(total):
                meta = tmp_path / f"{stype}_normal" / "meta" / f"{stype}_ep{e:05d}.txt"
                meta.parent.mkdir(parents=True, exist_ok=True)
                meta.write_text("clear noon -1 -1 10\n")
        counts = write_split_files(tmp_path, train=train, val=2)
        return counts, {
            s: set((tmp_path / f"{s}.txt").read_text().split("\n")) for s in ("val", "test")
        }

    # each type by its own episodes: a type of 3 is all train, one of 10 splits 3 / 2 / 5
    counts, before = lists({"merge": 10, "two-way": 3}, train=5)
    assert counts == {"train": 8, "val": 2, "test": 3}
    assert "merge_normal merge_ep00000" in before["test"]
    counts, after = lists({"merge": 13}, train=8)  # grown by 3 training episodes
    assert counts == {"train": 8 + 3, "val": 2, "test": 3} and after == before


def test_a_collection_grown_by_training_episodes_collects_only_those(tmp_path):
    cfg = small_collection(
        tmp_path / "hw", episodes_per_type=3, train_episodes=1, val_episodes=1, seconds=0.6
    )
    collect(cfg, progress=False)
    lists = {s: (tmp_path / "hw" / f"{s}.txt").read_text() for s in ("train", "val", "test")}
    assert "merge_ep00000" in lists["test"] and "merge_ep00001" in lists["val"]
    cfg.episodes_per_type, cfg.train_episodes = 4, 2
    assert collect(cfg, progress=False)["new_episodes"] == 1
    grown = {s: (tmp_path / "hw" / f"{s}.txt").read_text() for s in ("train", "val", "test")}
    assert grown["val"] == lists["val"] and grown["test"] == lists["test"]
    assert len(grown["train"].splitlines()) == 2 and "merge_ep00003" in grown["train"]
