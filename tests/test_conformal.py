"""Lemma 1: the conformal quantile's coverage guarantee holds empirically."""
import math

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.conformal import conformal_rank, min_samples, top_p
from beliefcert.errors import InvalidParameterError, NonFiniteError


@pytest.mark.parametrize("delta", [0.05, 0.1, 0.3])
@pytest.mark.parametrize("dist", ["lognormal", "bimodal"])
def test_coverage_guarantee(delta, dist):
    rng = np.random.default_rng(1)
    trials, N = 4000, 50

    def draw(size):
        if dist == "lognormal":
            return rng.lognormal(0.0, 1.0, size)
        comp = rng.random(size) < 0.3
        return np.where(comp, rng.normal(5, 0.5, size), rng.exponential(1.0, size))

    hits = 0
    for _ in range(trials):
        q = bc.conformal_quantile(draw(N), delta)
        hits += draw(1)[0] <= q
    freq = hits / trials
    se = math.sqrt(delta * (1 - delta) / trials)
    r = conformal_rank(N, delta)
    # Lemma 1: >= 1 - delta; and exactly r/(N+1) for continuous scores (not far above)
    assert freq >= 1 - delta - 3 * se
    assert freq <= r / (N + 1) + 3 * se


def test_rank_and_infinite_quantile():
    assert conformal_rank(99, 0.01) == 99   # (100)(0.99) = 99 exactly despite rounding noise
    assert min_samples(0.01) == 99
    assert bc.conformal_quantile(np.arange(10.0), 0.01) == math.inf
    assert bc.conformal_quantile(np.arange(1.0, 100.0), 0.01) == 99.0
    assert bc.conformal_quantile([3.0, 1.0, 2.0], 0.5) == 2.0


def test_bad_delta_and_non_finite_scores():
    for d in (0.0, 1.0, -0.1, 2.0):
        with pytest.raises(InvalidParameterError):
            bc.conformal_quantile([1.0, 2.0], d)
    with pytest.raises(NonFiniteError):
        bc.conformal_quantile([1.0, float("nan")], 0.1)


def test_localization_radius_and_too_few_particles():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(2000, 2))
    r = bc.localization_radius(X, 0.05)
    # the 95% radius of a 2-D standard normal is sqrt(chi2_2(0.95)) = 2.448
    assert abs(r - 2.448) < 0.15
    with pytest.raises(InvalidParameterError, match="too few"):
        bc.localization_radius(X[:50], 0.01)
    with pytest.raises(NonFiniteError):
        bc.localization_radius(np.array([[0.0], [np.nan]] * 60), 0.1)
    assert bc.uncertainty(X, 3.0, 0.05) < 0 < bc.uncertainty(X, 1.0, 0.05)


def test_belief_goal_set_needs_both_conditions():
    p = bc.make("lightdark")
    tight_at_goal = np.random.default_rng(0).normal(0.0, 0.01, (500, 1))
    tight_away = tight_at_goal + 5.0
    wide_at_goal = np.random.default_rng(0).normal(0.0, 2.0, (500, 1))
    assert bc.in_belief_goal(tight_at_goal, p)
    assert not bc.in_belief_goal(tight_away, p)
    assert not bc.in_belief_goal(wide_at_goal, p)


def test_top_p_matches_sorting():
    rng = np.random.default_rng(3)
    s = rng.normal(size=1001)
    idx, C, p = top_p(s, 0.1)
    assert p == math.ceil(1002 * 0.9) and len(idx) == p
    assert C == np.sort(s)[p - 1]
    assert set(idx) == set(np.argsort(s)[:p])
    idx, C, p = top_p(s[:5], 0.1)
    assert C == math.inf and len(idx) == 5
