"""Control-matched frames: on them a control-only learner is at chance, a scene-aware one is not."""

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier

from lit_safety.data.matching import cached_matched_frames, control_history, matched_frames
from lit_safety.stats import balanced_accuracy


def scenes(n_scenarios=120, frames=20, seed=0):
    """unsafe iff u0 + z > 1: hard acceleration is unsafe more often, but the scene z decides."""
    rng = np.random.default_rng(seed)
    n = n_scenarios * frames
    scenario = np.repeat([f"s{i:03d}" for i in range(n_scenarios)], frames)
    u = rng.normal(size=(n, 2))
    z = rng.normal(size=n)
    unsafe = u[:, 0] + z > 1.0
    split = np.array(["train", "val", "test"], dtype=object)[np.arange(n_scenarios) % 3].repeat(
        frames
    )
    return u, z, scenario, split, unsafe


def fit_and_score(x, unsafe, train, test):
    model = HistGradientBoostingClassifier(max_iter=100, random_state=0).fit(
        x[train], unsafe[train]
    )
    return balanced_accuracy(~model.predict(x[test]), ~unsafe[test])


def test_a_control_only_learner_is_at_chance_on_the_matched_frames():
    u, z, scenario, split, unsafe = scenes()
    keep = matched_frames(u, scenario, split, unsafe)
    h = control_history(u, scenario, 5)
    train, test = (split == "train"), (split == "test")
    assert fit_and_score(h, unsafe, train, test) > 0.65  # on every frame the controls tell a lot
    assert abs(fit_and_score(h, unsafe, train & keep, test & keep) - 0.5) < 0.06
    scene = np.c_[u, z]
    assert fit_and_score(scene, unsafe, train & keep, test & keep) > 0.8  # the scene still decides


def test_each_split_keeps_as_many_safe_as_unsafe_frames_and_is_deterministic(tmp_path):
    u, _, scenario, split, unsafe = scenes(60, seed=1)
    keep = matched_frames(u, scenario, split, unsafe)
    for name in ("train", "val", "test"):
        rows = keep & (split == name)
        assert rows.sum() > 50 and unsafe[rows].sum() == (~unsafe[rows]).sum()
    again = cached_matched_frames(tmp_path, u, scenario, split, unsafe)
    np.testing.assert_array_equal(again, keep)
    assert len(list(tmp_path.glob("matched-*.npy"))) == 1
    np.testing.assert_array_equal(cached_matched_frames(tmp_path, u, scenario, split, unsafe), keep)


def test_a_split_with_one_class_keeps_every_frame():
    u, _, scenario, split, unsafe = scenes(60, seed=2)
    unsafe = unsafe & (split != "val")
    keep = matched_frames(u, scenario, split, unsafe)
    assert keep[split == "val"].all()


def test_a_split_grown_by_training_scenarios_keeps_most_of_its_test_frames():
    # 120 scenarios, then 30 more training ones: the propensity model is refitted, and a test
    # frame leaves only if its stratum moved (a random stream redrew a third of them: 0.66)
    u, _, scenario, split, unsafe = scenes(150, seed=3)
    n = 120 * 20
    before = matched_frames(u[:n], scenario[:n], split[:n], unsafe[:n])
    grown = split.copy()
    grown[n:] = "train"
    after = matched_frames(u, scenario, grown, unsafe)[:n]
    test = split[:n] == "test"
    assert (before & after & test).sum() / (before & test).sum() > 0.8
