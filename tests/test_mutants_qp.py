"""Tests written against surviving mutants of ``control/qp.py`` (docs/mutation.md).

Each test names the one-line bugs it catches.  The solver's numerics (the compiled kernels)
are covered by ``tests/test_qp.py``; these tests reach the Python glue around them: input
conversion, the exact error messages (they name the offending input), the m >= 3 path through
daqp, and the least-violation fallback.
"""
from __future__ import annotations

import re
from fractions import Fraction

import numpy as np
import pytest
from scipy.optimize import linprog

from beliefcert.control import qp
from beliefcert.control.qp import solve_safety_qp
from beliefcert.errors import BeliefCertError, InvalidParameterError, NonFiniteError

quadprog = pytest.importorskip("quadprog")


# ----------------------------------------------------------------------------- helpers
from test_qp import ref_qp  # noqa: E402  (quadprog on the same QP; None if infeasible)


def lp_least_violation(A, b, lo, hi):
    """min over the box of max_i (A_i u - b_i)/||A_i|| by scipy/HiGHS (independent of qp.py)."""
    n = np.linalg.norm(A, axis=1)
    Ah, bh = A / n[:, None], b / n
    p, m = A.shape
    res = linprog(np.r_[np.zeros(m), 1.0], A_ub=np.hstack([Ah, -np.ones((p, 1))]), b_ub=bh,
                  bounds=[(lo[k], hi[k]) for k in range(m)] + [(None, None)], method="highs")
    assert res.status == 0
    return res.fun


def worst_violation(A, b, u):
    return float(np.max((A @ u - b) / np.linalg.norm(A, axis=1)))


def _problem(m):
    """A small feasible problem of dimension m whose answer is not u_nom."""
    A = np.vstack([np.ones(m), np.eye(m)[0]])
    b = np.array([0.5, 0.25])
    return A, b, np.full(m, 2.0), -np.ones(m), np.ones(m)


# ---------------------------------------------------------------- input conversion
@pytest.mark.parametrize("m", [1, 2, 3])
def test_box_of_exact_numbers_is_converted_to_float(m):
    """Bounds given as Fractions (an object array) are converted to float64 before the
    compiled kernels / daqp see them.  Kills `_as_vector` 3, 5 (conversion without
    ``dtype=float64``: numba cannot type an object array, np.isfinite rejects it)."""
    A, b, u_nom, lo, hi = _problem(m)
    ref = solve_safety_qp(A, b, u_nom, lo, hi)
    sol = solve_safety_qp(A, b, u_nom, [Fraction(-1)] * m, [Fraction(1)] * m)
    np.testing.assert_array_equal(sol.u, ref.u)
    assert sol.status == ref.status == "optimal"
    sol = solve_safety_qp(A, b, u_nom, np.array([-1] * m, dtype=object), [1] * m)
    np.testing.assert_array_equal(sol.u, ref.u)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_box_given_as_lists_and_strided_views(m):
    """Lists of the right length and non-contiguous views are valid bounds.  Kills
    `_as_vector` 14 (the shape test inverted: a correct list raises) and 18 (a strided bound
    replaced by ``ascontiguousarray(None)``)."""
    A, b, u_nom, lo, hi = _problem(m)
    ref = solve_safety_qp(A, b, u_nom, lo, hi)
    sol = solve_safety_qp(A, b, u_nom, list(lo), list(hi))
    np.testing.assert_array_equal(sol.u, ref.u)
    if m == 1:
        return                     # a one-element view is always contiguous
    wide = np.column_stack([np.vstack([lo, hi]).T, np.full((m, 2), 7.0)])   # (m, 4)
    lo_view, hi_view = wide[:, 0], wide[:, 1]
    assert not lo_view.flags.c_contiguous
    sol = solve_safety_qp(A, b, u_nom, lo_view, hi_view)
    np.testing.assert_array_equal(sol.u, ref.u)


def test_box_shape_error_names_the_bound():
    """Kills `_as_vector` 14 (a wrong shape passes, the other bound is blamed) and 15 (no
    message)."""
    A, b, u_nom, lo, hi = _problem(2)
    with pytest.raises(InvalidParameterError, match=r"^lo must have shape \(2,\), got \(3,\)$"):
        solve_safety_qp(A, b, u_nom, -np.ones(3), hi)
    with pytest.raises(InvalidParameterError,
                       match=r"^hi must have shape \(2,\), got \(2, 1\)$"):
        solve_safety_qp(A, b, u_nom, list(lo), np.ones((2, 1)))


