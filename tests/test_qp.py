import numpy as np
import pytest

from lit_safety.filter.qp import brute_force, closed_form, solve

LO, HI = np.array([-5.0, -0.8]), np.array([5.0, 0.8])


def random_instances(n, k, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        u_ref = rng.uniform(-7, 7, 2) * [1, 0.2]
        A = rng.normal(size=(k, 2))
        b = rng.normal(size=k) * 2
        yield u_ref, A, b


def test_closed_form_matches_brute_force_on_random_halfspaces():
    cases = list(random_instances(2000, 1, 0))
    u_ref = np.stack([c[0] for c in cases])
    A = np.stack([c[1][0] for c in cases])
    b = np.array([c[2][0] for c in cases])
    u, status = closed_form(u_ref, A, b, LO, HI)
    infeasible = 0
    for i, (ur, a, bb) in enumerate(cases):
        ref = brute_force(ur, a, bb, LO, HI)
        if ref is None:
            infeasible += 1
            assert status[i] == 1
        else:
            assert status[i] == 0
            np.testing.assert_allclose(u[i], ref, atol=1e-6)
    assert infeasible > 0  # the instances include infeasible ones


@pytest.mark.parametrize("solver", ["daqp", "proxqp"])
@pytest.mark.parametrize("k", [1, 3])
def test_solvers_match_brute_force(solver, k):
    wrong = 0
    for u_ref, A, b in random_instances(300, k, k):
        ref = brute_force(u_ref, A, b, LO, HI)
        r = solve(u_ref, A, b, LO, HI, solver=solver)
        if ref is None:
            assert r.status == "infeasible"
            continue
        assert r.status in ("optimal", "unconstrained")
        wrong += not np.allclose(r.u, ref, atol=1e-6)
    assert wrong == 0


def test_safe_reference_is_left_unchanged():
    r = solve(np.array([1.0, 0.1]), np.array([[1.0, 0.0]]), np.array([0.5]), LO, HI)
    assert r.status == "unconstrained" and np.array_equal(r.u, [1.0, 0.1])


def test_output_satisfies_every_constraint_it_used():
    for u_ref, A, b in random_instances(200, 3, 7):
        r = solve(u_ref, A, b, LO, HI)
        if r.status != "infeasible":
            assert (
                np.all(A @ r.u + b >= -1e-6)
                and np.all(r.u >= LO - 1e-9)
                and np.all(r.u <= HI + 1e-9)
            )


def test_infeasible_problem_returns_the_documented_fallback():
    # a·u + b >= 0 needs u0 >= 10, outside the box; the reference steers 0.3
    A, b = np.array([[1.0, -0.5]]), np.array([-10.0])
    u_ref = np.array([1.0, 0.3])
    expected = {
        "brake": [LO[0], 0.3],  # full braking, the reference steering kept
        "keep-steering": [HI[0], 0.3],  # the acceleration bound the constraint pulls towards
        "corner": [HI[0], LO[1]],  # the box point that best satisfies it
    }
    for policy, want in expected.items():
        for solver in ("closed-form", "daqp", "brute-force"):
            r = solve(u_ref, A, b, LO, HI, solver=solver, fallback_policy=policy)
            assert r.status == "infeasible"
            np.testing.assert_array_equal(r.u, want)
    # the default is braking
    np.testing.assert_array_equal(solve(u_ref, A, b, LO, HI).u, expected["brake"])
    with pytest.raises(ValueError, match="fallback"):
        solve(u_ref, A, b, LO, HI, fallback_policy="swerve")


def test_hand_computed_projection():
    # u_ref = (0, 0), constraint u0 + u1 - 1 >= 0: projection (0.5, 0.5), inside the box
    r = solve(np.zeros(2), np.array([[1.0, 1.0]]), np.array([-1.0]), np.array([-5, -5.0]), np.array([5, 5.0]),
              solver="closed-form")  # fmt: skip
    np.testing.assert_allclose(r.u, [0.5, 0.5])
    # with u1 <= 0.2 the segment end (0.8, 0.2) is nearest
    r = solve(np.zeros(2), np.array([[1.0, 1.0]]), np.array([-1.0]), np.array([-5, -5.0]), np.array([5, 0.2]),
              solver="closed-form")  # fmt: skip
    np.testing.assert_allclose(r.u, [0.8, 0.2])
