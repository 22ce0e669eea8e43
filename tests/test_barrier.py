"""Tests of the horizon BCBF safety filter (Algorithm 1, Eq. ConformalQP, Theorem BCBFQP).

* the RCBF rows equal a finite-difference evaluation of Def. RCBF with B = 1/h;
* the certified input is the exact QP optimum (quadprog as the independent reference) on
  random beliefs of every 2-D environment, and the 1-D closed form on Lightdark;
* the horizon guarantee holds empirically on one measurement interval (Monte Carlo true
  states drawn from the belief), while the unfiltered nominal input clearly violates it;
* infeasible QPs, all-unsafe beliefs, xi = -inf, too few particles: statuses, no crash;
* risk allocation (Proposition 1), options, the registered ``ref+bcbf`` controller.
"""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from beliefcert import problems
from beliefcert.belief import ParticleBelief
from beliefcert.control import registry
from beliefcert.control.barrier import (BeliefCBF, linear_alpha, make_ref_bcbf, mission_risk,
                                        rcbf_rows)
from beliefcert.control.types import ControlStack, SafeAction
from beliefcert.errors import InvalidParameterError, NonFiniteError
from beliefcert.problem import em_step, rate_steps

quadprog = pytest.importorskip("quadprog")

ENVS = ["toy1d", "lightdark", "antenna", "bumper", "space"]
ENVS_2D = ["antenna", "bumper", "space"]


# ----------------------------------------------------------------------------- helpers
def near_obstacle(P, N: int, rng) -> np.ndarray:
    """Particles of a belief that touches the avoid set of each environment (all h > 0)."""
    if P.name == "antenna":
        X = np.column_stack([rng.uniform(0.4, 1.0, 3 * N), rng.uniform(-1.0, 1.0, 3 * N)])
    elif P.name == "bumper":
        X = np.column_stack([rng.uniform(1.9, 2.6, 3 * N), rng.uniform(1.3, 2.3, 3 * N)])
    elif P.name == "space":
        X = np.column_stack([rng.uniform(1.2, 1.9, 3 * N), rng.uniform(0.4, 2.3, 3 * N),
                             0.05 + 0.03 * rng.standard_normal(3 * N), 0.03 * rng.standard_normal(3 * N)])
    elif P.name == "lightdark":
        X = rng.uniform(7.0, 10.0, (3 * N, 1))
    else:
        X = rng.uniform(1.0, 2.0, (3 * N, 1))
    X = X[P.barrier(X) > 1e-3]
    return X[:N]


