import numpy as np
import pytest

from lit_safety.filter.qp import active_rows, brute_force, closed_form, solve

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


def test_the_2d_paths_fall_back_as_documented_for_any_row_count():
    # u0 >= 10 (outside the box) twice over; the reference steers past the box's 0.8
    A, b = np.array([[1.0, -0.5], [1.0, 0.5]]), np.array([-10.0, -10.0])
    u_ref = np.array([1.0, 1.5])
    expected = {"brake": [LO[0], HI[1]], "keep-steering": [HI[0], HI[1]], "corner": [HI[0], LO[1]]}
    for policy, want in expected.items():
        for solver in ("auto", "exact"):
            r = solve(u_ref, A, b, LO, HI, solver=solver, fallback_policy=policy)
            assert r.status == "infeasible"
            np.testing.assert_array_equal(r.u, want)


def test_hand_computed_projection():
    # u_ref = (0, 0), constraint u0 + u1 - 1 >= 0: projection (0.5, 0.5), inside the box
    r = solve(
        np.zeros(2),
        np.array([[1.0, 1.0]]),
        np.array([-1.0]),
        np.array([-5, -5.0]),
        np.array([5, 5.0]),
        solver="closed-form",
    )
    np.testing.assert_allclose(r.u, [0.5, 0.5])
    # with u1 <= 0.2 the segment end (0.8, 0.2) is nearest
    r = solve(
        np.zeros(2),
        np.array([[1.0, 1.0]]),
        np.array([-1.0]),
        np.array([-5, -5.0]),
        np.array([5, 0.2]),
        solver="closed-form",
    )
    np.testing.assert_allclose(r.u, [0.8, 0.2])


# --- exactness against tests/qp_reference.py (issue: wrong answers at degenerate vertices) ---

from tests.qp_reference import KINDS, disagreements, instances, reference  # noqa: E402


def solved(path, u, A, b, s):
    out = []
    for i in range(len(u)):
        r = solve(u[i], A[i], b[i], LO * s[i], HI * s[i], solver=path)
        out.append(np.full(2, np.nan) if r.status == "infeasible" else r.u)
    return np.array(out)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("path", ["auto", "exact", "daqp", "proxqp", "closed-form"])
def test_every_path_is_exact_over_scales_and_degenerate_cases(kind, path):
    # "auto" is the pure-Python active-set path in 2-D, "exact" the vectorised enumeration
    rng = np.random.default_rng(KINDS.index(kind))
    for k in (1,) if path == "closed-form" else (1, 2, 4, 12, *((30,) if path == "auto" else ())):
        u, A, b, s = instances(150, k, kind, rng)
        ref = np.concatenate(
            [
                reference(u[i : i + 1], A[i : i + 1], b[i : i + 1], LO * s[i], HI * s[i])
                for i in range(len(u))
            ]
        )
        wrong, verdict = disagreements(solved(path, u, A, b, s), ref, s)
        assert (wrong.sum(), verdict.sum()) == (0, 0), (kind, k)


@pytest.mark.parametrize("kind", KINDS)
def test_the_active_set_path_never_needs_the_enumeration(kind, monkeypatch):
    """``project_active`` answers from its own steps: the enumeration it falls back to after
    4 n steps is never reached on the reference's instances, up to 40 rows (the answers are
    checked against the reference above)."""
    from lit_safety.filter import qp, qp_small

    def unreachable(*args):
        raise AssertionError("project_active fell back to the enumeration")

    monkeypatch.setattr(qp_small, "project_rows", unreachable)
    rng = np.random.default_rng(200 + KINDS.index(kind))
    for k in (3, 10, 40):
        u, A, b, s = instances(200, k, kind, rng)
        for i in range(len(u)):
            qp._solve_small_python(u[i], A[i], b[i], LO * s[i], HI * s[i], "brake", 0.0)


