"""Tests of the safety-filter QP solver (Eq. ConformalQP) against independent solvers.

quadprog (Goldfarb-Idnani) is the reference for optimal instances, scipy's HiGHS LP for the
least-violation fallback of infeasible ones.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog, nnls

from beliefcert.control import qp
from beliefcert.control.qp import QPSolution, solve_safety_qp
from beliefcert.errors import InvalidParameterError, NonFiniteError

quadprog = pytest.importorskip("quadprog")

TOL = 1e-6


# ----------------------------------------------------------------------------- helpers
def ref_qp(A, b, u_nom, lo, hi):
    """quadprog: min 1/2 |u|^2 - u_nom.u  s.t.  -A u >= -b, u >= lo, -u >= -hi; None if infeasible."""
    m = len(u_nom)
    C = np.vstack([-A, np.eye(m), -np.eye(m)]).T
    bb = np.concatenate([-b, lo, -hi])
    try:
        return quadprog.solve_qp(np.eye(m), np.array(u_nom, dtype=float), C, bb, 0)[0]
    except ValueError:        # "constraints are inconsistent, no solution"
        return None


def least_violation(A, b, lo, hi):
    """min over the box of max_i (A_i u - b_i)/||A_i|| by scipy/HiGHS."""
    n = np.linalg.norm(A, axis=1)
    Ah, bh = A / n[:, None], b / n
    p, m = A.shape
    c = np.r_[np.zeros(m), 1.0]
    res = linprog(c, A_ub=np.hstack([Ah, -np.ones((p, 1))]), b_ub=bh,
                  bounds=[(lo[k], hi[k]) for k in range(m)] + [(None, None)], method="highs")
    assert res.status == 0
    return res.fun


def worst_violation(A, b, u):
    return float(np.max((A @ u - b) / np.linalg.norm(A, axis=1)))


def check_against_reference(A, b, u_nom, lo, hi, tol=TOL):
    sol = solve_safety_qp(A, b, u_nom, lo, hi)
    ref = ref_qp(A, b, u_nom, lo, hi)
    if ref is None:
        assert sol.status == "infeasible"
    else:
        assert sol.status == "optimal", "solver reports infeasible, quadprog found a solution"
        np.testing.assert_allclose(sol.u, ref, atol=tol, rtol=0)
        assert sol.max_violation <= 1e-9 * (1 + np.abs(b).max(initial=0.0))
        assert np.all(sol.u >= lo - 1e-12) and np.all(sol.u <= hi + 1e-12)
    return sol


def check_kkt(A, b, u_nom, lo, hi, sol, tol=1e-7):
    """Stationarity u_nom - u = sum_i lam_i a_i over active rows (box included), lam >= 0."""
    m = len(u_nom)
    rows = np.vstack([A, np.eye(m), -np.eye(m)])
    rhs = np.concatenate([b, hi, -lo])
    norms = np.linalg.norm(rows, axis=1)
    act = np.abs(rows @ sol.u - rhs) <= 1e-8 * norms * (1 + np.abs(sol.u).max())
    g = u_nom - sol.u
    if not act.any():
        assert np.linalg.norm(g) <= tol
        return
    lam, res = nnls((rows[act] / norms[act, None]).T, g)   # lam >= 0 by construction
    assert res <= tol * (1 + np.linalg.norm(g)), f"KKT stationarity residual {res}"


def random_instance(rng, p, m=2):
    """Random half-planes around a point c of the box; with a negative slack on some rows
    (every other draw) the instance may be infeasible."""
    lo = -rng.uniform(0.5, 3.0, m)
    hi = rng.uniform(0.5, 3.0, m)
    c = rng.uniform(lo, hi)
    A = rng.standard_normal((p, m))
    slack_lo = 0.0 if rng.random() < 0.5 else -0.3
    b = A @ c + rng.uniform(slack_lo, 1.0, p)
    u_nom = 3.0 * rng.standard_normal(m)
    return A, b, u_nom, lo, hi


def cbf_instance(rng, p, gamma=1.0, sigma=0.1):
    """Stochastic RCBF rows of Eq. ConformalQP for B = 1/h, h = ||x|| - 1 (disc obstacle at
    the origin), single integrator dx = u dt + sigma dW, particles around (-2, 0); u_nom points
    at the obstacle so that about half of the rows are violated."""
    X = np.array([-2.0, 0.0]) + 0.3 * rng.standard_normal((p, 2))
    r = np.linalg.norm(X, axis=1)
    h = np.maximum(r - 1.0, 0.05)
    n = X / r[:, None]
    A = -n / h[:, None] ** 2                       # dB/dx g
    trace = 2.0 / h ** 3 - 1.0 / (r * h ** 2)      # tr(Hess B) in 2-D
    b = gamma * h - 0.5 * sigma ** 2 * trace
    u_nom = np.array([1.0, 0.0]) + 0.2 * rng.standard_normal(2)
    return np.ascontiguousarray(A), b, u_nom, np.full(2, -2.0), np.full(2, 2.0)


# ------------------------------------------------------------------- m = 2, agreement
@pytest.mark.parametrize("p", [0, 1, 5, 100, 1000])
def test_random_instances_match_quadprog(p):
    statuses = set()
    for seed in range(40):
        rng = np.random.default_rng(1000 * p + seed)
        sol = check_against_reference(*random_instance(rng, p))
        statuses.add(sol.status)
    assert "optimal" in statuses


@pytest.mark.parametrize("p", [1, 5, 100, 1000])
def test_feasible_polygon_instances_match_quadprog(p):
    for seed in range(30):
        rng = np.random.default_rng(seed)
        c = rng.standard_normal(2)
        A = rng.standard_normal((p, 2)) * rng.uniform(1e-3, 1e3, (p, 1))   # mixed row scales
        b = A @ c + rng.uniform(0.01, 1.0, p) * np.linalg.norm(A, axis=1)
        u_nom = c + 3.0 * rng.standard_normal(2)
        lo, hi = c - rng.uniform(0.1, 2.0, 2), c + rng.uniform(0.1, 2.0, 2)
        sol = check_against_reference(A, b, u_nom, lo, hi)
        assert sol.status == "optimal"
        if seed < 5:
            check_kkt(A, b, u_nom, lo, hi, sol)


@pytest.mark.parametrize("p", [10, 100, 1000, 10000])
def test_cbf_instances_match_quadprog(p):
    fractions = []
    for seed in range(12 if p < 10000 else 3):
        rng = np.random.default_rng(seed)
        A, b, u_nom, lo, hi = cbf_instance(rng, p)
        fractions.append(np.mean(A @ u_nom > b))
        sol = check_against_reference(A, b, u_nom, lo, hi)
        assert sol.status == "optimal" and sol.modified and sol.active >= 1
        check_kkt(A, b, u_nom, lo, hi, sol)
    assert 0.2 < np.mean(fractions) < 0.8     # "about half violated by u_nom"


# ---------------------------------------------------------------- m = 2, adversarial
def test_feasible_u_nom_is_returned_exactly():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((500, 2))
    u_nom = np.array([0.1, -0.2])
    b = A @ u_nom + rng.uniform(0.0, 1.0, 500)
    b[7] = A[7] @ u_nom                    # one row exactly active at u_nom
    sol = solve_safety_qp(A, b, u_nom, -np.ones(2), np.ones(2))
    assert sol.status == "optimal" and not sol.modified
    assert np.array_equal(sol.u, u_nom) and sol.active >= 1 and sol.max_violation <= 1e-15


def test_box_only_and_empty_constraint_set():
    u_nom = np.array([5.0, -0.5])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    sol = solve_safety_qp(np.zeros((0, 2)), np.zeros(0), u_nom, lo, hi)
    assert sol.status == "optimal" and sol.modified and sol.active == 0
    np.testing.assert_array_equal(sol.u, [1.0, -0.5])
    # rows slack everywhere in the box: only the box acts
    A = np.array([[1.0, 0.0], [0.0, 1.0]])
    sol = solve_safety_qp(A, np.array([10.0, 10.0]), np.array([3.0, 4.0]), lo, hi)
    np.testing.assert_array_equal(sol.u, [1.0, 1.0])
    assert sol.active == 0 and sol.max_violation == 0.0


def test_single_active_constraint_is_a_projection():
    a, c = np.array([3.0, 4.0]), 2.0
    u_nom = np.array([2.0, 2.0])
    sol = solve_safety_qp(a[None, :], np.array([c]), u_nom, -10 * np.ones(2), 10 * np.ones(2))
    expected = u_nom - (a @ u_nom - c) / (a @ a) * a
    np.testing.assert_allclose(sol.u, expected, atol=1e-14)
    assert sol.active == 1 and sol.modified


def test_vertex_solution():
    A = np.array([[1.0, 0.2], [0.1, 1.0]])
    b = np.array([1.0, 1.0])
    u_nom = np.array([5.0, 5.0])
    sol = check_against_reference(A, b, u_nom, -10 * np.ones(2), 10 * np.ones(2))
    np.testing.assert_allclose(sol.u, np.linalg.solve(A, b), atol=1e-14)
    assert sol.active == 2
    # vertex formed by a row and a box edge
    sol = check_against_reference(np.array([[1.0, 1.0]]), np.array([0.5]), np.array([3.0, 0.0]),
                                  np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(sol.u, [1.0, -0.5], atol=1e-14)


def test_duplicate_rows():
    rng = np.random.default_rng(5)
    for seed in range(20):
        A, b, u_nom, lo, hi = random_instance(np.random.default_rng(seed), 20)
        k = rng.integers(1, 6, 20)
        A2, b2 = np.repeat(A, k, axis=0), np.repeat(b, k)
        s = rng.uniform(0.1, 10.0, len(b2))            # positive rescaling keeps the set
        sol = check_against_reference(A2 * s[:, None], b2 * s, u_nom, lo, hi)
        sol_1 = solve_safety_qp(A, b, u_nom, lo, hi)
        assert sol.status == sol_1.status
        if sol.status == "optimal":
            np.testing.assert_allclose(sol.u, sol_1.u, atol=1e-12)


@pytest.mark.parametrize("angle", [1e-3, 1e-5, 1e-7])
def test_near_parallel_constraints(angle):
    rng = np.random.default_rng(11)
    for _ in range(10):
        theta = rng.uniform(0, 2 * np.pi)
        n1 = np.array([np.cos(theta), np.sin(theta)])
        n2 = np.array([np.cos(theta + angle), np.sin(theta + angle)])
        A = np.vstack([n1, n2, n1 * 1.0000001])
        b = np.array([0.3, 0.3 + rng.uniform(-1e-3, 1e-3), 0.3])
        u_nom = 2.0 * n1 + rng.standard_normal(2)
        sol = check_against_reference(A, b, u_nom, -5 * np.ones(2), 5 * np.ones(2))
        if sol.status == "optimal":
            check_kkt(A, b, u_nom, -5 * np.ones(2), 5 * np.ones(2), sol, tol=1e-6)


def test_many_lines_through_one_point():
    rng = np.random.default_rng(2)
    c = np.array([0.3, -0.4])
    th = rng.uniform(-0.6, 0.6, 200)
    A = np.column_stack([np.cos(th), np.sin(th)])
    b = A @ c                                          # every line passes through c
    sol = check_against_reference(A, b, np.array([3.0, -0.4]), -5 * np.ones(2), 5 * np.ones(2))
    np.testing.assert_allclose(sol.u, c, atol=1e-12)
    assert sol.active >= 2


def test_polygon_approximating_a_disc():
    """10,000 tangents of the unit circle: the answer is (almost) the radial projection."""
    th = np.linspace(0, 2 * np.pi, 10000, endpoint=False)
    A = np.column_stack([np.cos(th), np.sin(th)])
    b = np.ones_like(th)
    for u_nom in ([3.0, 0.7], [-0.2, -5.0], [2.0, 2.0]):
        u_nom = np.array(u_nom)
        sol = check_against_reference(A, b, u_nom, -10 * np.ones(2), 10 * np.ones(2))
        np.testing.assert_allclose(np.linalg.norm(sol.u), 1.0, atol=1e-6)


def test_degenerate_box_and_zero_rows():
    # lo == hi in one coordinate: u_1 is fixed
    A = np.array([[1.0, 1.0], [0.0, 0.0]])
    b = np.array([0.5, 1.0])                          # zero row with b >= 0: ignored
    sol = check_against_reference(A, b, np.array([2.0, 0.0]), np.array([-1.0, 0.25]),
                                  np.array([1.0, 0.25]))
    np.testing.assert_allclose(sol.u, [0.25, 0.25], atol=1e-14)
    assert sol.active == 1
    # a zero row with b < 0 makes every u infeasible; the fallback solves the other rows
    A = np.array([[1.0, 1.0], [0.0, 0.0], [1e-300, 0.0]])
    b = np.array([0.5, -1.0, 0.0])
    sol = solve_safety_qp(A, b, np.array([2.0, 0.0]), -np.ones(2), np.ones(2))
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.u, [1.0, -0.5], atol=1e-14)
    assert sol.max_violation == 1.0


def test_hand_over_to_daqp_gives_the_same_answer(monkeypatch):
    rng = np.random.default_rng(4)
    cases = [cbf_instance(rng, 300) for _ in range(5)]
    expected = [solve_safety_qp(*c).u for c in cases]
    monkeypatch.setattr(qp, "MAX_ITER_2D", 1)
    for c, e in zip(cases, expected):
        sol = solve_safety_qp(*c)
        assert sol.status == "optimal"
        np.testing.assert_allclose(sol.u, e, atol=1e-8)


def test_input_conversion():
    """Lists, ints, Fortran order and scalar bounds are accepted."""
    A = np.asfortranarray(np.array([[1.0, 2.0], [3.0, -1.0], [0.5, 0.5]]))
    b = [1, 2, 0]
    sol = solve_safety_qp(A, b, [2, 2], -3, 3)
    ref = solve_safety_qp(np.ascontiguousarray(A), np.array(b, float), np.array([2.0, 2.0]),
                          np.full(2, -3.0), np.full(2, 3.0))
    np.testing.assert_array_equal(sol.u, ref.u)
    assert isinstance(sol, QPSolution) and sol.u.shape == (2,)
    with pytest.raises(Exception):
        sol.u = np.zeros(2)                        # frozen


# ------------------------------------------------------------------------ infeasible
def _infeasible_instance(rng, m, k):
    """k pairs of nearly opposite rows a.u <= -beta, (-a + noise).u <= -beta': contradicting
    for beta, beta' large enough, so most draws are infeasible (some are not)."""
    N = rng.standard_normal((k, m))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    A = np.vstack([N, -N + 0.3 * rng.standard_normal((k, m))])
    b = -rng.uniform(-0.2, 1.5, 2 * k)
    return A, b


