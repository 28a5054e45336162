from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from lit_safety.ensembles import baselines
from lit_safety.ensembles.baselines import baseline_outputs, control_history, inputs_digest
from lit_safety.stats import (
    Resamples,
    accuracy_intervals,
    auc,
    balanced_accuracy,
    balanced_draws,
    drawn,
    drawn_many,
    interval,
    mcnemar_p,
    paired_against_mean,
    paired_balanced,
    paired_eir,
    paired_mean,
    sign_flip_p,
    wilson,
)


def test_wilson_interval_matches_hand_computed_values():
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)


def test_mcnemar_exact():
    assert mcnemar_p(0, 6) == pytest.approx(2 * 0.5**6)
    assert mcnemar_p(3, 3) == 1.0
    assert mcnemar_p(0, 0) == 1.0


def test_auc_by_hand():
    # pairs (safe, unsafe): (0.35 > 0.1), (0.35 < 0.4), (0.8 > 0.1), (0.8 > 0.4): 3 of 4
    assert auc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == pytest.approx(0.75)
    assert auc([1, 1, 1, 1], [False, True, False, True]) == pytest.approx(0.5)  # ties count half


@pytest.mark.parametrize("unsafe_share", [0.2, 0.8])  # either class the smaller one
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_auc_is_the_share_of_pairs_ordered_right_with_ties_half(unsafe_share, dtype):
    rng = np.random.default_rng(7)
    safe = rng.random(700) > unsafe_share
    score = np.round(rng.normal(safe * 0.8, 1.0), 1).astype(dtype)  # rounded: many ties
    pos, neg = score[safe][:, None], score[~safe][None, :]
    by_pairs = ((pos > neg).sum() + 0.5 * (pos == neg).sum()) / (pos.size * neg.size)
    assert auc(score, safe) == by_pairs
    scored = np.where(safe, 1, 0).astype(np.int8)
    scored[::3] = -1  # frames left out of the score are left out of the pairs
    keep = scored >= 0
    assert auc(score, scored) == auc(score[keep], safe[keep])


@pytest.mark.parametrize("n", [2, 3, 40, 1999, 2000])
@pytest.mark.parametrize("level", [0.5, 0.9, 0.95, 0.99])
def test_intervals_are_numpys_linear_quantiles_to_the_bit(n, level):
    draws = np.round(np.random.default_rng(n).normal(size=n), 2)  # with ties
    q = (1 - level) / 2
    assert interval(draws, level) == tuple(np.quantile(draws, [q, 1 - q]))


def test_resamples_draw_whole_clusters():
    r = Resamples.draw(np.repeat(["a", "b", "c"], [2, 3, 5]), n=100, seed=1)
    assert r.counts.shape == (100, 3) and (r.counts.sum(1) == 3).all()
    totals = r.totals(np.ones((10, 1)))  # segments per resample: whole scenarios come together
    assert set(np.unique(totals)) <= {
        2 * i + 3 * j + 5 * k for i in range(4) for j in range(4) for k in range(4)
    }