def test_the_active_set_path_on_a_hand_computed_polygon():
    # from u_ref = (2, 2) on the box ±1: u0 <= 0.5 and u1 <= 0.25 bind, u0 + u1 >= -3 does not;
    # the answer is their vertex (0.5, 0.25); each added row is the most violated one
    from lit_safety.filter.qp_small import project_active

    rows = [(-1.0, 0.0, 0.5), (0.0, -1.0, 0.25), (2**-0.5, 2**-0.5, 3 * 2**-0.5)]
    rows += [(1.0, 0.0, 1.0), (0.0, 1.0, 1.0), (-1.0, 0.0, 1.0), (0.0, -1.0, 1.0)]
    answer, values = project_active(2.0, 2.0, rows)
    assert answer == pytest.approx((0.5, 0.25), abs=1e-15)
    # each row's value at the answer: the two binding rows at 0, the rest their slack
    assert values == pytest.approx([0, 0, 3.75 * 2**-0.5, 1.5, 1.25, 0.5, 0.75], abs=1e-15)
    assert project_active(0.0, 0.0, rows)[0] == "unconstrained"
    # u0 <= 0.5 and u0 >= 0.75 together admit no point
    assert project_active(2.0, 0.0, [(-1.0, 0.0, 0.5), (1.0, 0.0, -0.75)]) == (None, None)


def test_reference_agrees_with_hand_computed_cases():
    # u0 >= 0.5 from u_ref = 0: (0.5, 0); u0 + u1 >= 1 from 0 on a box of ±1: (0.5, 0.5)
    for A, b, want in (([[1.0, 0.0]], [-0.5], [0.5, 0.0]), ([[1.0, 1.0]], [-1.0], [0.5, 0.5])):
        got = reference(np.zeros((1, 2)), np.array([A]), np.array([b]), -np.ones(2), np.ones(2))
        np.testing.assert_allclose(got[0], want, atol=1e-12)


def test_degenerate_vertex_is_not_called_infeasible():
    # the minimal case: the second row is weak and inactive; the answer is (0.5, 0)
    A, b = np.array([[1.0, 0.0], [1e-5, 1e-5]]), np.array([-0.5, 5e-5])
    for path in ("auto", "daqp", "proxqp", "brute-force"):
        r = solve(np.zeros(2), A, b, -np.ones(2), np.ones(2), solver=path)
        assert r.status == "optimal", path
        np.testing.assert_allclose(r.u, [0.5, 0.0], atol=1e-9)


def test_three_rows_through_the_answer_pass_the_kkt_check():
    # u0 >= 0.5, u1 >= 0 and u0 + u1 >= 0.5 all hold with equality at (0.5, 0)
    A, b = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), np.array([-0.5, 0.0, -0.5])
    for path in ("auto", "daqp", "proxqp"):
        r = solve(np.array([0.0, -0.5]), A, b, -np.ones(2), np.ones(2), solver=path)
        assert r.status == "optimal" and r.active.all(), path
        np.testing.assert_allclose(r.u, [0.5, 0.0], atol=1e-9)


def test_near_cancelling_average_still_constrains_u():
    # two near-opposite members average to a = (1e-9, 0), b = -7e-10: u0 >= 0.7, not u = u_ref
    A, b = np.array([[1e-9, 0.0]]), np.array([-7e-10])
    for path in ("auto", "closed-form", "daqp"):
        r = solve(np.zeros(2), A, b, -np.ones(2), np.ones(2), solver=path)
        assert r.status == "optimal", path
        np.testing.assert_allclose(r.u, [0.7, 0.0], atol=1e-9)
    u, st = closed_form(np.zeros((1, 2)), A, b, -np.ones(2), np.ones(2))
    assert st[0] == 0 and np.allclose(u[0], [0.7, 0.0])


def test_answer_does_not_depend_on_the_problem_scale():
    A, b, u_ref = np.array([[1.0, -2.0], [0.5, 1.0]]), np.array([-1.0, 0.2]), np.array([-3.0, 0.5])
    base = solve(u_ref, A, b, LO, HI).u
    for s in (1e-6, 1e-3, 1e3, 1e6):
        for row_scale in (1e-6, 1e6):
            r = solve(u_ref * s, A * row_scale, b * s * row_scale, LO * s, HI * s)
            np.testing.assert_allclose(r.u / s, base, rtol=1e-7, atol=1e-9)


def test_a_zero_row_is_feasible_iff_its_offset_is_non_negative():
    for b0, status in ((0.0, "unconstrained"), (-1e-12, "infeasible")):
        assert solve(np.zeros(2), np.zeros((1, 2)), np.array([b0]), LO, HI).status == status