def random_belief(P, N: int, rng, *, duplicates: bool = False) -> ParticleBelief:
    """A belief near the avoid set with a random history state 0 < xi <= h."""
    X = near_obstacle(P, N, rng)
    if duplicates:                                    # as right after resampling
        X = X[rng.integers(0, X.shape[0] // 4, X.shape[0])]
    b = ParticleBelief(P, X, rng)
    b.xi = b.xi * rng.uniform(0.5, 1.0, b.N)
    return b


def ref_qp(A, b, u_nom, lo, hi):
    """quadprog on row-normalised data; None when it reports the constraints inconsistent."""
    m = len(u_nom)
    nrm = np.linalg.norm(A, axis=1)
    keep = nrm > 0
    A, b = A[keep] / nrm[keep, None], b[keep] / nrm[keep]
    C = np.vstack([-A, np.eye(m), -np.eye(m)]).T
    bb = np.concatenate([-b, lo, -hi])
    try:
        return quadprog.solve_qp(np.eye(m), np.asarray(u_nom, float), C, bb, 0)[0]
    except ValueError:
        return None


def fd_rows(P, X, gamma):
    """Def. RCBF for B = 1/h by central finite differences: A = dB g, b = a(h) - dB f - tr/2."""
    B = lambda Y: 1.0 / P.barrier(Y)
    n = P.n
    eps = 1e-3 * P.barrier(X)                       # per-particle step, relative to h
    dB = np.empty_like(X)
    d2B = np.empty((X.shape[0], n, n))
    E = [np.outer(eps, np.eye(n)[i]) for i in range(n)]
    for i in range(n):
        dB[:, i] = (B(X + E[i]) - B(X - E[i])) / (2 * eps)
        for j in range(n):
            d2B[:, i, j] = (B(X + E[i] + E[j]) - B(X + E[i] - E[j]) - B(X - E[i] + E[j])
                            + B(X - E[i] - E[j])) / (4 * eps * eps)
    g, f, s = P.input_matrix(X), P.drift(X), P.sigma
    A = np.einsum("ni,nij->nj", dB, g)
    b = gamma * P.barrier(X) - np.einsum("ni,ni->n", dB, f) - 0.5 * np.einsum("iq,nij,jq->n", s, d2B, s)
    return A, b


# ----------------------------------------------------------------------------- rows
@pytest.mark.parametrize("env", ENVS)
def test_rows_match_finite_differences(env):
    P = problems.make(env)
    rng = np.random.default_rng(1)
    X = near_obstacle(P, 60, rng)
    X = X[P.barrier(X) > 0.05]                         # FD of 1/h is accurate away from h = 0
    A, b, h = rcbf_rows(P, X, alpha=3.0, scaled=False)
    A_fd, b_fd = fd_rows(P, X, 3.0)
    # row by row, relative to the size of the row's terms
    scale = 1.0 + np.abs(A_fd).max(axis=1)
    assert np.all(np.abs(A - A_fd).max(axis=1) <= 1e-4 * scale)
    assert np.all(np.abs(b - b_fd) <= 1e-4 * (scale + np.abs(b_fd)))
    # the filter's form: both sides times h^2 (the same half-plane)
    As, bs, _ = rcbf_rows(P, X, alpha=3.0)
    np.testing.assert_allclose(As, A * (h * h)[:, None], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bs, b * h * h, rtol=1e-10, atol=1e-12)


def test_rows_callable_alpha_and_input_matrix_path():
    P = problems.make("antenna")
    X = near_obstacle(P, 200, np.random.default_rng(2))
    A1, b1, _ = rcbf_rows(P, X, alpha=4.0)
    A2, b2, _ = rcbf_rows(P, X, alpha=lambda h: 4.0 * h)
    np.testing.assert_allclose(A1, A2)
    np.testing.assert_allclose(b1, b2, rtol=1e-12, atol=1e-14)

    class VariableG:                                   # same problem, g(x) given per particle
        def __init__(self, p):
            self._p = p

        def __getattr__(self, name):
            return getattr(self._p, name)

        G = None

    A3, b3, _ = rcbf_rows(VariableG(P), X, alpha=4.0)
    np.testing.assert_allclose(A1, A3)
    np.testing.assert_allclose(b1, b3)


def test_recovery_rows_for_unsafe_particles():
    P = problems.make("lightdark")                     # h = 10 - x, g = 1, f = 0, hess h = 0
    X = np.array([[10.5], [9.0]])
    A, b, h = rcbf_rows(P, X, alpha=2.0)
    # unsafe (h = -0.5): -grad h g u <= -alpha(0.5), i.e. u <= -1: move back out at rate 1
    assert A[0, 0] == pytest.approx(1.0) and b[0] == pytest.approx(-1.0)
    # safe (h = 1): u <= h^2 * 2 h - sigma^2 / h
    assert b[1] == pytest.approx(2.0 - 1e-4)


# ----------------------------------------------------------------------------- selection
def test_selection_is_conformal_top_p_with_ties():
    P = problems.make("antenna")
    rng = np.random.default_rng(3)
    b = ParticleBelief(P, near_obstacle(P, 999, rng), rng)
    b.xi = np.round(rng.uniform(0, 1, b.N), 2)         # many ties
    f = BeliefCBF(P, delta_a_bar=0.05)
    index, C, p = f.select(b)
    rho = -b.xi
    assert p == math.ceil((b.N + 1) * 0.95)
    assert C == np.sort(rho)[p - 1]
    np.testing.assert_array_equal(index, np.flatnonzero(rho <= C))
    for filt in (f, BeliefCBF(P, delta_a_bar=0.7)):       # evaluate-all and gather-first paths
        index, C, p = filt.select(b)
        con = filt.constraints(b)
        np.testing.assert_array_equal(con.index, index)
        assert con.p == p and con.C == C and con.A.shape == (index.size, 2)
        A_ref, b_ref, _ = rcbf_rows(P, b.X[index])
        np.testing.assert_allclose(con.A, A_ref)
        np.testing.assert_allclose(con.b, b_ref)


def test_selection_without_history_uses_pointwise_scores():
    P = problems.make("lightdark")
    rng = np.random.default_rng(4)
    b = ParticleBelief(P, rng.uniform(-10, 10, (500, 1)), rng, track_history=False)
    index, C, p = BeliefCBF(P).select(b)
    h = P.barrier(b.X)
    assert C == np.sort(-h)[p - 1]
    assert index.size == p


# ----------------------------------------------------------------------------- QP answer
@pytest.mark.parametrize("env", ENVS_2D)
def test_certify_is_the_exact_qp_optimum(env):
    P = problems.make(env)
    rng = np.random.default_rng(5)
    f = BeliefCBF(P)
    lo, hi = np.asarray(P.u_low), np.asarray(P.u_high)
    seen = Counter()
    for trial in range(12):
        b = random_belief(P, 400, rng, duplicates=trial % 3 == 0)
        if trial % 4 == 1:
            u_nom = 3.0 * hi * rng.uniform(-1, 1, 2)          # outside the box
        else:
            u_nom = hi * rng.uniform(-1, 1, 2)
        act = f.certify(b, u_nom)
        con = f.constraints(b)
        seen[act.status] += 1
        assert isinstance(act, SafeAction) and act.p == con.p and act.bound == con.C
        ref = ref_qp(con.A, con.b, u_nom, lo, hi)
        if act.status == "infeasible" and not con.certified:
            continue
        if ref is None:
            assert act.status == "infeasible"
            continue
        assert act.status in ("optimal", "inactive")
        np.testing.assert_allclose(act.u, ref, atol=1e-6)
        viol = con.A @ act.u - con.b
        assert np.all(viol <= 1e-9 * (1 + np.linalg.norm(con.A, axis=1)))
        assert np.all(act.u >= lo - 1e-12) and np.all(act.u <= hi + 1e-12)
        if act.status == "inactive":
            np.testing.assert_array_equal(act.u, np.clip(u_nom, lo, hi))
        else:
            assert act.active >= 1 and act.modified
    assert seen["optimal"] >= 3, seen


def test_nominal_already_safe_is_inactive():
    P = problems.make("antenna")
    rng = np.random.default_rng(6)
    b = ParticleBelief(P, rng.uniform(-1.0, 0.0, (500, 2)), rng)     # far from the wall
    act = BeliefCBF(P).certify(b, np.array([-0.3, 0.2]))
    assert act.status == "inactive" and not act.modified and act.active == 0
    np.testing.assert_array_equal(act.u, [-0.3, 0.2])
    assert act.bound < 0


def test_one_dimensional_closed_form():
    P = problems.make("lightdark")
    rng = np.random.default_rng(7)
    f = BeliefCBF(P)
    for _ in range(20):
        b = random_belief(P, 300, rng)
        u_nom = rng.uniform(-12, 12, 1)
        act = f.certify(b, u_nom)
        con = f.constraints(b)
        assert np.all(con.A[:, 0] > 0)                     # every row reads u <= b_i / a_i
        upper = min(P.u_high[0], float(np.min(con.b / con.A[:, 0])))
        if upper >= P.u_low[0]:
            expect = min(max(u_nom[0], P.u_low[0]), upper)
            assert act.status in ("optimal", "inactive")
            assert act.u[0] == pytest.approx(expect, abs=1e-12)
        else:
            assert act.status == "infeasible"
            assert act.u[0] == pytest.approx(P.u_low[0])


# ----------------------------------------------------------------------------- guarantee
def _interval_violation(P, X0, u_nom, delta_a_bar, M, rng, filtered=True):
    """Fraction of M Monte Carlo true-state trajectories (i.i.d. from the particles at t_k,
    independent noise, same input) whose barrier goes negative on [t_k, t_k+1)."""
    b = ParticleBelief(P, X0, rng)
    filt = BeliefCBF(P, delta_a_bar=delta_a_bar)
    T = b.X[rng.integers(0, b.N, M)]
    min_h = P.barrier(T)
    statuses = Counter()
    for _ in range(rate_steps(P.meas_period, P.dt, "meas_period")):
        if filtered:
            act = filt.certify(b, u_nom)
            u = act.u
            statuses[act.status] += 1
        else:
            u = u_nom
        b.propagate(u)
        T = em_step(P, T, u, P.dt, rng)
        min_h = np.minimum(min_h, P.barrier(T))
    return float(np.mean(min_h < 0)), statuses


@pytest.mark.parametrize("delta_a_bar", [0.01, 0.05])
def test_empirical_horizon_guarantee_on_one_interval(delta_a_bar):
    """Theorem BCBFQP: Pr[x_t in S_a for some t in I] <= delta_bar_a if the QP stays feasible."""
    P = problems.make("antenna", meas_period=0.2)   # one interval = 10 fine steps
    rng = np.random.default_rng(8)
    # a belief pressed against the wall (the nearest particles within a few mm of h = 0)
    X = np.column_stack([rng.uniform(0.5, 1.0, 3000), rng.uniform(0.4, 1.0, 3000)])
    X = X[P.barrier(X) > 0][:1000]
    u_nom = np.array([1.0, 0.0])                            # full speed into the wall
    M = 20000
    frac, statuses = _interval_violation(P, X, u_nom, delta_a_bar, M, rng)
    assert "infeasible" not in statuses and statuses["optimal"] > 0, statuses   # premise held
    assert frac <= delta_a_bar + 3 * math.sqrt(delta_a_bar * (1 - delta_a_bar) / M)
    frac_nom, _ = _interval_violation(P, X, u_nom, delta_a_bar, M, rng, filtered=False)
    assert frac_nom >= 0.2                                  # the setting is a real test


# ----------------------------------------------------------------------------- failures
def test_infeasible_qp_is_a_status_with_the_push_away_fallback():
    P = problems.make("lightdark")
    rng = np.random.default_rng(9)
    X = np.full((200, 1), 10.0 - 1e-7)                      # needs u <= -1e-4 / 1e-7 < u_low
    b = ParticleBelief(P, X, rng)
    act = BeliefCBF(P).certify(b, np.array([5.0]))
    assert act.status == "infeasible" and act.modified
    assert act.u[0] == pytest.approx(P.u_low[0])            # least violation: away at full speed
    P2 = problems.make("bumper")                             # particles on both sides of the disc
    X2 = np.vstack([np.tile(P2.obstacle + [P2.obstacle_r + 1e-6, 0.0], (100, 1)),
                    np.tile(P2.obstacle - [P2.obstacle_r + 1e-6, 0.0], (100, 1))])
    act2 = BeliefCBF(P2).certify(ParticleBelief(P2, X2, rng), np.array([0.5, 0.5]))
    assert act2.status == "infeasible" and np.all(np.isfinite(act2.u))


@pytest.mark.parametrize("env", ["lightdark", "antenna"])
def test_all_particles_unsafe(env):
    P = problems.make(env)
    rng = np.random.default_rng(10)
    if env == "lightdark":
        X = rng.uniform(10.2, 11.0, (300, 1))
    else:
        X = np.column_stack([rng.uniform(1.2, 1.5, 300), rng.uniform(0.6, 1.0, 300)])
    b = ParticleBelief(P, X, rng)
    assert np.all(b.xi < 0)
    act = BeliefCBF(P).certify(b, np.asarray(P.u_high))
    assert act.status == "infeasible" and act.bound > 0 and act.p > 0
    # the recovery rows steer the belief back out of the avoid set
    h0 = P.barrier(X).mean()
    assert P.barrier(em_step(P, X, act.u, 0.1, rng)).mean() > h0


def test_history_minus_infinity():
    P = problems.make("antenna")
    rng = np.random.default_rng(11)
    b = ParticleBelief(P, rng.uniform(-1.0, 0.0, (1000, 2)), rng)
    f = BeliefCBF(P)
    b.xi[:5] = -np.inf                                      # fewer than N - p: never selected
    act = f.certify(b, np.array([0.5, 0.0]))
    assert act.status == "inactive" and math.isfinite(act.bound)
    b.xi[:100] = -np.inf                                    # more than N - p: C = +inf
    act = f.certify(b, np.array([0.5, 0.0]))
    assert act.status == "infeasible" and act.bound == math.inf
    np.testing.assert_array_equal(act.u, [0.5, 0.0])        # rows still hold: u_nom kept
    b.xi[0] = np.nan
    with pytest.raises(NonFiniteError, match=r"^the history state xi of the belief holds NaN$"):
        f.certify(b, np.array([0.5, 0.0]))


def test_too_few_particles_for_delta():
    P = problems.make("antenna")
    rng = np.random.default_rng(12)
    b = ParticleBelief(P, rng.uniform(-1.0, 0.0, (50, 2)), rng)   # p = ceil(51 * 0.99) = 51 > 50
    f = BeliefCBF(P)
    assert f.min_particles == 99
    _, C, p = f.select(b)                                       # the diagnostic still reports it
    assert C == math.inf and p == 51
    # no step of such a belief could be certified: refused, naming the number needed
    with pytest.raises(InvalidParameterError, match=r"needs N >= 99 particles.*N = 50"):
        f.certify(b, np.array([0.5, 0.0]))


# ----------------------------------------------------------------------------- risk, options
def test_mission_risk():
    assert mission_risk(0.1, 1) == pytest.approx(0.1)
    d = mission_risk(0.05, 50)
    assert (1 - d) ** 50 == pytest.approx(0.95, rel=1e-12)
    assert d == pytest.approx(1 - 0.95 ** (1 / 50), rel=1e-12)
    assert mission_risk(1e-12, 10) == pytest.approx(1e-13, rel=1e-6)   # no cancellation
    for bad in [(0.0, 3), (1.0, 3), (0.1, 0), (0.1, 2.5)]:
        with pytest.raises(InvalidParameterError):
            mission_risk(*bad)


def test_constructor_options():
    P = problems.make("antenna")
    assert BeliefCBF(P).delta_a_bar == P.delta_a_bar
    assert BeliefCBF(P, delta_a_bar=0.2).delta_a_bar == 0.2
    M = round(P.horizon / P.meas_period)
    assert BeliefCBF(P, delta_a=0.1).delta_a_bar == pytest.approx(mission_risk(0.1, M))
    assert BeliefCBF(P, delta_a=0.1, horizon_intervals=4).delta_a_bar == pytest.approx(mission_risk(0.1, 4))
    assert isinstance(BeliefCBF(P, alpha=2.0).alpha, linear_alpha)
    for bad in [dict(delta_a_bar=0.1, delta_a=0.1), dict(horizon_intervals=3), dict(delta_a_bar=1.5),
                dict(alpha=-1.0), dict(alpha="x")]:
        with pytest.raises(InvalidParameterError):
            BeliefCBF(P, **bad)


def test_registered_controller():
    P = problems.make("bumper")
    stack = registry.make("ref+bcbf", P, gamma=5.0, delta_a_bar=0.2)
    assert isinstance(stack, ControlStack) and stack.name == "ref+bcbf"
    assert isinstance(stack.filter, BeliefCBF) and stack.filter.delta_a_bar == 0.2
    assert stack.filter.alpha.gamma == 5.0
    assert set(registry.spec("ref+bcbf").options) == {"delta_a_bar", "delta_a", "horizon_intervals", "gamma"}
    with pytest.raises(InvalidParameterError):
        registry.make("ref+bcbf", P, alpha=1.0)


def test_evaluate_smoke():
    from beliefcert.evaluate import evaluate

    r = evaluate("antenna", "ref+bcbf", episodes=1, n_particles=300,
                 env_overrides={"horizon": 1.0})
    e = r.per_episode[0]
    assert e.n_filter_modified >= 0 and e.n_infeasible >= 0 and r.avoid == 1.0


def test_lightdark_avoid_rate_20_episodes():
    """Reduced Table comparison_detailed check (the 100-episode run is in docs/barrier.md)."""
    from beliefcert.evaluate import evaluate

    r = evaluate("lightdark", "ref+bcbf", episodes=20, workers=1)
    assert r.avoid >= 0.95


@pytest.mark.slow
def test_antenna_avoid_rate_100_episodes():
    from beliefcert.evaluate import evaluate

    r = evaluate("antenna", "ref+bcbf", episodes=100, workers=1)
    assert r.avoid >= 0.98


# ------------------------------------------------------------------ the fused rows kernel
def _rows_both_ways(P, N, seed, scaled):
    """(fused rows, field + rows kernel) of the filter of P on N random particles with a
    random history state and a conformal-like threshold (about 1 % of the particles out)."""
    from beliefcert.control.barrier import _Dynamics

    dyn = _Dynamics(P, linear_alpha(spec_gamma(P)))
    rng = np.random.default_rng(seed)
    X = P.sample_initial(N, rng)
    X = X + 0.3 * X.std(axis=0) * rng.standard_normal(X.shape)      # some particles unsafe
    xi = rng.standard_normal(N)
    thr = float(np.quantile(xi, 0.01))
    fused = dyn.rows(X, xi, thr, scaled, want_h=True)
    A, b, index, nu, h = dyn._rows(X, xi, thr, scaled)
    return dyn, fused, (A, b, index, nu, h[index])


def spec_gamma(P):
    from beliefcert import spec

    return spec.cbf_gamma(P, None)


def _same(a, b):
    return all((np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y) for x, y in zip(a, b))


@pytest.mark.parametrize("env", ENVS + ["space-goal"])
@pytest.mark.parametrize("scaled", [True, False])
def test_fused_rows_are_field_plus_rows_kernel_bit_for_bit(env, scaled):
    """Every shipped problem gets the rows kernel with its compiled barrier tree and its
    linear drift embedded (`_Fused`), and its rows (A, b, index, n_unsafe, h) are the rows of
    the field + rows kernel path, bit for bit."""
    P = problems.make(env)
    dyn, fused, ref = _rows_both_ways(P, 3000, 1, scaled)
    assert dyn.fused is not None and dyn.fused.inline_drift
    if env == "antenna":
        assert ref[3] > 0                    # recovery rows (unsafe particles) among them
    assert _same(fused, ref)


@pytest.mark.parametrize("env", ["space", "antenna"])
def test_parallel_fused_rows_keep_the_particles_order(env):
    """From PARALLEL_MIN particles the fused kernel runs over chunks in parallel, each
    writing from its own offset: the same rows in the same order as the serial path."""
    from beliefcert.geometry_kernel import PARALLEL_MIN

    P = problems.make(env)
    _, fused, ref = _rows_both_ways(P, PARALLEL_MIN + 5001, 2, True)
    assert _same(fused, ref)


def test_fused_rows_without_a_drift_matrix_read_the_drift():
    """A problem with a tree but no ``drift_matrix()``: the fused kernel reads drift(X)."""
    from dataclasses import dataclass

    from beliefcert.problems.space import SpacePlatform

    @dataclass(frozen=True, eq=False)
    class NoDriftMatrix(SpacePlatform):
        drift_matrix = None

    P = NoDriftMatrix()
    dyn, fused, ref = _rows_both_ways(P, 3000, 3, True)
    assert dyn.fused is not None and not dyn.fused.inline_drift
    assert _same(fused, ref)


def test_no_fused_rows_where_the_field_is_not_the_marked_tree():
    """The tree is embedded only where it is exactly the field the filter would use: not for
    a non-linear alpha_3, not where barrier_with_trace is the problem's own (unmarked)."""
    from dataclasses import dataclass

    from beliefcert.control.barrier import _Dynamics
    from beliefcert.problems.space import SpacePlatform

    P = problems.make("space")
    assert _Dynamics(P, lambda h: 3.0 * h).fused is None

    @dataclass(frozen=True, eq=False)
    class OwnTrace(SpacePlatform):
        def barrier_with_trace(self, X):            # e.g. a hand-written kernel
            return super().barrier_with_trace(X)

    assert _Dynamics(OwnTrace(), linear_alpha(10.0)).fused is None
    X = P.sample_initial(500, np.random.default_rng(4))
    A, b, h = rcbf_rows(OwnTrace(), X)
    A0, b0, h0 = rcbf_rows(P, X)
    assert np.array_equal(A, A0) and np.array_equal(b, b0) and np.array_equal(h, h0)


def test_fused_rows_of_a_tree_with_every_node_kind_and_a_dense_diffusion():
    """A user's problem (geometry only, no fast paths of its own): a 4-D tree with every
    node kind, dense G and sigma (off-diagonal sigma sigma^T), a dense linear drift."""
    from beliefcert import geometry as geo
    from beliefcert.control.barrier import _Dynamics

    disc = geo.Disc([0.5, -0.2], 0.3)
    box = geo.box_superellipse([-1.0, -0.5], [-0.2, 0.4], 6)
    tree = geo.PolySmoothMin(geo.lookahead(disc, 1.5, (0, 1), (2, 3), 4, 10.0, poly=False),
                             geo.Lift(box, (1, 0), 4), 0.3)
    rng = np.random.default_rng(5)
    F = rng.uniform(0.5, 1.5, (4, 4)) * rng.choice([-1.0, 1.0], (4, 4))

    class User:
        name, n, m = "user", 4, 2
        G = rng.standard_normal((4, 2))
        sigma = 0.05 * rng.standard_normal((4, 2))
        barrier_with_trace = None
        barrier_all = None

        def barrier_geometry(self):
            return tree

        def drift_matrix(self):
            return F

        def drift(self, X):                 # X F^T, summed in the kernel's order
            return np.column_stack([((X[:, 0] * F[j, 0] + X[:, 1] * F[j, 1]) + X[:, 2] * F[j, 2])
                                    + X[:, 3] * F[j, 3] for j in range(4)])

    dyn = _Dynamics(User(), linear_alpha(5.0))
    assert dyn.fused is not None and dyn.fused.inline_drift
    X = rng.uniform(-1.5, 1.5, (4000, 4))
    xi = rng.standard_normal(4000)
    fused = dyn.rows(X, xi, 0.0, True, want_h=True)
    A, b, index, nu, h = dyn._rows(X, xi, 0.0, True)
    assert _same(fused, (A, b, index, nu, h[index]))
