"""Mutation-killing tests for belief.py (docs/mutation.md).

Exact values where the particle filter's bookkeeping is deterministic: the effective sample size
and the log evidence of an update against their definitions, the history state with and without
tracking, independent copies, the particle-count rule with delta_a_bar the binding risk, and the
two inclusive boundaries of the belief goal set.
"""
import math

import numpy as np
import pytest
from scipy.special import logsumexp

import beliefcert as bc
from beliefcert.errors import InvalidParameterError


def _belief(X, seed=0, **kw):
    return bc.ParticleBelief(bc.make("lightdark"), np.asarray(X, float), np.random.default_rng(seed), **kw)


def test_constructor_errors_name_what_is_wrong():
    p = bc.make("lightdark")
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidParameterError, match=r"particles must have shape \(N, 1\), got \(10, 2\)"):
        bc.ParticleBelief(p, np.zeros((10, 2)), rng)
    with pytest.raises(InvalidParameterError, match=r"particles must have shape \(N, 1\), got \(10,\)"):
        bc.ParticleBelief(p, np.zeros(10), rng)
    with pytest.raises(InvalidParameterError, match="at least one particle"):
        bc.ParticleBelief(p, np.zeros((0, 1)), rng)
    with pytest.raises(InvalidParameterError, match="numpy.random.Generator"):
        bc.ParticleBelief(p, np.zeros((5, 1)), np.random.RandomState(0))
    b = bc.ParticleBelief(p, np.zeros((1, 1)), rng)          # one particle is allowed
    assert b.N == 1


def test_history_state_with_and_without_tracking():
    b = _belief(np.full((50, 1), 4.0))
    assert b.xi == pytest.approx(np.full(50, 6.0))           # h = 10 - x at the start
    off = _belief(np.full((50, 1), 4.0), track_history=False)
    assert np.all(off.xi == np.inf) and off._h is None
    off.propagate(np.array([10.0]))
    assert np.all(off.xi == np.inf)                          # not tracked: stays +inf
    b.propagate(np.array([10.0]), dt=0.1)                     # explicit dt: x ~ 5
    assert b.X[:, 0] == pytest.approx(5.0, abs=0.05)
    assert b.xi == pytest.approx(10.0 - b.X[:, 0])
    b.propagate(np.array([0.0]))                              # default dt = 0.02, u = 0
    assert b.X[:, 0] == pytest.approx(5.0, abs=0.06)


def test_particle_count_rule_uses_the_larger_of_the_two_risks():
    p = bc.make("lightdark", delta_a_bar=0.001)               # needs 999 > 99 for delta_l
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidParameterError, match=r"^998 particles are too few for lightdark: delta_l=0\.01 and "
                                                    r"delta_a_bar=0\.001 need N >= 999 \(Lemma 1\)$"):
        bc.ParticleBelief.initial(p, rng, 998)
    assert bc.ParticleBelief.initial(p, rng, 999).N == 999
    q = bc.make("lightdark", delta_l=0.002)                   # now delta_l binds: 499
    with pytest.raises(InvalidParameterError, match="need N >= 499"):
        bc.ParticleBelief.initial(q, rng, 498)
    assert bc.ParticleBelief.initial(bc.make("lightdark", n_particles=321), rng).N == 321
    assert bc.ParticleBelief.initial(p, rng, 999).track_history          # tracked by default
    tb = bc.ParticleBelief.initial(p, rng, 999, track_history=False)
    assert not tb.track_history and np.all(tb.xi == np.inf)


def test_copy_is_independent_and_keeps_counters():
    b = _belief(np.linspace(-1, 1, 200)[:, None])
    b.update(np.array([0.0]))
    c = b.copy()
    assert c.n_updates == 1 and c.track_history and c.rng is b.rng and c.N == b.N
    b.n_recoveries = 2
    assert b.copy().n_recoveries == 2
    c.X += 1.0
    c.xi += 1.0
    c._h += 1.0
    assert not np.allclose(b.X, c.X) and not np.allclose(b.xi, c.xi) and not np.allclose(b._h, c._h)
    rng = np.random.default_rng(9)
    assert b.copy(rng).rng is rng
    off = _belief(np.zeros((5, 1)), track_history=False).copy()
    assert off._h is None and not off.track_history


def test_update_reports_the_ess_and_log_evidence_of_its_weights():
    p = bc.make("lightdark")
    X = np.linspace(-6.0, 6.0, 400)[:, None]
    b = bc.ParticleBelief(p, X, np.random.default_rng(1))
    z = np.array([2.0])
    ll = p.log_likelihood(z, X)
    w = np.exp(ll - ll.max())
    info = b.update(z)
    assert not info.recovered
    assert info.ess == pytest.approx(w.sum() ** 2 / (w ** 2).sum())
    assert 1.0 < info.ess < 400.0
    assert info.log_evidence == pytest.approx(logsumexp(ll) - math.log(400))
    assert b.n_updates == 1 and b.n_recoveries == 0 and b.N == 400
    assert np.allclose(b.xi, p.barrier(b.X))


