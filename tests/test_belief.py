"""Particle belief: resampling is unbiased, propagation follows the SDE, edge cases are handled."""
import numpy as np
import pytest

import beliefcert as bc
from beliefcert import resampling
from beliefcert.errors import InvalidParameterError, NonFiniteError


def test_systematic_resampling_is_unbiased():
    rng = np.random.default_rng(0)
    w = rng.random(20) ** 3
    w /= w.sum()
    N, trials = 20, 20000
    counts = np.zeros(20)
    for _ in range(trials):
        counts += np.bincount(resampling.systematic(w, rng), minlength=20)
    expected = N * w
    mean = counts / trials
    # each count is floor or ceil of N w_i, so the Monte Carlo error is at most 0.5/sqrt(trials)
    assert np.all(np.abs(mean - expected) < 4 * 0.5 / np.sqrt(trials) + 1e-9)


def test_systematic_counts_are_floor_or_ceil():
    rng = np.random.default_rng(1)
    w = rng.random(50)
    w /= w.sum()
    for _ in range(50):
        c = np.bincount(resampling.systematic(w, rng), minlength=50)
        assert np.all(c >= np.floor(50 * w) - 1e-9) and np.all(c <= np.ceil(50 * w) + 1e-9)
        assert c.sum() == 50


def test_propagation_matches_sde_moments():
    p = bc.make("antenna")
    b = bc.ParticleBelief(p, np.zeros((20000, 2)), np.random.default_rng(0), track_history=False)
    u = np.array([0.5, -0.25])
    for _ in range(50):
        b.propagate(u)
    T = 50 * p.dt
    assert np.allclose(b.mean, u * T, atol=4 * 0.04 * np.sqrt(T) / np.sqrt(20000) * 3)
    assert np.allclose(b.X.std(axis=0), 0.04 * np.sqrt(T), rtol=0.03)


def test_update_concentrates_on_the_likely_particles():
    p = bc.make("lightdark")
    rng = np.random.default_rng(0)
    b = bc.ParticleBelief.initial(p, rng, 20000)
    z = np.array([-3.0])
    ll = p.log_likelihood(z, b.X)
    w = np.exp(ll - ll.max())
    w /= w.sum()
    posterior_mean = float(w @ b.X[:, 0])
    prior_mean = float(b.X[:, 0].mean())
    info = b.update(z)
    assert not info.recovered and info.ess < 20000
    # the resampled particles estimate the Bayes posterior (Eq. Bayes) mean
    assert abs(b.mean[0] - posterior_mean) < 0.05
    assert abs(posterior_mean - prior_mean) > 0.5
    assert b.N == 20000


def test_history_state_is_running_min_and_reset_on_update():
    p = bc.make("lightdark")
    b = bc.ParticleBelief(p, np.full((200, 1), 5.0), np.random.default_rng(0))
    b.propagate(np.array([10.0]))   # moves right: h = 10 - x decreases
    h_mid = p.barrier(b.X)
    b.propagate(np.array([-10.0]))  # back left: h increases again, xi keeps the min
    assert np.allclose(b.xi, np.minimum(h_mid, p.barrier(b.X)))
    b.update(np.array([5.0]))
    assert np.allclose(b.xi, p.barrier(b.X))


def test_impossible_measurement_is_recovered_and_counted():
    p = bc.make("toy1d")
    X = np.full((500, 1), -0.8)                     # every particle far outside the sensor
    b = bc.ParticleBelief(p, X, np.random.default_rng(0))
    info = b.update(np.array([1.0]))                # ... but the sensor fires
    assert info.recovered and b.n_recoveries == 1
    assert np.isfinite(b.X).all() and np.allclose(b.X, -0.8)


def test_bad_input_raises():
    p = bc.make("lightdark")
    rng = np.random.default_rng(0)
    with pytest.raises(NonFiniteError):
        bc.ParticleBelief(p, np.array([[0.0], [np.nan]] * 60), rng)
    b = bc.ParticleBelief.initial(p, rng, 200)
    with pytest.raises(NonFiniteError):
        b.propagate(np.array([np.inf]))
    with pytest.raises(NonFiniteError):
        b.update(np.array([np.nan]))
    with pytest.raises(InvalidParameterError, match="shape"):
        bc.ParticleBelief(p, np.zeros((10, 2)), rng)
    with pytest.raises(InvalidParameterError, match="too few"):
        bc.ParticleBelief.initial(p, rng, 50)    # delta_l = 0.01 needs >= 99
