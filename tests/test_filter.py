import numpy as np
import pytest

from lit_safety.aggregators import create_aggregator
from lit_safety.aggregators.base import unsafe_votes
from lit_safety.filter.qp import solve
from lit_safety.filter.safety_filter import SafetyFilter
from tests.conftest import BOUNDS, constraints


def test_unsafe_votes_by_hand():
    assert unsafe_votes(np.array([1.0, -1.0, -2.0])).tolist() == [1, 2]
    assert unsafe_votes(np.array([1.0, 1.0, -2.0])) is None
    assert unsafe_votes(np.array([1.0, -1.0])).tolist() == [1]  # a tie is unsafe


def test_average_leaves_a_safe_reference_unchanged_and_corrects_an_unsafe_one():
    f = SafetyFilter([None, None], BOUNDS, "average")
    a, b = constraints([1.0, 0.5], 1)
    r = f.filter(a, b, np.zeros((1, 2)))
    assert not r.intervened[0] and np.array_equal(r.u, np.zeros((1, 2)))
    a, b = constraints([-1.0, -3.0], 1)  # average u0 - 2 >= 0
    r = f.filter(a, b, np.zeros((1, 2)))
    assert r.intervened[0] and r.status == ["optimal"]
    np.testing.assert_allclose(r.u, [[2.0, 0.0]])


def test_majority_uses_the_constraints_of_the_members_that_voted_unsafe():
    f = SafetyFilter([None] * 3, BOUNDS, "majority")
    a, b = constraints([1.0, -1.0, -2.5])
    r = f.filter(a, b, np.zeros((1, 2)))
    assert r.constraints[0].tolist() == [1, 2]
    np.testing.assert_allclose(
        r.u, [[2.5, 0.0]]
    )  # both used constraints hold: u0 >= 1 and u0 >= 2.5
    a, b = constraints([1.0, 2.0, -2.5])
    r = f.filter(a, b, np.zeros((1, 2)))
    assert not r.intervened[0] and r.constraints[0].tolist() == []


def test_a_vote_that_calls_u_ref_safe_keeps_it_as_the_empty_qp_would():
    # no rows: u_ref where it is in the box (the kept path, no solve), the box's projection
    # where it is not (the solve); both as ``solve`` with zero rows answers them
    f = SafetyFilter([None] * 3, BOUNDS, "majority", metric="euclidean")
    a, b = np.zeros((3, 1, 2)), np.array([[1.0], [2.0], [-2.5]])  # 2 of 3 call any u_ref safe
    lo, hi = (np.asarray(x, float) for x in BOUNDS)
    rng = np.random.default_rng(0)
    for u_ref in rng.uniform(2 * lo, 2 * hi, (200, 2)):
        r = f.filter(a, b, u_ref[None])
        want = solve(u_ref, np.zeros((0, 2)), np.zeros(0), lo, hi)
        assert r.status == [want.status] and r.active[0].shape == (0,)
        np.testing.assert_array_equal(r.u[0], want.u)
        inside = bool((lo <= u_ref).all() and (u_ref <= hi).all())
        assert r.intervened[0] == (not inside)
        if inside:
            assert r.seconds[0] == 0.0  # no solve was run
            np.testing.assert_array_equal(r.u[0], u_ref)


def steering_bands(*half_widths):
    """Members of two rows each, |u1| <= w: -u1 + w >= 0 and u1 + w >= 0 (a [N, 1, 2, 2])."""
    a = np.array([[[[0.0, -1.0], [0.0, 1.0]]]] * len(half_widths))
    b = np.array([[[w, w]] for w in half_widths])
    return a, b


def test_a_member_of_several_rows_keeps_its_whole_polytope():
    a, b = steering_bands(0.3)
    f = SafetyFilter([None], BOUNDS, "member", metric="box")
    r = f.filter(a, b, np.array([[1.0, 0.5]]))
    assert r.intervened[0] and r.status == ["optimal"]
    np.testing.assert_allclose(r.u, [[1.0, 0.3]], atol=1e-9)  # steering into the band only
    r = f.filter(a, b, np.array([[1.0, -0.5]]))
    np.testing.assert_allclose(r.u, [[1.0, -0.3]], atol=1e-9)  # the other side's row
    assert not f.filter(a, b, np.array([[1.0, 0.1]])).intervened[0]
    # acceleration alone cannot bring the steering into the band: the fallback brakes
    r = SafetyFilter([None], BOUNDS, "member", metric="longitudinal").filter(
        a, b, np.array([[1.0, 0.5]])
    )
    assert r.status == ["infeasible"] and r.u[0, 0] == BOUNDS[0][0]