def test_one_dimensional_problems_match_the_interval_answer():
    # rows a u + b >= 0 bound u from one side each; the answer is u_ref clipped to the interval
    rng = np.random.default_rng(3)
    for _ in range(300):
        k = int(rng.integers(1, 4))
        a, b, u_ref = rng.normal(size=k), rng.normal(size=k) * 3, rng.normal(size=1) * 4
        lo_, hi_ = -5.0, 5.0
        for ai, bi in zip(a, b, strict=True):
            lo_, hi_ = (max(lo_, -bi / ai), hi_) if ai > 0 else (lo_, min(hi_, -bi / ai))
        for path in ("auto", "daqp"):
            r = solve(u_ref, a[:, None], b, np.array([-5.0]), np.array([5.0]), solver=path)
            if lo_ > hi_:
                assert r.status == "infeasible", path
            else:
                np.testing.assert_allclose(r.u, np.clip(u_ref, lo_, hi_), atol=1e-7)


@pytest.mark.parametrize("kind", KINDS)
def test_the_one_row_scalar_path_agrees_with_the_general_small_path(kind, monkeypatch):
    """One row in 2-D takes ``qp_small.one_row`` (scalars, no arrays); it gives the answer and the
    verdict of the enumeration path on every instance (the reference test above: the truth)."""
    import time

    from lit_safety.filter import qp

    taken = []
    real = qp._solve_one_row
    monkeypatch.setattr(qp, "_solve_one_row", lambda *a: taken.append(1) or real(*a))
    rng = np.random.default_rng(100 + KINDS.index(kind))
    u, A, b, s = instances(1000, 1, kind, rng)
    for i in range(len(u)):
        lo, hi = LO * s[i], HI * s[i]
        fast = solve(u[i], A[i], b[i], lo, hi)
        slow = qp._solve_small(u[i], A[i], b[i], lo, hi, "brake", time.perf_counter())
        assert fast.status == slow.status, (i, fast, slow)
        np.testing.assert_allclose(fast.u, slow.u, rtol=1e-7, atol=1e-9 * s[i])
        assert fast.active.tolist() == slow.active.tolist()
    assert len(taken) == len(u)


def test_the_compiled_qp_is_built_by_the_install():
    from lit_safety.filter import qp

    assert qp._qp2d is not None, "lit_safety/filter/_qp2d.c was not built: `make setup` with gcc"


def compiled_and_python(u, A, b, lo, hi, policy="brake"):
    from lit_safety.filter import qp

    if qp._qp2d is None:
        pytest.skip("the compiled QP is not built (see the test above)")
    return (
        qp._solve_small(u, A, b, lo, hi, policy, 0.0),
        qp._solve_small_python(u, A, b, lo, hi, policy, 0.0),
    )


@pytest.mark.parametrize("kind", KINDS)
def test_the_compiled_qp_is_the_python_path_to_the_bit(kind):
    """Every answer, status and active row of ``_qp2d.solve_2d`` is the pure-Python path's, bit
    for bit, over scales, degenerate cases, infeasible problems and up to 70 rows."""
    rng = np.random.default_rng(300 + KINDS.index(kind))
    statuses = set()
    for k in (1, 2, 3, 6, 12, 30, 70):
        u, A, b, s = instances(120, k, kind, rng)
        for i in range(len(u)):
            fast, slow = compiled_and_python(u[i], A[i], b[i], LO * s[i], HI * s[i])
            assert fast.status == slow.status, (k, i)
            assert fast.u.tobytes() == slow.u.tobytes(), (k, i, fast.u, slow.u)
            assert fast.active.tolist() == slow.active.tolist(), (k, i)
            statuses.add(fast.status)
    assert statuses == {"optimal", "unconstrained", "infeasible"}


def test_the_compiled_qp_on_zero_rows_strides_policies_and_non_finite_input():
    from lit_safety.filter import qp

    lo, hi = LO.copy(), HI.copy()
    u = np.array([3.0, 0.5])
    A = np.array([[1.0, 0.0], [0.0, 0.0], [-1.0, -1.0]])
    for b in ([-4.0, 1.0, 10.0], [-4.0, -1.0, 10.0]):  # a zero row that holds; one that is void
        fast, slow = compiled_and_python(u, A, np.array(b), lo, hi)
        assert (fast.status, fast.u.tolist(), fast.active.tolist()) == (
            slow.status,
            slow.u.tolist(),
            slow.active.tolist(),
        )
    assert fast.status == "infeasible" and fast.u.tolist() == [-5.0, 0.5]  # braked, steering kept
    # strided views (a column of a wider array, a transposed A) read as their values
    wide = np.zeros((3, 4))
    wide[:, 1] = [4.0, 0.0, -2.0]
    A_t = np.ascontiguousarray(A.T).T
    fast, slow = compiled_and_python(u, A_t, wide[:, 1], lo, hi)
    assert fast.u.tobytes() == slow.u.tobytes() and fast.status == slow.status == "optimal"
    # another fallback policy, a NaN and an empty set of rows go to the Python path or agree
    for policy in ("keep-steering", "corner"):
        fast, slow = compiled_and_python(u, A, np.array([-4.0, -1.0, 10.0]), lo, hi, policy)
        assert fast.u.tolist() == slow.u.tolist() and fast.status == "infeasible"
    code = qp._qp2d.solve_2d(
        np.array([np.nan, 0.0]), A, np.zeros(3), lo, hi, np.empty(2), np.empty(3, bool)
    )
    assert code == -1
    r = solve(np.array([np.nan, 0.0]), A, np.ones(3), lo, hi)
    assert (
        r.status
        == qp._solve_small_python(
            np.array([np.nan, 0.0]), A, np.ones(3), lo, hi, "brake", 0.0
        ).status
    )
    fast, slow = compiled_and_python(u, np.zeros((0, 2)), np.zeros(0), lo, hi)
    assert (fast.status, fast.u.tolist()) == (slow.status, slow.u.tolist())
    assert (fast.status, fast.u.tolist()) == ("unconstrained", [3.0, 0.5])