# ------------------------------------------------------------------ error messages
@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("where", ["A", "b", "u_nom", "lo", "hi"])
def test_non_finite_error_names_the_input(m, where):
    """The whole message names the input holding the NaN.  Kills `_raise_input_error`
    2, 4, 6, 8, 10 (a mangled name: ``XXAXX`` still matches a bare ``match="A"``)."""
    args = {"A": np.ones((4, m)), "b": np.ones(4), "u_nom": np.zeros(m),
            "lo": -np.ones(m), "hi": np.ones(m)}
    args[where] = args[where].copy()
    args[where].flat[-1] = np.nan
    expected = f"{where} holds 1 non-finite value(s) (NaN or inf)"
    with pytest.raises(NonFiniteError, match="^" + re.escape(expected) + "$"):
        solve_safety_qp(**args)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_bad_box_error_lists_only_the_bad_components(m):
    """lo == hi is allowed (a fixed input component); only lo > hi is reported, with the
    values.  Kills `_raise_input_error` 20 (no component found) and 21 (``>=`` also lists the
    fixed components)."""
    lo, hi = np.zeros(m), np.zeros(m)
    lo[-1], hi[-1] = 2.0, 1.0
    expected = f"lo > hi in component(s) [{m - 1}]: lo=[2.0], hi=[1.0]"
    with pytest.raises(InvalidParameterError, match="^" + re.escape(expected) + "$"):
        solve_safety_qp(np.ones((2, m)), np.ones(2), np.zeros(m), lo, hi)


# ------------------------------------------------------------------- m >= 3 (daqp)
def test_m3_degenerate_box_is_solved():
    """A box with lo == hi in one component is valid for m = 3 too.  Kills `_solve_general`
    24 (``lo >= hi`` rejects it) and `_solution` 16, 30 (``modified`` None or False for a
    changed input)."""
    A = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0]])
    b = np.array([0.5, 0.2])
    u_nom = np.array([2.0, 0.0, 1.0])
    lo, hi = np.array([-1.0, 0.3, -1.0]), np.array([1.0, 0.3, 1.0])
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    ref = ref_qp(A, b, u_nom, lo, hi)
    assert sol.status == "optimal" and ref is not None
    np.testing.assert_allclose(sol.u, ref, atol=1e-9)
    assert abs(sol.u[1] - 0.3) <= 1e-15
    assert sol.modified is True        # `_solution` 16, 30 (modified None / np.any(None))


def test_m3_zero_row_with_negative_b_is_infeasible():
    """A zero row with b < 0 can never hold: status infeasible, and u solves the QP of the
    other rows (documented in `solve_safety_qp`).  Kills `_solve_general` 60 (status always
    optimal), 62, 63 (a misspelt status)."""
    A = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    u_nom = np.array([2.0, 0.0, 1.0])
    lo, hi = -np.ones(3), np.ones(3)
    sol = solve_safety_qp(A, np.array([0.5, -1.0]), u_nom, lo, hi)
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.u, ref_qp(A[:1], np.array([0.5]), u_nom, lo, hi), atol=1e-9)
    assert sol.max_violation == 1.0
    ok = solve_safety_qp(A, np.array([0.5, 1.0]), u_nom, lo, hi)     # b >= 0: ignored
    assert ok.status == "optimal"
    np.testing.assert_array_equal(ok.u, sol.u)
    # the zero row alone (p = 1): still infeasible, u the box projection of u_nom
    # (`_normalised_rows` 3: a single row returned as it is, unchecked)
    one = solve_safety_qp(A[1:], np.array([-1.0]), u_nom, lo, hi)
    assert one.status == "infeasible"
    np.testing.assert_allclose(one.u, np.clip(u_nom, lo, hi), atol=1e-12)


def test_m3_false_infeasible_report_of_daqp_is_recovered(monkeypatch):
    """If daqp calls a feasible problem infeasible (a rounding near its tolerance), the
    fallback finds a least violation <= 0, projects onto the polygon and reports optimal.
    Kills `_solve_general` 81 (always infeasible after the fallback), 84, 85 (misspelt
    "optimal")."""
    A, b, u_nom, lo, hi = _problem(3)
    expected = solve_safety_qp(A, b, u_nom, lo, hi)
    real = qp._daqp
    calls = []

    def first_call_says_infeasible(*args):
        x, flag = real(*args)
        calls.append(flag)
        return (x, -1) if len(calls) == 1 else (x, flag)

    monkeypatch.setattr(qp, "_daqp", first_call_says_infeasible)
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    assert len(calls) == 2                      # the report, then the projection
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.u, expected.u, atol=1e-12)