def test_averaging_members_of_several_rows_is_the_exact_average_of_their_minima():
    # (min(-u1 + 0.3, u1 + 0.3) + min(-u1 + 0.5, u1 + 0.5)) / 2 >= 0 is |u1| <= 0.4: four rows,
    # two of which (one row of each side from each member) are u1 <= 0.4 and u1 >= -0.4
    a, b = steering_bands(0.3, 0.5)
    f = SafetyFilter([None, None], BOUNDS, "average", metric="box")
    sel = f.aggregator.select(a, b, np.array([[1.0, 0.6]]), ["0", "1"])
    assert sel.A.shape == (1, 4, 2) and sel.b.shape == (1, 4)
    np.testing.assert_allclose(sel.A[0, [0, 3]], [[0.0, -1.0], [0.0, 1.0]])
    np.testing.assert_allclose(sel.A[0, [1, 2]], 0.0)  # one row of each side: no constraint
    np.testing.assert_allclose(sel.b[0], [0.4, 0.4, 0.4, 0.4])
    for u_ref, want in (
        ([1.0, 0.6], [1.0, 0.4]),
        ([1.0, -0.6], [1.0, -0.4]),
        ([1.0, 0.2], [1.0, 0.2]),
    ):
        np.testing.assert_allclose(f.filter(a, b, np.array([u_ref])).u, [want], atol=1e-9)
    too_many = np.zeros((13, 1, 2, 2)), np.ones((13, 1, 2))
    with pytest.raises(ValueError, match="2\\^13 rows"):
        SafetyFilter([None] * 13, BOUNDS, "average").filter(*too_many, np.zeros((1, 2)))
    # unanimity takes every row of every member: the narrower band wins
    r = SafetyFilter([None, None], BOUNDS, "unanimous", metric="box").filter(
        a, b, np.array([[1.0, 0.6]])
    )
    np.testing.assert_allclose(r.u, [[1.0, 0.3]], atol=1e-9)
    # a vote counts a member once, by its least row: one of two rejects u1 = 0.4 (a tie: unsafe)
    agg = create_aggregator("majority")
    np.testing.assert_allclose(agg.values(a, b, np.array([[0.0, 0.4]])), [[-0.1], [0.1]])
    r = SafetyFilter([None, None], BOUNDS, "majority", metric="box").filter(
        a, b, np.array([[1.0, 0.4]])
    )
    assert r.constraints[0].tolist() == [0]
    np.testing.assert_allclose(r.u, [[1.0, 0.3]], atol=1e-9)


def test_consensus_selection_on_hand_made_votes():
    cons = create_aggregator(
        "consensus", m1="0", m2="1", m3=["2", "3", "4"], unsafe_acc={"0": 0.6, "1": 0.9}
    )
    f = SafetyFilter([None] * 5, BOUNDS, cons)
    # disagree: M3 (members 2-4) decides; two of them vote unsafe -> their constraints
    a, b = constraints([1.0, -1.0, -2.0, -3.0, 1.0])
    r = f.filter(a, b, np.zeros((1, 2)))
    assert r.constraints[0].tolist() == [2, 3]
    # both unsafe: the one more accurate on unsafe actions (member 1)
    a, b = constraints([-1.0, -4.0, 1.0, 1.0, 1.0])
    r = f.filter(a, b, np.zeros((1, 2)))
    assert r.constraints[0].tolist() == [1]
    np.testing.assert_allclose(r.u, [[4.0, 0.0]])
    # both safe: u_ref kept
    a, b = constraints([1.0, 2.0, -1.0, -1.0, -1.0])
    assert not f.filter(a, b, np.zeros((1, 2))).intervened[0]


def test_batched_filter_matches_one_at_a_time():
    rng = np.random.default_rng(0)
    n, batch = 3, 500
    a, b = rng.normal(size=(n, batch, 2)), rng.normal(size=(n, batch)) * 2
    u_ref = rng.uniform(-6, 6, (batch, 2)) * [1, 0.15]
    r = SafetyFilter([None] * n, BOUNDS, "average", metric="euclidean").filter(a, b, u_ref)
    A, B = a.mean(0), b.mean(0)
    for i in range(0, batch, 25):
        one = solve(u_ref[i], A[i : i + 1], B[i : i + 1], *BOUNDS, solver="brute-force")
        np.testing.assert_allclose(r.u[i], one.u, atol=1e-6)
        if one.status != "infeasible":
            assert (A[i] * r.u[i]).sum() + B[i] >= -1e-6