def test_the_compiled_norm_is_math_hypot():
    """libm's hypot differs from Python's in about 1 last bit of 1,300; the module's own is
    Python's, over 300 decades, subnormals and the special values."""
    import math

    from lit_safety.filter import qp

    if qp._qp2d is None:
        pytest.skip("the compiled QP is not built")
    rng = np.random.default_rng(7)
    x = rng.standard_normal(100_000) * 10.0 ** rng.integers(-310, 300, 100_000)
    with np.errstate(over="ignore"):  # a product past 1e308 is a pair of an infinity
        y = x * 10.0 ** rng.uniform(-20, 20, 100_000)
    pairs = list(zip(x.tolist(), y.tolist(), strict=True))
    pairs += [(0.0, 0.0), (5e-324, 0.0), (1e-310, 3e-310), (1.7e308, 1.7e308), (-3.0, 4.0)]
    assert [qp._qp2d.hypot(a, c) for a, c in pairs] == [math.hypot(a, c) for a, c in pairs]
    assert qp._qp2d.hypot(math.inf, math.nan) == math.inf
    assert math.isnan(qp._qp2d.hypot(math.nan, 1.0))


def test_the_1d_path_is_the_enumeration_over_scales_and_degenerate_rows():
    """``auto`` in 1-D (``qp_small.interval``, the closed loop's longitudinal metric) against
    ``brute_force``: box scales 1e-6..1e6, duplicate rows at other scales, zero rows that hold
    or are void, rows that meet at the answer, and infeasible intervals."""
    rng = np.random.default_rng(11)
    kinds = set()
    for i in range(3000):
        s = 10.0 ** rng.uniform(-6, 6)
        k = int(rng.integers(0, 6))
        A = rng.normal(size=(k, 1)) * 10.0 ** rng.uniform(-3, 3, (k, 1))
        point = rng.uniform(-1.3, 1.3) * 5 * s  # the rows pass near it
        b = -A[:, 0] * point + rng.normal(size=k) * np.abs(A[:, 0]) * s
        if k >= 2 and i % 3 == 0:  # a duplicate row at another scale
            A[1], b[1] = A[0] * 7.5, b[0] * 7.5
        if k >= 2 and i % 5 == 0:  # two rows that meet where the first binds
            A[1], b[1] = -A[0], -b[0]
        if k >= 1 and i % 11 == 0:  # a zero row: void where its offset is negative
            A[-1], b[-1] = 0.0, rng.choice([-1.0, 1.0])
        u_ref = np.array([rng.uniform(-1.5, 1.5) * 5 * s])
        lo, hi = np.array([-5.0 * s]), np.array([5.0 * s])
        got, want = solve(u_ref, A, b, lo, hi), brute_force(u_ref, A, b, lo, hi)
        kinds.add(got.status)
        if want is None:
            assert got.status == "infeasible", i
            assert got.u.tolist() == [-5.0 * s]  # braking: the fallback of 1-D
        else:
            assert got.status in ("optimal", "unconstrained"), i
            np.testing.assert_allclose(got.u, want, rtol=0, atol=1e-9 * s)
            assert (got.status == "unconstrained") == (got.u.tolist() == u_ref.tolist())
        np.testing.assert_array_equal(got.active, active_rows(A, b, got.u))
    assert kinds == {"optimal", "unconstrained", "infeasible"}