@pytest.mark.parametrize("m", [1, 2, 3])
def test_infeasible_fallback_minimises_worst_violation(m):
    n_inf = 0
    for seed in range(25):
        rng = np.random.default_rng(seed)
        A, b = _infeasible_instance(rng, m, int(rng.integers(1, 30)))
        lo, hi = -rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 2.0, m)
        u_nom = 2.0 * rng.standard_normal(m)
        sol = solve_safety_qp(A, b, u_nom, lo, hi)
        if ref_qp(A, b, u_nom, lo, hi) is not None:
            assert sol.status == "optimal"
            continue
        n_inf += 1
        assert sol.status == "infeasible"
        assert np.all(sol.u >= lo - 1e-12) and np.all(sol.u <= hi + 1e-12)
        t_star = least_violation(A, b, lo, hi)
        assert t_star > 0
        assert worst_violation(A, b, sol.u) <= t_star + 1e-7 * (1 + abs(t_star))
        np.testing.assert_allclose(sol.max_violation, max(0.0, np.max(A @ sol.u - b)), atol=1e-12)
    assert n_inf >= 15


def test_infeasible_fallback_is_closest_minimiser():
    """Two parallel contradicting rows: every point on the mid line minimises the worst
    violation; the fallback is the one closest to u_nom."""
    A = np.array([[1.0, 1.0], [-1.0, -1.0]])
    b = np.array([1.0, -3.0])                         # x + y <= 1 and x + y >= 3
    sol = solve_safety_qp(A, b, np.array([2.0, -1.0]), -5 * np.ones(2), 5 * np.ones(2))
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.u, [2.5, -0.5], atol=1e-8)
    np.testing.assert_allclose(sol.max_violation, 1.0, atol=1e-8)