def test_filter_runs_on_a_member_and_a_window(tmp_path):
    import torch

    from lit_safety.methods import create_method

    torch.manual_seed(0)
    model = create_method("idbf", backbone="syn", embed_dim=8, num_cameras=2)
    batch = {"embeddings": {"syn": torch.randn(4, 5, 2, 8)}, "controls": torch.randn(4, 5, 2)}
    f = SafetyFilter([model], BOUNDS, "member")
    u_ref = np.zeros((4, 2))
    r = f(batch, u_ref)
    a, b = model.constraint(model.encode(batch)[:, -1])
    value = (a.detach().numpy() * r.u).sum(1) + b.detach().numpy()
    ok = np.array([s != "infeasible" for s in r.status])
    assert np.all(value[ok] >= -1e-5)


def test_consensus_names_members_the_filter_lacks():
    cons = create_aggregator("consensus", m1="a", m2="z", m3=["a"])
    a, b = constraints([1.0, -1.0])
    with pytest.raises(KeyError, match=r"\['z'\] are not among the members"):
        SafetyFilter([None, None], BOUNDS, cons, keys=["a", "b"]).filter(a, b, np.zeros((1, 2)))


def test_unknown_solver_or_aggregation_is_named():
    with pytest.raises(ValueError, match="unknown solver 'gurobi'"):
        SafetyFilter([None], BOUNDS, "member", solver="gurobi")
    with pytest.raises(KeyError, match="unknown aggregator 'median'; known: consensus"):
        SafetyFilter([None], BOUNDS, "median")


def test_learned_weights_filter_with_their_own_weights():
    # weights (0.75, 0.25) on u0 - 1 >= 0 and u0 - 5 >= 0: 0.75 (u0 - 1) + 0.25 (u0 - 5) >= 0 -> u0
    # >= 2
    f = SafetyFilter([None, None], BOUNDS, create_aggregator("weighted", weights=[0.75, 0.25]))
    a, b = constraints([-1.0, -5.0])
    np.testing.assert_allclose(f.filter(a, b, np.zeros((1, 2))).u, [[2.0, 0.0]])


@pytest.mark.parametrize("name", ["uniform", "majority", "consensus"])
def test_the_filter_intervenes_exactly_where_the_scoring_calls_u_ref_unsafe(name):
    import torch

    from lit_safety.outputs import Outputs

    rng = np.random.default_rng(1)
    n, batch = 5, 400
    a, b = rng.normal(size=(n, batch, 2)), rng.normal(size=(n, batch))
    u_ref = rng.uniform(-1, 1, (batch, 2)) * [4.0, 0.6]
    keys = [f"m{i}" for i in range(n)]
    kw = {"m1": "m0", "m2": "m1", "m3": keys} if name == "consensus" else {}
    agg = create_aggregator(name, **kw)
    # the scoring view: one segment per state, of one frame, valued at u_ref
    value = torch.tensor((a * u_ref).sum(-1) + b, dtype=torch.float32)[..., None]
    out = Outputs(
        keys,
        torch.ones(n, dtype=torch.bool),
        value,
        torch.tensor(a, dtype=torch.float32)[:, :, None],
        torch.tensor(b, dtype=torch.float32)[..., None],
        value,
        torch.ones(batch, 1, dtype=torch.bool),
        torch.ones(batch, 1, dtype=torch.bool),
        torch.arange(batch),
    )
    unsafe = ~agg.decide(out).action[:, 0].numpy()
    r = SafetyFilter([None] * n, BOUNDS, agg, keys=keys, metric="euclidean").filter(a, b, u_ref)
    assert unsafe.any() and (~unsafe).any()
    np.testing.assert_array_equal(r.intervened, unsafe)


