"""Mutation-killing tests for conformal.py (docs/mutation.md).

Each test pins a property that a realistic one-line bug in Lemma 1's bookkeeping would break:
the exact rank r = ceil((k+1)(1-delta)) on both sides of an integer, the finite/inf switch
exactly at r = N, the strictness of the particle-count check at N = (1-delta)/delta, the
coordinates rho is measured over, and the two boundaries of the belief goal set S_b.
"""
import math
from fractions import Fraction

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.conformal import (conformal_quantile, conformal_rank, in_belief_goal,
                                  localization_radius, localization_scores, min_samples, top_p,
                                  uncertainty)
from beliefcert.errors import InvalidParameterError


def _exact_rank(k, delta):
    return math.ceil((k + 1) * (1 - Fraction(delta)))


@pytest.mark.parametrize("k,delta", [(99, "0.01"), (10, "0.25"), (1000, "0.1"), (9, "0.1"),
                                     (4, "0.5"), (3, "0.5"), (49, "0.02"), (7, "0.3")])
def test_rank_is_exactly_the_ceiling_of_lemma_1(k, delta):
    assert conformal_rank(k, float(delta)) == _exact_rank(k, delta)


@pytest.mark.parametrize("delta,need", [("0.01", 99), ("0.1", 9), ("0.3", 3), ("0.5", 1),
                                        ("0.4", 2), ("0.05", 19)])
def test_min_samples_is_the_least_k_with_a_finite_quantile(delta, need):
    d = float(delta)
    assert min_samples(d) == need
    assert conformal_rank(need, d) <= need            # finite at `need` ...
    assert conformal_rank(need - 1, d) > need - 1     # ... and not one below


def test_delta_errors_name_the_argument_and_the_interval():
    with pytest.raises(InvalidParameterError, match=r"^delta must lie in the open interval \(0, 1\), got 0\.0$"):
        conformal_rank(10, 0.0)
    with pytest.raises(InvalidParameterError, match=r"^delta_l must lie in the open interval \(0, 1\), got 1\.5$"):
        localization_radius(np.zeros((10, 1)), 1.5)
    for d in (1.0, -1e-12, 1.0 + 1e-12):
        with pytest.raises(InvalidParameterError):
            min_samples(d)
    # just inside the interval is accepted on both ends
    assert min_samples(0.999) == 1 and min_samples(1e-3) == 999


def test_quantile_switches_to_inf_exactly_when_r_exceeds_n():
    s = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 7.0, 8.0, 6.0])
    # N = 9, delta = 0.1: r = ceil(10 * 0.9) = 9 = N -> the largest score, finite
    assert conformal_quantile(s, 0.1) == 9.0
    # N = 8: r = 9 > 8 -> no finite quantile
    assert conformal_quantile(s[:8], 0.1) == math.inf
    # the r-th smallest, not the r-th largest or the (r+1)-th
    assert conformal_quantile(s, 0.5) == 5.0          # r = ceil(10 * 0.5) = 5
    assert conformal_quantile(s, 0.35) == 7.0         # r = ceil(6.5) = 7
    assert conformal_quantile(s.reshape(3, 3), 0.5) == 5.0   # ravelled


def test_scores_use_the_requested_coordinates_and_accept_1d_input():
    X = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 40.0]])
    assert np.allclose(localization_scores(X, dims=(0,)), [2.0, 0.0, 2.0])
    assert np.allclose(localization_scores(X, dims=[1]), [10.0, 10.0, 20.0])
    assert np.allclose(localization_scores(X), np.hypot([2.0, 0.0, 2.0], [10.0, 10.0, 20.0]))
    assert np.allclose(localization_scores(np.array([1.0, 3.0, 8.0])), [3.0, 1.0, 4.0])