def test_infeasible_box_vs_rows_1d():
    # rows say u >= 3, box says u <= 1: the fallback sits on the box edge
    sol = solve_safety_qp(np.array([[-2.0]]), np.array([-6.0]), np.array([0.0]), -1.0, 1.0)
    assert sol.status == "infeasible" and sol.u[0] == 1.0
    # rows contradict each other: u <= -1 and u >= 1 -> midpoint
    sol = solve_safety_qp(np.array([[1.0], [-3.0]]), np.array([-1.0, -3.0]), np.array([0.7]),
                          -5.0, 5.0)
    assert sol.status == "infeasible" and abs(sol.u[0]) < 1e-15


# ------------------------------------------------------------------------- m = 1, m = 3
def test_m1_closed_form_matches_quadprog():
    for seed in range(200):
        rng = np.random.default_rng(seed)
        p = int(rng.integers(0, 30))
        A, b, u_nom, lo, hi = random_instance(rng, p, m=1)
        if seed % 10 == 0 and p:
            A[0, 0] = 0.0                              # a zero row, b[0] of either sign
        sol = check_against_reference(A, b, u_nom, lo, hi, tol=1e-12)
        keep = np.abs(A[:, 0]) > 0
        rest = ref_qp(A[keep], b[keep], u_nom, lo, hi)
        if sol.status == "infeasible" and rest is not None:
            np.testing.assert_allclose(sol.u, rest, atol=1e-12)   # only the zero row fails
        elif sol.status == "infeasible":
            t_star = least_violation(A[keep], b[keep], lo, hi)
            assert worst_violation(A[keep], b[keep], sol.u) <= t_star + 1e-9