def test_impossible_measurement_resets_the_history_to_the_current_barrier():
    p = bc.make("toy1d")
    b = bc.ParticleBelief(p, np.full((300, 1), -0.8), np.random.default_rng(0))
    b.propagate(np.array([0.1]))
    b.xi -= 5.0                                           # a running minimum below the current h
    info = b.update(np.array([1.0]))                      # sensor fires: no particle agrees
    assert info.recovered and info.ess == 0.0 and info.log_evidence == -math.inf
    assert b.n_updates == 1 and b.n_recoveries == 1
    assert np.allclose(b.xi, p.barrier(b.X))


def test_summaries():
    X = np.array([[0.0], [1.0], [2.0], [5.0]])
    b = _belief(X)
    assert b.N == 4 and b.mean == pytest.approx([2.0])
    assert b.cov.shape == (1, 1) and b.cov[0, 0] == pytest.approx(np.var(X[:, 0], ddof=1))
    p2 = bc.make("antenna")
    Y = np.random.default_rng(0).normal(size=(300, 2)) * [1.0, 3.0]
    b2 = bc.ParticleBelief(p2, Y, np.random.default_rng(0))
    assert b2.cov.shape == (2, 2) and b2.cov[1, 1] > 4 * b2.cov[0, 0]
    assert repr(b) == "ParticleBelief(lightdark, N=4, mean=[2.])"
    assert repr(_belief([[0.0], [0.0], [1.0]])) == "ParticleBelief(lightdark, N=3, mean=[0.333])"
    assert b.localization_radius() == math.inf           # 4 < 99 particles: no guarantee, no error


def test_goal_set_boundaries_are_inclusive():
    sym = np.array([[-0.5], [0.5]] * 100)                 # R_eps = 0 exactly at mean 0
    assert _belief(sym).uncertainty() == 0.0 and _belief(sym).in_goal_set()
    assert not _belief(sym * 1.01).in_goal_set()
    assert _belief(np.full((200, 1), 0.5)).in_goal_set()  # goal margin = eps exactly
    assert not _belief(np.full((200, 1), 0.5 + 1e-6)).in_goal_set()
    assert _belief(np.full((200, 1), 0.2)).localization_radius() == 0.0


def test_input_of_any_shape_with_m_entries_and_nan_likelihoods():
    p = bc.make("antenna")
    X = np.zeros((50, 2))
    a = bc.ParticleBelief(p, X, np.random.default_rng(3))
    b = bc.ParticleBelief(p, X, np.random.default_rng(3))
    from beliefcert.errors import InvalidParameterError

    with pytest.raises(InvalidParameterError, match=r"^input u must have shape \(2,\), got shape \(1, 2\)$"):
        a.propagate(np.array([[0.5, -0.25]]))              # the wrong shape is refused, not reshaped
    a.propagate(np.array([0.5, -0.25]))
    b.propagate([0.5, -0.25])
    assert np.array_equal(a.X, b.X) and a.X.mean(axis=0) == pytest.approx([0.5 * p.dt, -0.25 * p.dt], abs=0.01)

    class NanSensor:
        def __init__(self, base):
            self._b = base

        def __getattr__(self, k):
            return getattr(self._b, k)

        def log_likelihood(self, z, X):
            return np.full(X.shape[0], np.nan)

    from beliefcert.errors import NonFiniteError
    nb = bc.ParticleBelief(NanSensor(bc.make("lightdark")), np.zeros((20, 1)), np.random.default_rng(0))
    with pytest.raises(NonFiniteError, match=r"^lightdark\.log_likelihood returned NaN$"):
        nb.update(np.array([0.0]))
    assert nb.n_updates == 0


def test_localisation_radius_uses_the_position_coordinates_only():
    p = bc.make("space")                                   # n = 4, loc_dims = (0, 1)
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.normal(1.0, 0.01, 400), rng.normal(1.0, 0.01, 400),
                         rng.normal(0.0, 1.0, 400), rng.normal(0.0, 1.0, 400)])
    b = bc.ParticleBelief(p, X, np.random.default_rng(0), track_history=False)
    assert b.localization_radius() < 0.1 < bc.localization_radius(X, p.delta_l)


def test_measurement_errors_and_repeated_recoveries():
    from beliefcert.errors import NonFiniteError
    b = _belief(np.zeros((20, 1)))
    with pytest.raises(NonFiniteError, match=r"^measurement z holds 1 non-finite value\(s\) \(NaN or inf\)$"):
        b.update(np.array([np.inf]))
    t = bc.ParticleBelief(bc.make("toy1d"), np.full((50, 1), -0.8), np.random.default_rng(0))
    t.update(np.array([1.0]))
    t.update(np.array([1.0]))
    assert t.n_recoveries == 2 and t.n_updates == 2
