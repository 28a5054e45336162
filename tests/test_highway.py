import numpy as np
import pytest

from lit_safety.data import driver as driver_mod
from lit_safety.data.highway import CAMERAS, CollectConfig, collect, view_grid
from lit_safety.data.labels import COLLISION, PRE_COLLISION, segments_from_flags
from lit_safety.data.scenarios import read_collision_flags, read_scenarios
from lit_safety.data.simulator import IND_TYPES, OOD_TYPES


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
    cfg = CollectConfig(
        out=str(tmp_path / "hw"),
        scenario_types=["merge"],
        episodes_per_type=2,
        seconds=1.0,
        view_size=16,
        workers=1,
    )
    collect(cfg, progress=False)
    s = read_scenarios(cfg.out)
    # simulate a kill between moving the frames and the meta file of episode 1
    meta = next((tmp_path / "hw").glob("merge_*/meta/merge_ep00001.txt"))
    meta.unlink()
    assert collect(cfg, progress=False)["new_episodes"] == 1
    again = read_scenarios(cfg.out)
    assert len(again.frames) == len(s.frames) and again.content_hash() == s.content_hash()


def test_changed_settings_are_refused(tmp_path):
    cfg = CollectConfig(
        out=str(tmp_path / "hw"),
        scenario_types=["merge"],
        episodes_per_type=1,
        seconds=1.0,
        view_size=16,
        workers=1,
    )
    collect(cfg, progress=False)
    cfg.view_size = 32
    with pytest.raises(ValueError, match="other settings"):
        collect(cfg, progress=False)