@pytest.mark.parametrize("p", [0, 1, 10, 200])
def test_m3_daqp_matches_quadprog(p):
    for seed in range(15):
        rng = np.random.default_rng(seed + 77)
        sol = check_against_reference(*random_instance(rng, p, m=3))
        if sol.status == "optimal" and seed < 4:
            A, b, u_nom, lo, hi = random_instance(np.random.default_rng(seed + 77), p, m=3)
            check_kkt(A, b, u_nom, lo, hi, sol)


def test_m3_feasible_u_nom_unmodified():
    A = np.eye(3)
    sol = solve_safety_qp(A, np.ones(3), np.zeros(3), -np.ones(3), np.ones(3))
    assert sol.status == "optimal" and not sol.modified and sol.active == 0


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("where", ["A", "b", "u_nom", "lo", "hi"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises(m, where, bad):
    args = {"A": np.ones((4, m)), "b": np.ones(4), "u_nom": np.zeros(m),
            "lo": -np.ones(m), "hi": np.ones(m)}
    args[where] = args[where].copy()
    args[where].flat[-1] = bad
    with pytest.raises(ValueError, match=where) as err:
        solve_safety_qp(**args)
    assert isinstance(err.value, NonFiniteError)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_bad_box_raises(m):
    lo, hi = -np.ones(m), np.ones(m)
    lo[-1] = 2.0
    with pytest.raises(InvalidParameterError, match="lo > hi"):
        solve_safety_qp(np.ones((2, m)), np.ones(2), np.zeros(m), lo, hi)


@pytest.mark.parametrize("args", [
    (np.ones((3, 3)), np.ones(3), np.zeros(2), -np.ones(2), np.ones(2)),    # A columns
    (np.ones((3, 2)), np.ones(4), np.zeros(2), -np.ones(2), np.ones(2)),    # b length
    (np.ones((3, 2)), np.ones((3, 1)), np.zeros(2), -np.ones(2), np.ones(2)),
    (np.ones((3, 2)), np.ones(3), np.zeros(2), -np.ones(3), np.ones(2)),    # lo shape
    (np.ones((3, 2)), np.ones(3), np.zeros(2), -np.ones(2), np.ones((2, 1))),
    (np.ones(3), np.ones(3), np.zeros(2), -np.ones(2), np.ones(2)),         # A 1-D
    (np.ones((3, 2)), np.ones(3), np.zeros((1, 2)), -np.ones(2), np.ones(2)),
    (np.ones((0, 0)), np.ones(0), np.zeros(0), np.ones(0), np.ones(0)),     # m = 0
])
def test_shape_mismatch_raises(args):
    with pytest.raises(ValueError):
        solve_safety_qp(*args)


# ----------------------------------------------------------------------------- exact pre-screen
def _kept(A, b, u_nom, lo, hi):
    """The rows `qp._screen_rows` keeps (as (a0, a1, b) triples) and E."""
    p = b.shape[0]
    Ac, bc, nc = np.empty(2 * p), np.empty(p), np.empty(p)
    k, E, _, _, _ = qp._screen_rows(np.ascontiguousarray(A).reshape(-1), b,
                                    qp._screen_constants(u_nom, lo, hi), Ac, bc, nc)
    return {(Ac[2 * i], Ac[2 * i + 1], bc[i]) for i in range(k)}, E, k


def _screen_cases(rng, n):
    for trial in range(n):
        p = int(rng.choice([3, 40, 400]))
        kind = trial % 4
        if kind == 0:      # rows of nearby particles (the filter's case): most are far
            A = rng.standard_normal(2) + 0.05 * rng.standard_normal((p, 2))
            b = rng.uniform(-0.2, 5.0, p)
        elif kind == 1:    # random lines, often infeasible
            A = rng.standard_normal((p, 2))
            b = rng.standard_normal(p) - rng.uniform(0.0, 1.0)
        elif kind == 2:    # rows of all scales, zero rows
            A = rng.standard_normal((p, 2)) * 10.0 ** rng.uniform(-5, 5, (p, 1))
            b = rng.standard_normal(p) * 10.0 ** rng.uniform(-3, 3, p)
            A[rng.random(p) < 0.05] = 0.0
        else:              # many rows through one vertex (ties, degenerate active sets)
            v = rng.uniform(-0.5, 0.5, 2)
            A = rng.standard_normal((p, 2))
            b = A @ v + rng.choice([0.0, 1e-13, 1.0, 3.0], p)
        u = rng.uniform(-2.5, 2.5, 2)
        lo, hi = -rng.uniform(0.1, 1.5, 2), rng.uniform(0.1, 1.5, 2)
        yield np.ascontiguousarray(A), np.ascontiguousarray(b), u, lo, hi


def test_screened_2d_solve_is_the_full_solve_bit_for_bit():
    """The screened kernel returns exactly what the method over all rows returns (u, code,
    active count, max violation, iterations), feasible and infeasible, on 4000 instances."""
    rng = np.random.default_rng(11)
    screened = 0
    for A, b, u, lo, hi in _screen_cases(rng, 4000):
        got = qp._qp2_kernel(A, b, u, lo, hi, qp.MAX_ITER_2D)
        want = qp._qp2_full(A, b, u, lo, hi, qp.MAX_ITER_2D)
        assert [np.float64(x).tobytes() for x in got] == [np.float64(x).tobytes() for x in want]
        screened += 2 * _kept(A, b, u, lo, hi)[2] <= b.shape[0]
    assert screened >= 100         # the screen is really used (not always the full fallback)


def test_screen_keeps_every_row_active_or_violated_at_the_optimum():
    """A row active (or violated) at the optimum is never screened out; adversarial case
    first: u_nom at one corner of the box and one row leaving only the opposite corner, so
    the optimum lies at the largest distance D the screen allows (a screen narrower than D,
    e.g. SCREEN_FACTOR < 1, drops that row)."""
    lo, hi = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    u = hi.copy()
    a = np.array([1.0, 1.0]) / np.sqrt(2.0)
    rng = np.random.default_rng(0)
    far = rng.standard_normal((300, 2))
    A = np.vstack([far, a[None, :]])
    b = np.r_[np.abs(far) @ np.array([1.0, 0.5]) + 3.0 * np.linalg.norm(far, axis=1), a @ lo]  # far
    kept, E, k = _kept(A, b, u, lo, hi)
    assert 2 * k <= b.shape[0]                                     # the screen applies
    assert (A[-1, 0], A[-1, 1], b[-1]) in kept
    sol = solve_safety_qp(A, b, u, lo, hi)
    assert np.allclose(sol.u, lo, atol=1e-12) and sol.active == 1
    for A, b, u, lo, hi in _screen_cases(np.random.default_rng(12), 1500):
        x0, x1, code = qp._qp2_full(A, b, u, lo, hi, qp.MAX_ITER_2D)[:3]
        if code != qp._OPTIMAL:
            continue
        kept, E, k = _kept(A, b, u, lo, hi)
        n = np.linalg.norm(A, axis=1)
        r = A @ np.array([x0, x1]) - b
        act = qp.ACTIVE_TOL * (1.0 + max(abs(x0), abs(x1)))
        for i in np.flatnonzero((np.abs(r) <= act * n) | (r > 0)):
            assert (A[i, 0], A[i, 1], b[i]) in kept, (i, r[i])


def test_screen_check_refuses_an_iterate_beyond_the_left_out_rows():
    """`_screen_holds` is False exactly where a left-out row (largest normalised residual
    plus margin E at the start point) could be violated or active at x: E + |x - x0| >= 0."""
    assert qp._screen_holds(-0.5, 0.4, 0.0, 0.0, 0.0)
    assert not qp._screen_holds(-0.5, 0.5, 0.0, 0.0, 0.0)
    assert not qp._screen_holds(-0.5, 0.0, -0.6, 0.0, 0.0)
    assert not qp._screen_holds(-0.5, 0.3, 0.4, 0.0, 0.0)         # |x - x0| = 0.5 (2-norm)
    assert qp._screen_holds(-0.5, 0.3, 0.39, 0.0, 0.0)
    assert qp._screen_holds(-np.inf, 1e6, 1e6, 0.0, 0.0)          # nothing left out
    # an infeasible problem whose iterates travel beyond D: the check sends it to the full
    # solve, with the full solve's answer
    A = np.array([[1.0, 0.0], [-1.0, 0.0]] + [[0.0, 1.0]] * 10)
    b = np.array([-5.0, -5.0] + [10.0] * 10)
    got = qp._qp2_kernel(A, b, np.zeros(2), -np.ones(2), np.ones(2), qp.MAX_ITER_2D)
    assert got == qp._qp2_full(A, b, np.zeros(2), -np.ones(2), np.ones(2), qp.MAX_ITER_2D)