@pytest.mark.parametrize("flag", [-2, -3, -4])
def test_daqp_failure_names_the_exit_flag(monkeypatch, flag):
    """Kills `_solve_general` 86 (the error without its message)."""
    monkeypatch.setattr(qp, "_daqp", lambda Ah, bh, u_nom, lo, hi: (np.zeros(3), flag))
    with pytest.raises(BeliefCertError,
                       match=f"^daqp failed on the safety QP with exit flag {flag}$"):
        solve_safety_qp(*_problem(3))


# ----------------------------------------------------------- least-violation fallback
def test_fallback_with_a_box_away_from_the_origin():
    """Infeasible problems on boxes that do not contain 0: the fallback stays in the box and
    its worst normalised violation is the LP's minimum.  Kills `_least_violation_2d` 3 (the
    bisection started from 1.5 x the box centre, outside such boxes)."""
    # the row u_0 >= 3 against the box u_0 <= 2: least violation 1, on the edge u_0 = 2
    A = np.array([[-1.0, 0.0], [0.0, 1.0]])
    b = np.array([-3.0, 10.0])
    lo, hi = np.array([1.0, 1.0]), np.array([2.0, 2.0])
    sol = solve_safety_qp(A, b, np.array([0.0, 1.5]), lo, hi)
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.u, [2.0, 1.5], atol=1e-8)
    n_inf = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        lo = rng.uniform(0.5, 2.0, 2) * rng.choice([-1.0, 1.0], 2)
        hi = lo + rng.uniform(0.2, 1.0, 2)
        A = rng.standard_normal((6, 2))
        b = A @ (lo + hi) / 2 - rng.uniform(0.3, 2.0, 6) * np.linalg.norm(A, axis=1)
        u_nom = rng.uniform(lo - 1.0, hi + 1.0)
        sol = solve_safety_qp(A, b, u_nom, lo, hi)
        if ref_qp(A, b, u_nom, lo, hi) is not None:
            continue
        n_inf += 1
        assert sol.status == "infeasible"
        assert np.all(sol.u >= lo - 1e-12) and np.all(sol.u <= hi + 1e-12)
        t_star = lp_least_violation(A, b, lo, hi)
        assert worst_violation(A, b, sol.u) <= t_star + 1e-7 * (1 + abs(t_star))
    assert n_inf >= 10


@pytest.mark.parametrize("case", ["centre_optimal", "centre_not_optimal"])
def test_least_violation_2d_returns_a_point_of_the_relaxation(case):
    """`_least_violation_2d` returns (t*, u*) with u* a (2,) float point of the box that
    satisfies every row relaxed by t*, and t* the LP's minimum.  Kills `_least_violation_2d`
    11 (u* None when the box centre is already a minimiser) and 42 (u* an object array)."""
    if case == "centre_optimal":
        # u_0 <= -1000 and u_0 >= 1000: the centre has the least violation 1000; every
        # bisection step below it is infeasible (the kernel's tolerance, ~2e-12, is far below
        # the bracket's, 1e-12 * (1 + t) ~ 1e-9), so u* is the centre itself
        A = np.array([[1.0, 0.0], [-1.0, 0.0]])
        b = np.array([-1000.0, -1000.0])
    else:                            # u_0 <= -1 and u_0 >= 1.5: t* = 1.25 at u_0 = 0.25
        A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.6, 0.8]])
        b = np.array([-1.0, -1.5, 5.0])
    lo, hi = -2.0 * np.ones(2), 2.0 * np.ones(2)
    t_star, u = qp._least_violation_2d(A, b, lo, hi)
    assert isinstance(u, np.ndarray) and u.dtype == np.float64 and u.shape == (2,)
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.max(A @ u - b) <= t_star + 2 * qp.FEAS_TOL * (1 + np.abs(u).max())   # kernel tol
    np.testing.assert_allclose(t_star, lp_least_violation(A, b, lo, hi), rtol=1e-9, atol=1e-10)


