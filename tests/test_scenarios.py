import shutil

import numpy as np
import pytest

from lit_safety.data.labels import COLLISION, NORMAL, PRE_COLLISION, DataError, segments_from_flags
from lit_safety.data.scenarios import DEEPACCIDENT_CAMERAS, read_scenarios, town_of


def test_town_is_the_scenario_prefix():
    assert town_of("Town04_type001_subtype0002_scenario00021") == "Town04"


def test_rule_on_hand_made_flags():
    # collision at frame 12 of 20: pre-collision 7..11, collision 12..16, normal 2..6 tiled
    # backwards
    flags = np.array([0] * 12 + [1] * 8)
    assert segments_from_flags(flags, 5) == [(2, NORMAL), (7, PRE_COLLISION), (12, COLLISION)]
    # no collision: tiled from the start, a short tail dropped
    assert segments_from_flags(np.zeros(12), 5) == [(0, NORMAL), (5, NORMAL)]
    # too early for a pre-collision window; too late for a full collision window
    assert segments_from_flags(np.array([0, 0, 0] + [1] * 7), 5) == [(3, COLLISION)]
    assert segments_from_flags(np.array([0] * 18 + [1] * 2), 5) == [
        (3, NORMAL),
        (8, NORMAL),
        (13, PRE_COLLISION),
    ]


def test_revised_lists_are_used_as_they_are(fake_root):
    root, spec = fake_root
    s = read_scenarios(root, labels="revised")
    assert s.cameras == DEEPACCIDENT_CAMERAS
    assert len(s.frames) == 6 * spec.frames
    assert len(s.segments) == 3 * (3 + 4)
    counts = s.segments.groupby(["town", "label"]).size().unstack()
    assert counts[NORMAL].tolist() == [5, 5, 5]
    assert counts[COLLISION].tolist() == [1, 1, 1]
    assert counts[PRE_COLLISION].tolist() == [1, 1, 1]
    assert set(s.segments.split) == {"train", "val", "test"}
    assert (s.segments.groupby("town").split.nunique() == 1).all()
    # the pre-collision segment starts 5 frames before the collision
    pre = s.segments[s.segments.label == PRE_COLLISION].iloc[0]
    assert s.frames.frame[pre["first"]] == spec.collision_frame - 5
    # controls are the first label line: vx = frame / 10, vy = town number
    u = s.controls()
    np.testing.assert_allclose(u[:, 0], s.frames.frame / 10, rtol=1e-6)
    np.testing.assert_allclose(u[:, 1], s.frames.town.str[-1].astype(int))


def test_rule_labels_from_collision_flags(fake_root):
    root, spec = fake_root
    for p in root.glob("*_revised.txt"):
        p.unlink()
    s = read_scenarios(root)  # auto falls back to the rule
    acc = s.segments[s.segments.scenario.str.endswith("scenario00000")]
    starts = [(int(s.frames.frame[r["first"]]), int(r["label"])) for _, r in acc.iterrows()]
    assert sorted(set(starts)) == [(2, NORMAL), (7, PRE_COLLISION), (12, COLLISION)]
    assert len(s.segments) == 3 * (3 + 4)


def test_cameras_can_be_chosen(fake_root):
    root, _ = fake_root
    s = read_scenarios(root, cameras=["Camera_Front", "Camera_Back"])
    assert s.cameras == ("Camera_Front", "Camera_Back")
    assert s.load_image(0, "Camera_Front").size == (32, 18)


def test_missing_camera_folder(fake_root):
    root, _ = fake_root
    stype = next(root.glob("*_accident"))
    shutil.rmtree(stype / "ego_vehicle" / "Camera_BackLeft")
    with pytest.raises(DataError, match="Camera_BackLeft.*camera folder is missing"):
        read_scenarios(root)


def test_missing_frame_image(fake_root):
    root, _ = fake_root
    img = next(root.glob("*/ego_vehicle/Camera_Front/*/*_007.jpg"))
    img.unlink()
    with pytest.raises(DataError, match=f"{img.name}: frame image is missing"):
        read_scenarios(root)


def test_malformed_label_line(fake_root):
    root, _ = fake_root
    label = next(root.glob("*/ego_vehicle/label/*/*_003.txt"))
    label.write_text("0.5 fast\ncar 1 2 3\n")
    with pytest.raises(DataError, match=f"{label.name}: line 1 must be the ego control"):
        read_scenarios(root)


def test_revised_list_pointing_at_missing_frames(fake_root):
    root, _ = fake_root
    with open(root / "train_revised.txt", "a") as fh:
        name = next(root.glob("*/ego_vehicle/label/Town01*")).name
        fh.write(f"type001_subtype0001_accident ego_vehicle {name} 40 44 0\n")
    with pytest.raises(DataError, match="train_revised.txt:.*frame 40 .* does not exist"):
        read_scenarios(root, labels="revised")


def test_revised_list_with_bad_columns(fake_root):
    root, _ = fake_root
    with open(root / "val_revised.txt", "a") as fh:
        fh.write("type001 ego_vehicle only_four\n")
    with pytest.raises(DataError, match="val_revised.txt:.*expected 6 columns"):
        read_scenarios(root, labels="revised")


def test_corrupt_jpeg_names_the_file(fake_root):
    root, _ = fake_root
    s = read_scenarios(root)
    path = s.image_path(3, "Camera_Front")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match=f"{path.name}: corrupt or truncated"):
        s.load_image(3, "Camera_Front")