def test_particle_count_check_is_strict_at_the_lemma_bound():
    X = np.linspace(-1.0, 1.0, 99)[:, None]
    # N = 99 = (1 - 0.01)/0.01 is enough: r = 99, the largest score (1.0)
    assert localization_radius(X, 0.01) == pytest.approx(1.0)
    with pytest.raises(InvalidParameterError, match=r"98 particles are too few for delta_l=0\.01.*= 99"):
        localization_radius(X[:98], 0.01)
    assert localization_radius(X[:98], 0.01, strict=False) == math.inf
    # dims are passed through: the radius over coordinate 1 only
    Y = np.hstack([np.zeros((99, 1)), 3.0 * X])
    assert localization_radius(Y, 0.01, dims=(0,)) == 0.0
    assert localization_radius(Y, 0.01, dims=(1,)) == pytest.approx(3.0)


def test_uncertainty_is_radius_minus_eps_and_rejects_bad_eps():
    X = np.linspace(-1.0, 1.0, 99)[:, None]
    assert uncertainty(X, 0.25, 0.01) == pytest.approx(0.75)
    assert uncertainty(X, 1.75, 0.01) == pytest.approx(-0.75)
    for eps in (0.0, -0.5, math.nan, math.inf):
        with pytest.raises(InvalidParameterError, match="eps must be a positive number"):
            uncertainty(X, eps, 0.01)


class _Plane:
    """A 2-D problem stub whose goal and localisation use coordinate 0 only."""

    eps, delta_l, loc_dims = 0.5, 0.01, (0,)

    def goal_margin(self, X):
        return 1.0 - np.abs(X[:, 0])


def test_belief_goal_set_uses_the_localisation_coordinates_only():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.normal(0.0, 0.01, 300), rng.normal(100.0, 20.0, 300)])
    assert in_belief_goal(X, _Plane())             # tight in x0, the wide x1 is irrelevant
    assert uncertainty(X, 0.5, 0.01, dims=(0,)) < 0 < uncertainty(X, 0.5, 0.01)
    assert not in_belief_goal(X[:, ::-1], _Plane())


def test_top_p_returns_the_p_smallest_on_many_instances():
    rng = np.random.default_rng(7)
    for N in (12, 37, 100, 401):
        for delta in (0.05, 0.2, 0.5):
            s = rng.normal(size=N)
            idx, C, p = top_p(s, delta)
            if p <= N:
                assert sorted(idx) == sorted(np.argsort(s)[:p]) and C == np.sort(s)[p - 1]


def test_belief_goal_set_boundaries_are_inclusive():
    p = bc.make("lightdark")                    # goal |x| < 1, eps = 0.5, delta_l = 0.01
    # R_eps = 0 exactly (every particle at distance eps from the mean 0) is in S_b
    X = np.array([[-0.5], [0.5]] * 100)
    assert in_belief_goal(X, p)
    # ... a hair wider is not
    assert not in_belief_goal(X * 1.01, p)
    # goal_margin(mean) = eps exactly (mean 0.5, margin 1 - 0.5) is in S_b ...
    assert in_belief_goal(np.full((200, 1), 0.5), p)
    # ... and just beyond is not, on either side
    assert not in_belief_goal(np.full((200, 1), 0.5 + 1e-6), p)
    assert not in_belief_goal(np.full((200, 1), -0.5 - 1e-6), p)


def test_top_p_at_and_above_the_finite_boundary():
    s = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 7.0, 8.0, 6.0])
    idx, C, p = top_p(s, 0.1)                   # p = 9 = N: every particle, finite bound
    assert p == 9 and C == 9.0 and sorted(idx) == list(range(9))
    idx, C, p = top_p(s[:8], 0.1)               # p = 9 > 8
    assert p == 9 and C == math.inf and sorted(idx) == list(range(8))
    idx, C, p = top_p(s, 0.5)                   # p = 5: the five smallest, C = the 5th
    assert p == 5 and C == 5.0 and sorted(s[idx]) == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_non_finite_particles_are_named():
    from beliefcert.errors import NonFiniteError
    with pytest.raises(NonFiniteError, match=r"^particles holds 80 non-finite value\(s\) \(NaN or inf\)$"):
        localization_radius(np.array([[0.0], [np.nan], [np.inf]] * 40), 0.1)