def test_fallback_with_a_single_row():
    """One row that misses the box: the fallback is the box point nearest to that row's line
    (closest to u_nom among those), not the box projection of u_nom.  Kills `_fallback` 12
    (a single non-zero row treated as "only zero rows": u_nom clipped to the box)."""
    A, b = np.array([[-1.0, 0.0]]), np.array([-3.0])           # u_0 >= 3, box u_0 <= 2
    for m in (2, 3):
        Am = np.hstack([A, np.zeros((1, m - 2))])
        lo, hi = np.ones(m), 2.0 * np.ones(m)
        u_nom = np.r_[0.0, 1.5, 5.0][:m]
        sol = solve_safety_qp(Am, b, u_nom, lo, hi)
        assert sol.status == "infeasible"
        np.testing.assert_allclose(sol.u, np.r_[2.0, 1.5, 2.0][:m], atol=1e-8)
        np.testing.assert_allclose(sol.max_violation, 1.0, atol=1e-8)


def test_m3_fallback_is_the_closest_minimiser():
    """m = 3 version of the closest-minimiser property: x+y+z <= 1 and x+y+z >= 3; every point
    of the plane x+y+z = 2 has the least worst violation, and the fallback is the projection
    of u_nom onto it (not the LP's vertex).  Kills `_project` 51 (daqp's optimal flag 1 not
    accepted: the LP point is returned)."""
    A = np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]])
    b = np.array([1.0, -3.0])
    u_nom = np.array([2.0, -1.0, 0.0])
    sol = solve_safety_qp(A, b, u_nom, -5.0 * np.ones(3), 5.0 * np.ones(3))
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.u, u_nom + (2.0 - u_nom.sum()) / 3.0, atol=1e-7)
    assert sol.modified is True
    np.testing.assert_allclose(sol.max_violation, 1.0, atol=1e-7)


@pytest.mark.parametrize("m", [2, 3])
def test_tiny_row_that_is_not_a_zero_row_is_kept(m):
    """The zero-row rule is ||A_i|| * R <= 1e-13 |b_i| with R the box radius.  A row of norm
    1e-14 with b = -1e-4 on the box [-1e4, 1e4]^m is *not* zero (1.7e-10 > 1e-17): its line
    u_0 = -1e10 lies outside the box, so the least-violation fallback puts u_0 at the lower
    bound (up to the documented relative slack 1e-9 of a violation ~1e10, i.e. ~10), and the
    other components stay at u_nom.  Kills `_zero_rows` 24 (``norms / radius``) and 26
    (``ZERO_ROW_TOL / |b|``), which call it a zero row and return the box projection of
    u_nom (u_0 = 3) instead."""
    A = np.zeros((2, m))
    A[0, 0] = 1e-14
    A[1, 1] = 1.0
    b = np.array([-1e-4, 50.0])
    lo, hi = -1e4 * np.ones(m), 1e4 * np.ones(m)
    assert np.linalg.norm(A[0]) * np.linalg.norm(hi) > qp.ZERO_ROW_TOL * abs(b[0])
    u_nom = np.full(m, 3.0)
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    assert sol.status == "infeasible"
    assert lo[0] <= sol.u[0] <= lo[0] + 20.0
    np.testing.assert_allclose(sol.u[1:], u_nom[1:], atol=1e-6)


def test_m3_zero_rows_with_b_zero_or_positive_are_ignored():
    """Zero rows with b = 0 or 0 < b < 1 hold for every u.  Kills `_normalised_rows` 18
    (``b <= 0`` counts b = 0 as violated) and 19 (``b < 1``)."""
    A = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([0.5, 0.0, 0.5])
    u_nom = np.array([2.0, 0.0, 1.0])
    lo, hi = -np.ones(3), np.ones(3)
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.u, ref_qp(A[:1], b[:1], u_nom, lo, hi), atol=1e-9)
    assert sol.active == 1