def test_content_hash_tracks_frames(fake_root):
    root, _ = fake_root
    h = read_scenarios(root).content_hash()
    assert read_scenarios(root).content_hash() == h
    img = next(root.glob("*/ego_vehicle/Camera_Front/*/*_002.jpg"))
    img.write_bytes(img.read_bytes() + b"\0" * 10)
    assert read_scenarios(root).content_hash() != h


def test_object_lines_make_a_ground_truth_store(fake_root, tmp_path):
    from lit_safety.data.datamodule import SafetyDataModule
    from lit_safety.data.objects import build_object_store

    root, _ = fake_root
    s = read_scenarios(root)
    store = build_object_store(s, tmp_path)
    arr = store.load().float()
    assert arr.shape == (len(s.frames), 1, 41)
    # frame 10: ego speed 1.0 / 20; the one object at (4.0, 0.5) moving at (1, 0)
    row = int(s.frames.index[s.frames.frame == 10][0])
    expected = [1.0 / 20, 4.0 / 50, 0.5 / 50, 1.0 / 20, 0.0, 1.0]
    np.testing.assert_allclose(arr[row, 0, :6].numpy(), expected, atol=1e-3)
    assert (arr[:, 0, 6:] == 0).all()  # no further objects
    dm = SafetyDataModule(str(root), ["objects"], str(tmp_path))
    dm.setup()
    assert dm.camera_counts == {"objects": 1} and dm.embed_dims == {"objects": 41}


def test_content_hash_sees_an_image_changed_in_place_at_the_same_size(fake_root):
    root, _ = fake_root
    h = read_scenarios(root).content_hash()
    assert (root / ".image_digests.json").exists()  # digests cached by size and mtime
    img = next(root.glob("*/ego_vehicle/Camera_Front/*/*_002.jpg"))
    data = bytearray(img.read_bytes())
    data[-3] ^= 0xFF  # one byte flipped: same size
    img.write_bytes(bytes(data))
    assert img.stat().st_size == len(data)
    assert read_scenarios(root).content_hash() != h


def test_strided_training_windows_by_hand():
    """Two scenarios of 7 and 5 frames tiled by 5: stride 1 gives a window at every frame that
    has 4 after it (3 + 1), stride 2 every other one; labels summarised as the tiling does."""
    import pandas as pd

    from lit_safety.data.segments import strided_segments

    scenario = np.array(["a"] * 7 + ["b"] * 5)
    state_safe = np.ones(12, bool)
    action_safe = np.ones(12, bool)
    action_safe[5] = False  # a's sixth frame: an unsafe action
    state_safe[11] = False  # b's last frame: a crash
    tiled = pd.DataFrame(
        {
            "scenario": ["a", "b"],
            "town": ["t1", "t2"],
            "split": ["train"] * 2,
            "first": [0, 7],
            "label": [0, 1],
        },
        index=[10, 11],
    )
    dense = strided_segments(tiled, scenario, (state_safe, action_safe), 5, 1)
    assert dense["first"].tolist() == [0, 1, 2, 7]
    # the window at 2 scores actions 2..5: frame 5 is unsafe; the one at 1 stops at frame 4
    assert dense.label.tolist() == [0, 0, 2, 1]
    assert dense.town.tolist() == ["t1", "t1", "t1", "t2"] and dense.index.tolist() == [
        12,
        13,
        14,
        15,
    ]
    assert strided_segments(tiled, scenario, (state_safe, action_safe), 5, 2)["first"].tolist() == [
        0,
        2,
        7,
    ]


def _split_lines(root, split):
    return (root / f"{split}.txt").read_text().splitlines()


def test_a_scenario_in_two_split_lists_is_a_leak_and_refused(fake_root):
    root, _ = fake_root
    leaked = _split_lines(root, "train")[0]
    (root / "test.txt").write_text("\n".join([*_split_lines(root, "test"), leaked]) + "\n")
    with pytest.raises(
        DataError, match=r"test.txt:\d+: scenario .* is already listed at train.txt:1"
    ):
        read_scenarios(root)


def test_a_split_list_naming_a_scenario_that_does_not_exist_is_refused(fake_root):
    root, _ = fake_root
    ghost = "type001_subtype0001_accident Town09_type001_subtype0001_scenario09999"
    (root / "val.txt").write_text("\n".join([*_split_lines(root, "val"), ghost]) + "\n")
    with pytest.raises(DataError, match="does not have: Town09_type001_subtype0001_scenario09999"):
        read_scenarios(root)


def test_a_scenario_missing_from_the_split_lists_is_an_error_not_a_redraw(fake_root):
    root, _ = fake_root
    lines = _split_lines(root, "train")
    dropped = lines[0].split()[1]
    (root / "train.txt").write_text("\n".join(lines[1:]) + "\n")
    with pytest.raises(DataError, match=f"in no split list .*{dropped}"):
        read_scenarios(root)


def test_reads_inside_shared_reads_are_one_read_and_outside_each_reads_afresh(fake_root):
    from lit_safety.data.scenarios import shared_reads

    root, _ = fake_root
    with shared_reads():
        first = read_scenarios(root)
        assert read_scenarios(str(root / ".")) is first  # the same dataset, however named
        other = read_scenarios(root, cameras=["Camera_Front"])
        assert other is not first and other.cameras == ("Camera_Front",)
        with shared_reads():  # nested: still the outer scope's reads
            assert read_scenarios(root) is first
        assert read_scenarios(root) is first
    again = read_scenarios(root)  # the scope is over: a fresh read sees the files as they are
    assert again is not first and again.frames.equals(first.frames)