def test_box_metric_corrects_with_the_cheaper_control_in_range_terms():
    # a·u + b >= 0 with a = (1, 5), b = -1, u_ref = 0, box ±5 m/s², ±0.785 rad
    a, b = np.array([[[1.0, 5.0]]]), np.array([[-1.0]])
    bounds = (np.array([-5.0, -0.785]), np.array([5.0, 0.785]))
    raw = SafetyFilter([object()], bounds, "member", metric="euclidean").filter(
        a, b, np.zeros((1, 2))
    )
    np.testing.assert_allclose(raw.u[0], np.array([1.0, 5.0]) / 26, atol=1e-9)  # mostly steering
    # in units of the half-ranges: a_s = (5, 3.925), u_s = a_s / |a_s|², u = u_s * (5, 0.785)
    box = SafetyFilter([object()], bounds, "member").filter(a, b, np.zeros((1, 2)))
    a_s = np.array([5.0, 5 * 0.785])
    np.testing.assert_allclose(box.u[0], a_s / (a_s @ a_s) * [5.0, 0.785], atol=1e-9)
    assert box.u[0, 1] < raw.u[0, 1] and box.u[0, 0] > raw.u[0, 0]
    assert (a[0, 0] * box.u[0]).sum() + b[0, 0] == pytest.approx(0, abs=1e-9)
    with pytest.raises(ValueError, match="metric"):
        SafetyFilter([object()], bounds, "member", metric="manhattan")


def test_longitudinal_metric_keeps_the_steering_and_corrects_the_acceleration():
    # a·u + b >= 0 with a = (1, 5), b = -1 at u_ref = (0, 0.1): u0 + 0.5 - 1 >= 0 -> u0 = 0.5
    f = SafetyFilter([object()], BOUNDS, "member", metric="longitudinal")
    r = f.filter(np.array([[[1.0, 5.0]]]), np.array([[-1.0]]), np.array([[0.0, 0.1]]))
    assert r.status == ["optimal"] and r.intervened[0]
    np.testing.assert_allclose(r.u, [[0.5, 0.1]], atol=1e-9)
    # no acceleration in the box satisfies u0 + 0.5 - 10 >= 0: the fallback brakes, steering kept
    r = f.filter(np.array([[[1.0, 5.0]]]), np.array([[-10.0]]), np.array([[0.0, 0.1]]))
    assert r.status == ["infeasible"]
    np.testing.assert_allclose(r.u, [[BOUNDS[0][0], 0.1]])


def test_a_margin_moves_the_operating_point_of_every_row():
    # a·u + b >= margin with a = (1, 5), b = -1 at u_ref = (0, 0.1): u0 + 0.5 - 1 >= margin
    a, b, u_ref = np.array([[[1.0, 5.0]]]), np.array([[-1.0]]), np.array([[0.0, 0.1]])
    lenient = SafetyFilter([object()], BOUNDS, "member", metric="longitudinal", margin=-0.75)
    r = lenient.filter(a, b, u_ref)  # 0 + 0.5 - 1 = -0.5 >= -0.75: u_ref passes
    assert r.status == ["unconstrained"] and not r.intervened[0]
    np.testing.assert_allclose(r.u, u_ref)
    strict = SafetyFilter([object()], BOUNDS, "member", metric="longitudinal", margin=0.25)
    r = strict.filter(a, b, u_ref)  # u0 - 0.5 >= 0.25 -> u0 = 0.75
    assert r.status == ["optimal"] and r.intervened[0]
    np.testing.assert_allclose(r.u, [[0.75, 0.1]], atol=1e-9)
    # batched (one row per sample, closed form) agrees with the scalar path
    many = strict.filter(np.repeat(a, 20, 1), np.repeat(b, 20, 1), np.repeat(u_ref, 20, 0))
    np.testing.assert_allclose(many.u, np.repeat([[0.75, 0.1]], 20, 0), atol=1e-9)


@pytest.mark.parametrize("copies", [1, 10])  # 2 samples: the scalar QP; 20: the batched one
def test_a_braking_correction_keeps_the_qps_steering_and_brakes_fully(copies):
    # one row on the steering, u1 + 0.1 >= 0: the QP moves u1 to -0.1 and leaves u0
    a = np.zeros((1, 2 * copies, 2))
    a[..., 1] = 1.0
    b = np.full((1, 2 * copies), 0.1)
    u_ref = np.array([[1.0, -0.3], [1.0, 0.2]] * copies)  # unsafe, then safe
    qp = SafetyFilter([None], BOUNDS, "member", metric="box").filter(a, b, u_ref)
    brake = SafetyFilter([None], BOUNDS, "member", metric="box", correction="brake").filter(
        a, b, u_ref
    )
    np.testing.assert_allclose(qp.u, [[1.0, -0.1], [1.0, 0.2]] * copies, atol=1e-9)
    np.testing.assert_allclose(brake.u, [[-5.0, -0.1], [1.0, 0.2]] * copies, atol=1e-9)
    assert brake.intervened.tolist() == qp.intervened.tolist() == [True, False] * copies
    with pytest.raises(ValueError, match="correction must be one of"):
        SafetyFilter([None], BOUNDS, "member", correction="swerve")