@pytest.mark.parametrize("scale", [0.02, 50.0])
def test_m3_active_count_follows_its_definition(scale):
    """`QPSolution.active` counts the rows with |A_i u - b_i| <= 1e-9 ||A_i|| (1 + |u|_inf).
    Rows are placed at 0.5 and 0.9 (active) and 1.2, 1.6, 3 (inactive) times that tolerance
    from a feasible u_nom with |u|_inf = 3, row norms != 1.  Kills `_metrics` 20 (``/ (1+|u|)``),
    21 (``ACTIVE_TOL / norms``), 22 (``1 - |u|``), 23 (``2 + |u|``), 27 (``act | ~zero``),
    28 (``act & zero``) and 2 (every p > 0 reported as 0 active)."""
    u_nom = np.array([3.0, -1.0, 0.5])
    lo, hi = -5.0 * np.ones(3), 5.0 * np.ones(3)
    rng = np.random.default_rng(0)
    N = rng.standard_normal((5, 3))
    A = scale * N / np.linalg.norm(N, axis=1, keepdims=True)
    tol = qp.ACTIVE_TOL * np.linalg.norm(A, axis=1) * (1.0 + np.abs(u_nom).max())
    k = np.array([0.5, 0.9, 1.2, 1.6, 3.0])
    b = A @ u_nom + k * tol
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.u, u_nom, atol=1e-13)
    assert sol.active == 2
    assert sol.max_violation == 0.0


@pytest.mark.parametrize("p", [0, 1])
def test_m3_metrics_with_no_or_one_row(p):
    """p = 0: nothing active, no violation; p = 1: the one row is active at the projection.
    Kills `_metrics` 4 (p = 0 reports one active row), 5 (p = 0 reports violation 1),
    1 (``A.shape[1] == 0``: the max of the empty residual raises) and 3 (``A.shape[0] == 1``:
    the p = 1 row reported inactive)."""
    u_nom = np.array([2.0, 2.0, 2.0])
    A = np.ones((p, 3))
    b = np.zeros(p)
    sol = solve_safety_qp(A, b, u_nom, -np.ones(3), np.ones(3))
    assert sol.status == "optimal"
    assert sol.active == p and sol.max_violation <= 1e-12
    np.testing.assert_allclose(sol.u, np.ones(3) if p == 0 else np.zeros(3), atol=1e-9)


def test_fallback_threshold_between_rounding_and_infeasible():
    """u_0 <= 0, u_1 <= 0, u_0 + u_1 >= delta on the box [-1000, 1000]^2: the compiled kernel
    certifies infeasibility (its tolerance is 1e-12 (1 + |u|_inf), u ~ 0), and the fallback
    compares the least violation t* = delta / (2 + sqrt 2) with 2e-12 (1 + box size) =
    2.002e-9.  t* = 1e-9 is rounding: status optimal and u the projection onto the rows
    relaxed by t* (near the origin); t* = 2.6e-9 is a real infeasibility.  Kills `_fallback`
    29 (scale 1 - R: threshold negative), 39 (threshold / scale), 41 (3 x the threshold) and
    42-47 (the projection of the rounding branch called without an argument)."""
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    lo, hi = -1000.0 * np.ones(2), 1000.0 * np.ones(2)
    u_nom = np.array([0.5, 0.5])
    for t_star, status in ((1e-9, "optimal"), (2.6e-9, "infeasible")):
        b = np.array([0.0, 0.0, -t_star * (2.0 + np.sqrt(2.0))])
        code = qp._qp2_kernel(A, b, u_nom, lo, hi, qp.MAX_ITER_2D)[2]
        assert code == qp._INFEASIBLE
        sol = solve_safety_qp(A, b, u_nom, lo, hi)
        assert sol.status == status, t_star
        np.testing.assert_allclose(sol.u, [t_star, t_star], atol=2e-9)
        assert worst_violation(A, b, sol.u) <= t_star + 1e-9 * (1 + t_star)


def test_fallback_when_only_zero_rows_remain():
    """A true zero row with b < 0 (0 <= b fails for every u): the fallback, which drops zero
    rows, sees no rows at all and returns the box projection of u_nom.  Kills `_fallback` 10 (the empty case missed: max of an empty
    array), 13-18 (``np.clip`` with an argument dropped).  (The first version of this test used
    a row of norm 1e-160 that the numpy norms, squaring it, called zero while the kernel did
    not; the norms are now scaled and agree, see the next test.)"""
    A = np.array([[0.0, 0.0]])
    b = np.array([-0.5])
    lo, hi = -np.ones(2), np.ones(2)
    assert qp._normalised_rows(A, b, lo, hi)[0].shape[0] == 0
    # the solvers handle a zero row before any fallback (status infeasible, u in the box) ...
    sol = solve_safety_qp(A, b, np.array([-2.0, 2.0]), lo, hi)
    assert sol.status == "infeasible" and np.all(np.abs(sol.u) <= 1.0)
    # ... so the fallback's empty case is a guard (reached only when the kernel's hypot norms and
    # the numpy norms round differently at the threshold); checked directly
    u, really = qp._fallback(A, b, np.array([-2.0, 0.5]), lo, hi)
    np.testing.assert_array_equal(u, [-1.0, 0.5])
    assert really is True
    u, really = qp._fallback(A, np.array([0.5]), np.array([3.0, -3.0]), lo, hi)
    np.testing.assert_array_equal(u, [1.0, -1.0])
    assert really is False