def segments(n_scenarios=50, per=4, frames=2):
    """Labels [S, T]: the first frame of every segment safe, the second unsafe."""
    scen = np.repeat(np.arange(n_scenarios), per)
    safe = np.tile([True, False], (len(scen), frames // 2))
    return scen, safe


def test_paired_difference_with_a_known_answer():
    scen, safe = segments()
    a = safe.copy()  # always right
    b = safe.copy()
    b[scen < 25, 1] = True  # wrong on the unsafe frames of half the scenarios
    r = Resamples.draw(scen, 2000, seed=0)
    c = paired_balanced(r, a, b, safe)
    assert c.delta == pytest.approx(0.25)  # 1.0 - (1.0 + 0.5) / 2
    assert c.ci[0] > 0.15 and c.ci[1] < 0.35 and c.verdict == "holds"
    assert paired_balanced(r, b, a, safe).verdict == "fails"
    same = paired_balanced(r, a, a, safe)
    assert same.delta == 0 and same.ci == (0.0, 0.0) and same.verdict == "not significant"
    assert c.mdd == pytest.approx((1.959964 + 0.841621) * c.se)


def test_clustered_intervals_are_wider_than_iid_when_errors_cluster():
    scen, safe = segments(n_scenarios=40, per=10)
    rng = np.random.default_rng(0)
    bad = rng.random(40) < 0.5  # a scenario is all wrong or all right on its unsafe frames
    d = safe.copy()
    d[bad[scen], 1] = True
    by_scenario = accuracy_intervals(Resamples.draw(scen, 2000, 0), d, safe)["unsafe"]
    by_segment = accuracy_intervals(Resamples.draw(np.arange(len(scen)), 2000, 0), d, safe)[
        "unsafe"
    ]
    assert by_scenario[1] - by_scenario[0] > 2 * (by_segment[1] - by_segment[0])


def test_against_mean_member_and_eir():
    scen, safe = segments()
    good, bad = safe.copy(), safe.copy()
    bad[:, 1] = True  # calls every unsafe frame safe: balanced accuracy 0.5
    r = Resamples.draw(scen, 500, seed=0)
    members = [drawn(r, m, safe) for m in (good, bad)]
    c = paired_against_mean(r, good, safe, members)
    assert c.delta == pytest.approx(1.0 - 0.75)
    # 0-1 EIR: members err on 0 and 1/2 of frames (mean 1/4); the ensemble on none -> EIR 1
    e = paired_eir(r, good, members, safe)
    assert e.delta == pytest.approx(1.0) and e.verdict == "holds"
    assert paired_eir(r, good, [good, bad], safe) == e  # decisions or their Drawn: the same
    # an ensemble as wrong as the bad member: 1/2 against the mean 1/4, EIR (1/4 - 1/2) / (1/4)
    worse = paired_eir(r, bad, [good, bad], safe)
    assert worse.delta == pytest.approx(-1.0) and worse.verdict == "fails"


def test_the_sign_flip_test_is_mcnemars_on_one_pair_of_filters():
    # 10 episodes only A fails, 2 only B fails, 28 both or neither: McNemar's exact two-sided
    # p = 2 (1 + 12 + 66) / 4096 = 0.0386; the sign-flip test of the same differences agrees
    d = np.array([1.0] * 10 + [-1.0] * 2 + [0.0] * 28)
    assert mcnemar_p(10, 2) == pytest.approx(2 * 79 / 4096)
    assert sign_flip_p(d) == pytest.approx(2 * 79 / 4096, abs=0.005)
    assert sign_flip_p(np.zeros(10)) == 1.0
    assert sign_flip_p(np.array([0.5, -0.5] * 20)) == 1.0  # balanced: no evidence either way
    # averaged over replicas the differences are fractions: 6 episodes of -0.5, none positive
    assert sign_flip_p(np.array([-0.5] * 6 + [0.0] * 30)) == pytest.approx(2 / 64, abs=0.006)


def test_paired_failure_rates_over_episodes():
    r = Resamples.draw(np.arange(40), 2000, seed=0)
    a = np.zeros(40, bool)
    b = np.arange(40) < 20
    c = paired_mean(r, a, b)
    assert c.delta == pytest.approx(-0.5) and c.ci[1] < 0


def fake_datamodule(label_of):
    """Three splits of 30 scenarios x 20 frames; labels from a function of (u_t, u_{t-1})."""
    rng = np.random.default_rng(0)
    frames = pd.DataFrame({"scenario": np.repeat([f"s{i}" for i in range(90)], 20)})  # 1800 frames
    u = rng.normal(size=(len(frames), 2)).astype(np.float32)
    prev = np.vstack([[0, 0], u[:-1]])
    prev[np.arange(len(frames)) % 20 == 0] = 0
    safe = label_of(u, prev, rng)
    splits = {}
    for k, name in enumerate(("train", "val", "test")):
        firsts = np.arange(k * 600, (k + 1) * 600, 5)
        rows = torch.tensor(firsts[:, None] + np.arange(5))
        splits[name] = SimpleNamespace(
            rows=rows,
            action_safe=torch.tensor(safe)[rows],
            state_safe=torch.tensor(safe)[rows],
            action_scored=torch.ones(rows.shape, dtype=torch.bool),
            ids=torch.arange(len(firsts)),
        )
    scenarios = SimpleNamespace(frames=frames, controls=lambda: u)
    return SimpleNamespace(scenarios=scenarios, splits=splits, control_dim=2)


def test_control_only_baseline_learns_what_the_controls_say_and_no_more():
    def balanced(out):
        d, s = (out.action[0][:, :-1] >= 0).numpy(), out.action_safe[:, :-1].numpy()
        return (d[s].mean() + (~d[~s]).mean()) / 2

    told = fake_datamodule(
        lambda u, prev, rng: (u[:, 0] + prev[:, 1]) < 0.5
    )  # a function of the controls
    assert balanced(baseline_outputs(told, ["test"])["test"]) > 0.9
    blind = fake_datamodule(lambda u, prev, rng: rng.random(len(u)) < 0.7)  # independent of them
    assert abs(balanced(baseline_outputs(blind, ["test"])["test"]) - 0.5) < 0.06


def test_the_objects_baseline_sees_what_the_controls_cannot():
    """A label set by the car ahead's gap alone: perfect perception learns
    it, the controls do not.
    """
    gap = np.random.default_rng(1).uniform(0, 1, 1800)
    dm = fake_datamodule(lambda u, prev, rng: gap > 0.4)
    objects = np.zeros((1800, 41))
    objects[:, 1] = gap  # the nearest object's x, ego frame, scaled
    dm.scenarios._object_lines = objects  # what _scene_features parses from the label files once

    def balanced(out):
        d, s = (out.action[0] >= 0).numpy(), out.action_safe.numpy()
        return (d[s].mean() + (~d[~s]).mean()) / 2

    assert balanced(baseline_outputs(dm, ["test"], name=baselines.OBJECTS_NAME)["test"]) > 0.95
    assert abs(balanced(baseline_outputs(dm, ["test"])["test"]) - 0.5) < 0.06
    assert inputs_digest(dm, name=baselines.OBJECTS_NAME) != inputs_digest(dm)
    with pytest.raises(ValueError, match="unknown baseline 'nope'"):
        baseline_outputs(dm, ["test"], name="nope")


def test_the_baseline_is_fitted_again_only_when_what_it_learns_from_changes(tmp_path, monkeypatch):
    dm = fake_datamodule(lambda u, prev, rng: (u[:, 0] + prev[:, 1]) < 0.5)
    fits, fit_and_score = [], baselines._fit_and_score

    def counted(*args):
        fits.append(1)
        return fit_and_score(*args)

    monkeypatch.setattr(baselines, "_fit_and_score", counted)
    first = baseline_outputs(dm, ["test"], cache_dir=tmp_path)["test"]
    again = baseline_outputs(dm, ["test"], cache_dir=tmp_path)["test"]
    assert len(fits) == 1 and torch.equal(first.action, again.action)
    assert torch.equal(first.action_scored, again.action_scored)
    relabelled = fake_datamodule(lambda u, prev, rng: u[:, 0] < 0)  # the same controls
    assert inputs_digest(relabelled) != inputs_digest(dm)


def test_control_history_stays_within_a_scenario():
    u = np.arange(8, dtype=float).reshape(4, 2)
    x = control_history(u, np.array(["a", "a", "b", "b"]), 2)
    np.testing.assert_array_equal(x[1], [2, 3, 0, 1, 1, 1])  # u_t, u_{t-1}, present flags
    np.testing.assert_array_equal(x[2], [4, 5, 0, 0, 1, 0])  # first frame of "b": no history


def test_unscored_frames_count_in_no_accuracy():
    # int8 labels: 1 safe, 0 unsafe, -1 not scored (not control-matched)
    decision = np.array([[True, False, True, False]])
    labels = np.array([[1, 0, -1, -1]], dtype=np.int8)
    assert balanced_accuracy(decision, labels) == 1.0
    assert balanced_accuracy(decision, np.array([[1, 0, 0, 1]], dtype=bool)) == 0.5
    assert auc(np.array([[0.9, 0.1, 0.0, 1.0]]), labels) == 1.0


def test_proprioception_finds_an_answer_in_the_speed_that_the_controls_miss(quick_learner):
    """A label set by the ego's speed alone (unsafe above 25 m/s): the learner given the speed
    history finds it; the control-only learner, which lacks it, stays near chance."""
    speed = np.random.default_rng(2).uniform(10, 35, 1800)
    dm = fake_datamodule(lambda u, prev, rng: speed < 25)
    objects = np.zeros((1800, 41))
    objects[:, 0] = speed / 20  # the ego speed, as objects.lines_objects scales it
    dm.scenarios._object_lines = objects
    dm.scenarios.frames["town"] = "highway"
    dm.scenarios.frames["frame"] = np.arange(1800) % 20

    def balanced(out):
        d, s = (out.action[0] >= 0).numpy(), out.action_safe.numpy()
        return (d[s].mean() + (~d[~s]).mean()) / 2

    assert balanced(baseline_outputs(dm, ["test"], name=baselines.PROPRIOCEPTION)["test"]) > 0.95
    assert balanced(baseline_outputs(dm, ["test"], name=baselines.CONTEXT)["test"]) > 0.95
    assert abs(balanced(baseline_outputs(dm, ["test"])["test"]) - 0.5) < 0.06
    np.testing.assert_allclose(
        baselines.speed_history(dm.scenarios)[21], [speed[21], speed[20], 0, 0, 0]
    )


def test_the_probes_read_what_the_embeddings_hold(quick_learner):
    """Synthetic windows whose label lies in the embeddings (and the control in the band): both
    probes, fitted on principal components of the training frames, find it."""
    from lit_safety.data.synthetic import SyntheticDataModule

    dm = SyntheticDataModule(segments=400, cameras=3, dim=16, seed=0, match_controls=False)
    dm.setup()
    dm.scenarios = SimpleNamespace(controls=lambda: dm.splits["train"].controls.numpy())

    def balanced(out):
        d, s = (out.action[0][:, :-1] >= 0).numpy(), out.action_safe[:, :-1].numpy()
        return (d[s].mean() + (~d[~s]).mean()) / 2

    for kind in baselines.PROBES:
        name = baselines.probe_name(kind, "synthetic")
        assert balanced(baseline_outputs(dm, ["test"], name=name)["test"]) > 0.9, name
    assert "principal components" in baselines.describe("linear-probe:synthetic")


def test_resampled_totals_are_float64s_to_the_bit_on_either_path():
    rng = np.random.default_rng(4)
    clusters = rng.integers(0, 300, 2400)
    r = Resamples.draw(clusters, 500, seed=1)
    counts = rng.integers(0, 9, (2400, 4)).astype(float)  # frame counts: the float32 path
    exact = r.counts @ r.per_cluster(counts)
    assert np.array_equal(r.totals(counts), exact) and r._counts32_t is not None
    shares = counts / 7  # not integers: float64 throughout
    assert np.array_equal(r.totals(shares), r.counts @ r.per_cluster(shares))
    big = counts * 2**20  # integers, but their sums pass 2^24: float64 again
    assert np.array_equal(r.totals(big), r.counts @ r.per_cluster(big))


def test_deciders_resampled_together_get_each_ones_own_draws():
    rng = np.random.default_rng(5)
    clusters = rng.integers(0, 40, 600)
    safe = rng.random((600, 4)) > 0.3
    decisions = rng.random((3, 600, 4)) > 0.4
    decisions[1] = safe  # a perfect decider: 1.0 on every resample
    together = drawn_many(Resamples.draw(clusters, 300, 2), decisions, safe, "abc")
    alone = Resamples.draw(clusters, 300, 2)
    for made, d in zip(together, decisions, strict=True):
        expected_point, expected_draws = balanced_draws(alone, d, safe)
        assert made.point == expected_point and np.array_equal(made.draws, expected_draws)
    assert together[1].point == 1.0 and np.all(together[1].draws == 1.0)
