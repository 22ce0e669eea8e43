"""Conformal uncertainty quantification of particle beliefs (Lemma 1, Eq. localizability).

Lemma 1 (split conformal prediction): for k i.i.d. scores and a fresh exchangeable score Z,
``Pr[Z <= Z_(r)] >= 1 - delta`` with ``r = ceil((k + 1)(1 - delta))`` and ``Z_(k+1) = inf``.
By Assumption 1 the resampled particles are i.i.d. draws of the belief, so the scores of the
particles play the role of the calibration set.
"""
from __future__ import annotations

import math

import numpy as np

from . import particle_stats
from .errors import InvalidParameterError, require_finite


def _check_delta(delta: float, name: str = "delta") -> float:
    """A risk in the open interval (0, 1) (`InvalidParameterError` otherwise, NaN included)."""
    if type(delta) is float and 0.0 < delta < 1.0:        # the hot path
        return delta
    try:
        d = float(delta) if not isinstance(delta, (bool, str)) else math.nan
    except (TypeError, ValueError):
        d = math.nan
    if not (0.0 < d < 1.0):
        raise InvalidParameterError(f"{name} must lie in the open interval (0, 1), got {delta!r}")
    return d


def conformal_rank(k: int, delta: float) -> int:
    """r = ceil((k + 1)(1 - delta)), the 1-based rank of the conformal quantile (Lemma 1).

    A tiny tolerance guards against floating-point noise, e.g. (99 + 1)(1 - 0.01) evaluating
    to 99.00000000000001 and ceil giving 100.
    """
    delta = _check_delta(delta)
    x = (k + 1) * (1.0 - delta)
    return int(math.ceil(x - 1e-9 * max(1.0, x)))


def min_samples(delta: float) -> int:
    """The least k with a finite quantile: k >= (1 - delta) / delta (the text after Lemma 1)."""
    delta = _check_delta(delta)
    return int(math.ceil((1.0 - delta) / delta - 1e-9))


def conformal_quantile(scores, delta: float) -> float:
    """The r-th smallest of the scores with r = ceil((N+1)(1-delta)); +inf when r > N.

    Uses partial selection (``np.partition``, O(N)) rather than a full sort.
    """
    s = np.asarray(scores, dtype=float).ravel()
    require_finite("scores", s)
    r = conformal_rank(s.size, delta)
    if r > s.size:
        return math.inf
    return float(np.partition(s, r - 1)[r - 1])


def localization_scores(particles: np.ndarray, dims=None) -> np.ndarray:
    """rho(x) = ||x - E{x}||_2 for every particle (Eq. localizability), over ``dims``."""
    X = np.asarray(particles, dtype=float)
    if X.ndim == 1:
        X = X[:, None]
    if dims is not None:
        X = X[:, list(dims)]
    D = X - X.mean(axis=0)
    return np.sqrt(np.einsum("ni,ni->n", D, D))


def localization_radius(particles: np.ndarray, delta_l: float, dims=None, *,
                        strict: bool = True) -> float:
    """eps_hat(b): the conformal radius of the ball around the mean (Lemma 1 on rho).

    ``Pr[||x - E{x}|| <= eps_hat] >= 1 - delta_l``.  With ``strict=True`` too few particles
    for the requested delta_l (N < (1 - delta_l)/delta_l) raise `InvalidParameterError`; with
    ``strict=False`` the radius is +inf (no guarantee can be given).
    """
    delta_l = _check_delta(delta_l, "delta_l")
    X = np.asarray(particles, dtype=float)
    # the compiled scores (`beliefcert.particle_stats`, the same numbers) where they apply;
    # None for non-finite particles, which the numpy path below refuses
    fast = particle_stats.localization_scores(X, dims)
    if fast is None:
        require_finite("particles", X)
    N = X.shape[0]
    if strict and N < min_samples(delta_l):
        raise InvalidParameterError(
            f"{N} particles are too few for delta_l={delta_l}: Lemma 1 needs "
            f"N >= (1 - delta_l)/delta_l = {min_samples(delta_l)}")
    if fast is None:
        return conformal_quantile(localization_scores(X, dims), delta_l)
    r = conformal_rank(N, delta_l)       # (the scores of finite particles are finite)
    return math.inf if r > N else float(np.partition(fast, r - 1)[r - 1])


def uncertainty(particles: np.ndarray, eps: float, delta_l: float, dims=None) -> float:
    """R_eps(b) = eps_hat(b) - eps; R_eps(b) <= 0 certifies the eps-ball w.p. >= 1 - delta_l."""
    if not (np.isfinite(eps) and eps > 0):
        raise InvalidParameterError(f"eps must be a positive number, got {eps!r}")
    return localization_radius(particles, delta_l, dims) - float(eps)


def in_belief_goal(particles: np.ndarray, problem) -> bool:
    """Membership of the belief goal set S_b (Section "Belief Space Lyapunov Control").

    ``R_eps(b) <= 0`` and the eps-ball around the mean is inside S_g, checked with the
    problem's signed goal margin at the mean: ``goal_margin(mean) >= eps``.
    """
    X = np.asarray(particles, dtype=float)
    return goal_test(problem, X.mean(axis=0),
                     uncertainty(X, problem.eps, problem.delta_l, problem.loc_dims))


def goal_test(problem, mean: np.ndarray, R: float) -> bool:
    """S_b from a belief's mean (n,) and R_eps(b) already computed: ``R <= 0`` and
    ``goal_margin(mean) >= eps`` (the one test behind `in_belief_goal`,
    `ParticleBelief.in_goal_set` and the goal check of `beliefcert.sim.simulate`)."""
    if R > 0:
        return False
    return bool(problem.goal_margin(np.asarray(mean, dtype=float)[None])[0] >= problem.eps)


def top_p(scores, delta: float) -> tuple[np.ndarray, float, int]:
    """Conformal top-p selection (Algorithm 1, lines 3-6).

    Returns ``(idx, C, p)``: the indices of the p particles with the smallest scores,
    ``p = ceil((N+1)(1-delta))`` and the bound ``C = rho_(p)`` (+inf when p > N, in which case
    all N particles are returned).  Partial selection, O(N).
    """
    s = np.asarray(scores, dtype=float).ravel()
    require_finite("scores", s)
    N = s.size
    p = conformal_rank(N, delta)
    if p > N:
        return np.arange(N), math.inf, p
    idx = np.argpartition(s, p - 1)[:p]
    C = float(s[idx].max())
    return idx, C, p