def test_a_tiny_row_is_not_a_zero_row_for_either_side():
    """Row norms of 1e-160: the kernel (hypot) and the numpy rule (scaled norms) agree that the
    row is a real constraint (squaring it gave a subnormal 1e-320 and a norm 6e-6 too small)."""
    A = np.array([[1e-160, 0.0]])
    norms, zero = qp._zero_rows(A, np.array([-1e-200]), -np.ones(2), np.ones(2))
    assert norms[0] == 1e-160 and not zero[0]


def test_m3_row_of_huge_norm_is_kept():
    """Found by the mutation work: the numpy row norms of `_zero_rows` squared the entries, so
    for m >= 3 a row of norm > ~1e154 got norm inf and was dropped as 0 <= 0 (status optimal,
    max_violation 1e199).  The norms are now scaled by the row's largest entry."""
    A = np.array([[1e200, 0.0, 0.0]])
    b = np.array([-1e199])                         # u_0 <= -0.1
    sol = solve_safety_qp(A, b, np.zeros(3), -np.ones(3), np.ones(3))
    np.testing.assert_allclose(sol.u, [-0.1, 0.0, 0.0], atol=1e-12)
    assert sol.max_violation == 0.0


# ------------------------------------------------------------------ `_prepare` (slow path)
@pytest.mark.parametrize("args, message", [
    ((np.ones((3, 2)), np.ones(3), np.zeros((1, 2)), -1.0, 1.0),
     "u_nom must be a non-empty vector, got shape (1, 2)"),
    ((np.ones((3, 3)), np.ones(3), np.zeros(2), -1.0, 1.0),
     "A must have shape (p, 2) to match u_nom, got (3, 3)"),
    ((np.ones((3, 2)), np.ones(4), np.zeros(2), -1.0, 1.0),
     "b must have shape (3,) to match A, got (4,)"),
    ((np.ones((3, 2)), np.ones((3, 1)), np.zeros(2), -1.0, 1.0),
     "b must have shape (3,) to match A, got (3, 1)"),
])
def test_shape_errors_name_the_input_and_both_shapes(args, message):
    """The whole message of each shape error (`_prepare`: the messages replaced by None, and
    ``A.shape[1]`` for ``A.shape[0]`` in the b message)."""
    with pytest.raises(InvalidParameterError, match="^" + re.escape(message) + "$"):
        solve_safety_qp(*args)


def test_scalar_u_nom_and_empty_list_of_rows():
    """A scalar u_nom is a 1-vector; ``A = []`` is "no rows" for any m.  Kills `_prepare`
    mutants of the reshapes (``u_nom.reshape(2)``, ``A.reshape(m)`` / ``(1, m)`` for the empty
    A, ``A.size == 1``)."""
    sol = solve_safety_qp([[2.0]], [1.0], 0.7, -1.0, 1.0)          # 2 u <= 1
    assert sol.status == "optimal" and sol.u.shape == (1,) and sol.u[0] == 0.5
    for m in (1, 2, 3):
        u_nom = np.r_[3.0, -0.5, 0.2][:m]
        sol = solve_safety_qp([], [], u_nom, -np.ones(m), np.ones(m))
        assert sol.status == "optimal" and sol.active == 0 and sol.max_violation == 0.0
        np.testing.assert_array_equal(sol.u, np.clip(u_nom, -1.0, 1.0))


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("which", range(5))
def test_any_one_input_given_as_a_list(m, which):
    """One input a list, the other four float64 arrays: the same answer as all arrays.  Kills
    the `_prepare` fast-path mutants ``type(X) is not np.ndarray`` (23, 25, 27, 29 and the one
    for hi), which send a list to the fast path (``list.dtype``: AttributeError)."""
    args = list(_problem(m))
    ref = solve_safety_qp(*args)
    args[which] = args[which].tolist()
    sol = solve_safety_qp(*args)
    np.testing.assert_array_equal(sol.u, ref.u)
    assert sol.status == ref.status
