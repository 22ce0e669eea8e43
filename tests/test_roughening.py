"""Roughening of the particle filter (`beliefcert.resampling.roughen`; issue 10 item 7).

Lightdark's 1000-particle bootstrap filter lost the part of the posterior that held the true
state (sample impoverishment: process noise 0.01 m / sqrt(s) cannot spread copies of a
resampled particle apart) and then "localised" metres from it.  The problem declares
``roughening``: after every resampling the particles are jittered by a fraction of the
regularised particle filter's optimal bandwidth times their own spread.  These tests check
the mechanism, that it is off where a problem does not declare it, and replay formerly failing
episodes of the tuning seeds (`beliefcert.evaluate.episode_seeds(S, 100)` for S in 6000 and
6400-6999; never a reported seed).
"""
import math

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import problems, resampling, spec
from beliefcert.belief import ParticleBelief
from beliefcert.problem import em_step


def _depleted(N=1000, seed=0):
    """N particles in 2-D: coordinate 0 has only 10 distinct values (100 copies each, as after
    resampling a depleted cloud), coordinate 1 is the same for every particle."""
    rng = np.random.default_rng(seed)
    X = np.empty((N, 2))
    X[:, 0] = np.repeat(rng.normal(3.0, 0.5, 10), N // 10)
    X[:, 1] = -1.25
    return X


def test_roughen_keeps_the_mean_and_spreads_a_depleted_set():
    X = _depleted()
    N = X.shape[0]
    h = resampling.rpf_bandwidth(N, 2)
    for seed in range(5):
        Y = resampling.roughen(X, 1.0, np.random.default_rng(seed))
        assert Y.shape == X.shape and Y is not X
        assert np.array_equal(X, _depleted())                  # the input is not modified
        sd = X[:, 0].std()
        D = Y[:, 0] - X[:, 0]                                  # the jitter
        # the jitter has mean zero: the mean moves by its standard error only
        assert abs(Y[:, 0].mean() - X[:, 0].mean()) < 4 * h * sd / math.sqrt(N)
        # its width is the kernel's, h sd, scaled to the set's own spread (4 standard errors)
        assert D.std() / (h * sd) == pytest.approx(1.0, abs=4 * math.sqrt(0.5 / N))
        # the copies are pulled apart: every particle distinct again, the spread grown
        assert np.unique(Y[:, 0]).size == N
        assert Y[:, 0].var() > X[:, 0].var()
        # a coordinate on which all particles agree is left alone
        assert np.array_equal(Y[:, 1], X[:, 1])
    # the jitter scales with the set's spread: the same set 10x wider gets 10x the jitter
    a = resampling.roughen(X, 0.5, np.random.default_rng(7)) - X
    b = resampling.roughen(10 * X, 0.5, np.random.default_rng(7)) - 10 * X
    assert np.allclose(b, 10 * a)


def test_roughen_with_scale_zero_is_the_identity_and_draws_nothing():
    X = _depleted()
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    assert resampling.roughen(X, 0.0, rng) is X
    assert rng.bit_generator.state == state


def test_the_bandwidth_is_the_optimal_gaussian_kernel_width():
    # h_opt = A(d) N^(-1/(d+4)): 32x the particles halve it in 1-D, and in 1-D A = (4/3)^(1/5)
    assert resampling.rpf_bandwidth(32_000, 1) == pytest.approx(resampling.rpf_bandwidth(1000, 1) / 2)
    assert resampling.rpf_bandwidth(1, 1) == pytest.approx((4 / 3) ** 0.2)
    assert resampling.rpf_bandwidth(1, 2) == pytest.approx(1.0)


def _plain_update(b, z):
    """What `ParticleBelief.update` did before roughening: weigh, resample systematically."""
    ll = b.problem.log_likelihood(z, b.X)
    return b.X[resampling.systematic(np.exp(ll - ll.max()), b.rng)]


@pytest.mark.parametrize("name", [n for n in problems.names() if n != "lightdark"])
def test_roughening_is_off_where_a_problem_does_not_declare_it(name):
    p = bc.make(name)
    assert spec.roughening(p) == 0.0 == spec.declarations(p)["roughening"]
    rng = np.random.default_rng(11)
    x = p.initial_state(rng)
    b = ParticleBelief.initial(p, np.random.default_rng(5))
    twin = b.copy(rng=np.random.default_rng(5))
    twin.rng.bit_generator.state = b.rng.bit_generator.state
    for _ in range(3):
        z = p.measure(x[None], rng)[0]
        expected = twin.X = _plain_update(twin, z)
        b.update(z)
        assert np.array_equal(b.X, expected)                    # bit for bit the plain filter
        assert b.rng.bit_generator.state == twin.rng.bit_generator.state   # no extra draws


def test_lightdark_declares_roughening_and_the_update_applies_it():
    p = bc.make("lightdark")
    assert spec.roughening(p) == p.roughening > 0
    rng = np.random.default_rng(2)
    x = np.array([4.0])
    z = p.measure(x[None], rng)[0]
    b = ParticleBelief.initial(p, np.random.default_rng(9))
    before = b.X.copy()
    b.update(z)
    # jittered: the resampled particles are no longer copies of the prior's particles
    assert not np.isin(b.X[:, 0], before[:, 0]).any()
    assert np.unique(b.X[:, 0]).size == b.N
    # the history state restarts at h of the particles as they are now
    assert np.array_equal(b.xi, p.barrier(b.X)) and np.array_equal(b._h, b.xi)
    # overridden off: the plain filter (every particle a copy of one before the update)
    p0 = bc.make("lightdark", roughening=0.0)
    b0 = ParticleBelief.initial(p0, np.random.default_rng(9))
    b0.update(z)
    assert np.isin(b0.X[:, 0], before[:, 0]).all()
    # a copy keeps the setting
    assert b.copy().roughening == p.roughening and b0.copy().roughening == 0.0


def test_roughening_lets_the_support_catch_up_with_the_true_state():
    """The mechanism of the replays below, without a controller: after a measurement far in
    the tail (the replayed 774749411: noise -3.7 sd at the first measurement) the belief's
    support ends 0.9 m short of the true state, and both drive towards the light for 2.8 s.
    The plain filter can only pile up on its outermost particles (their copies move by the
    process noise, 4 mm per measurement), so the true state stays outside the support in every
    run; roughened copies spread past the edge (by a fraction of the 2 m spread per
    measurement) and the measurements pull the cloud over the true state."""
    inside = {}
    shipped = bc.make("lightdark").roughening
    for r in (0.0, shipped):
        p = bc.make("lightdark", roughening=r)
        hits = []
        for seed in range(20):
            rng = np.random.default_rng(seed)
            x = np.array([-1.3])
            b = ParticleBelief(p, rng.uniform(-10.0, -2.2, (1000, 1)), np.random.default_rng(100 + seed))
            u = np.array([3.0])
            for _ in range(14):
                for _ in range(10):
                    x = em_step(p, x[None], u, p.dt, rng)[0]
                    b.propagate(u)
                b.update(p.measure(x[None], rng)[0])
            hits.append(b.X[:, 0].min() <= x[0] <= b.X[:, 0].max())
        inside[r] = float(np.mean(hits))
    assert inside[0.0] == 0.0                        # the plain filter never recovers
    assert inside[shipped] >= 0.4                    # (measured: 0.55 at 0.25, 1.0 at 0.5)


#: formerly failing episodes of tuning seeds (`episode_seeds(S, 100)`), bootstrap filter
#: (roughening 0): both belief "localised" metres from the true state and entered the
#: unsafe set (S = 6000: 774749411; S = 6400: 3169321347 localised 0.8 m off, safe, timed
#: out of the goal)
FORMER_FAILURES = [774749411, 3169321347]


@pytest.mark.parametrize("seed", FORMER_FAILURES)
def test_formerly_failing_lightdark_episode_now_reaches_the_goal(seed):
    p = bc.make("lightdark")
    tr = bc.simulate(p, "ours", seed=seed)
    assert tr.metrics.reached and tr.metrics.avoided and tr.metrics.success
    # the final belief is right about where the robot is (the failure was a wrong belief)
    assert abs(tr.mean[-1, 0] - tr.true_state[-1, 0]) < p.eps
    # the same start with the plain bootstrap filter is the failure this guards against
    tr0 = bc.simulate(bc.make("lightdark", roughening=0.0), "ours", seed=seed)
    assert not tr0.metrics.success
    assert abs(tr0.mean[-1, 0] - tr0.true_state[-1, 0]) > p.eps
