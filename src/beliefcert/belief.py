"""Continuous-discrete particle-filter belief (Section "Belief Space Model").

Between measurements every particle follows the SDE with independent noise (Eq.
BeliefDynamics, integrated by Euler-Maruyama); at a measurement the particles are weighted by
the likelihood (Eq. Bayes, in log space) and resampled with the low-variance scheme, giving
the discrete map Delta of Eq. hybridsys.  A problem that declares ``roughening`` > 0
(`beliefcert.spec.roughening`; Lightdark) has its resampled particles jittered apart after
every resampling (`beliefcert.resampling.roughen`, Gordon et al. 1993; the regularised
particle filter's kernel, Musso et al. 2001), then passed through its walls (``constrain``).
The belief also carries the per-particle history state ``xi`` (running minimum of the barrier
h since the last measurement, Section "Belief Space Safety Filter") that the BCBF needs for
its horizon guarantee.

Impossible measurements
-----------------------
If every particle gives a measurement zero likelihood (all log-likelihoods -inf, e.g. a
perfect binary sensor firing where no particle is), Bayes' rule is undefined.  The update is
then *skipped*: the particles are kept as predicted, the history state is reset as after a
normal update, and the event is counted in ``n_recoveries`` (and returned in `UpdateInfo`).
This keeps the filter running and makes the event visible, rather than inventing particles.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from . import particle_stats, resampling, validate
from .conformal import goal_test, localization_radius, min_samples
from .errors import InvalidParameterError, NonFiniteError, require_finite
from .problem import ReachAvoidProblem, em_step, per_particle
from .spec import declared_dz, roughening


_DZ_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def measurement_dim(problem: ReachAvoidProblem) -> int:
    """The number dz of entries of one measurement of ``problem``.

    An integer attribute ``dz`` of the problem if it has one, else the width of one
    measurement of a sampled initial state, drawn with generators of their own (seed 0), so
    the belief's and the episode's random streams are untouched.  Cached per problem object.
    """
    try:
        return _DZ_CACHE[problem]
    except (KeyError, TypeError, ValueError):
        pass
    dz = declared_dz(problem)
    if dz is None:
        x = problem.sample_initial(1, np.random.default_rng(0))
        dz = np.asarray(problem.measure(x, np.random.default_rng(0))).reshape(1, -1).shape[1]
    dz = int(dz)
    try:
        _DZ_CACHE[problem] = dz
    except (TypeError, ValueError):   # a problem that cannot be weakly referenced: no cache
        pass
    return dz


def _time_step(dt) -> float:
    """A propagation step: a finite number > 0 (`InvalidParameterError` otherwise)."""
    if type(dt) is float and 0.0 < dt < math.inf:      # the hot path: one comparison
        return dt
    return validate.real("propagation step dt", dt, lo=0.0, lo_open=True)


#: why a log-likelihood of +inf is refused (`ParticleBelief.update`, the batched environment)
PLUS_INF = ("{}.log_likelihood returned +inf: a log-likelihood is finite or -inf (an impossible "
            "measurement), and +inf would make every weight NaN")


def wrong_dz(problem, dz: int, got: int) -> InvalidParameterError:
    """The error of a measurement that does not hold the problem's dz numbers."""
    return InvalidParameterError(f"measurement z must hold {dz} number(s) ({problem.name} "
                                 f"measures dz = {dz}), got {got}")


def _barrier(problem, X: np.ndarray) -> np.ndarray:
    """h of every particle, checked to be one number per particle (`per_particle`)."""
    return per_particle(problem, "barrier", problem.barrier(X), (X.shape[0],))


@dataclass(frozen=True)
class UpdateInfo:
    """What a measurement update did."""

    ess: float            #: effective sample size of the weights before resampling
    recovered: bool       #: True when the measurement was impossible and the update skipped
    log_evidence: float   #: log mean likelihood of the measurement (-inf when recovered)


class ParticleBelief:
    """N equally weighted particles (after each resampling) plus the history state xi.

    Parameters
    ----------
    problem : ReachAvoidProblem
    particles : (N, n) array
    rng : numpy Generator used for the process noise and the resampling offsets.
    track_history : keep xi = running min of h (needed by the BCBF; costs one barrier
        evaluation per propagation step).
    """

    _dz: int | None = None      #: measurement dimension (`measurement_dim`), found at the first update

    def __init__(self, problem: ReachAvoidProblem, particles: np.ndarray,
                 rng: np.random.Generator, *, track_history: bool = True):
        try:
            X = np.array(particles, dtype=float, order="C")
        except (TypeError, ValueError):
            raise InvalidParameterError(
                f"particles must be an (N, {problem.n}) array of numbers, got {type(particles).__name__}") from None
        if X.ndim != 2 or X.shape[1] != problem.n:
            raise InvalidParameterError(
                f"particles must have shape (N, {problem.n}), got {X.shape}")
        if X.shape[0] < 1:
            raise InvalidParameterError("a belief needs at least one particle")
        require_finite("particles", X)
        if not isinstance(rng, np.random.Generator):
            raise InvalidParameterError("rng must be a numpy.random.Generator")
        self.problem = problem
        self.X = X
        self.rng = rng
        self.track_history = track_history
        self._h = _barrier(problem, X) if track_history else None   # h at the current particles
        self.xi = self._h.copy() if track_history else np.full(X.shape[0], np.inf)
        self.n_updates = 0
        self.n_recoveries = 0
        #: roughening scale after each resampling (the problem's ``roughening``; 0: off)
        self.roughening = roughening(problem)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def initial(cls, problem: ReachAvoidProblem, rng: np.random.Generator,
                n_particles: int | None = None, *, track_history: bool = True) -> "ParticleBelief":
        """The problem's initial belief with ``n_particles`` (default problem.n_particles).

        Raises `InvalidParameterError` if N is too small for the conformal statements the
        problem asks for (N >= (1 - delta)/delta for delta_l and delta_a_bar, Lemma 1).
        """
        N = validate.count("n_particles", problem.n_particles if n_particles is None else n_particles)
        need = max(min_samples(problem.delta_l), min_samples(problem.delta_a_bar))
        if N < need:
            raise InvalidParameterError(
                f"{N} particles are too few for {problem.name}: delta_l={problem.delta_l} and "
                f"delta_a_bar={problem.delta_a_bar} need N >= {need} (Lemma 1)")
        return cls(problem, problem.sample_initial(N, rng), rng, track_history=track_history)

    def copy(self, rng: np.random.Generator | None = None) -> "ParticleBelief":
        """An independent copy (same particles and history), optionally with another rng."""
        b = ParticleBelief.__new__(ParticleBelief)
        b.problem, b.X, b.xi = self.problem, self.X.copy(), self.xi.copy()
        b._h = None if self._h is None else self._h.copy()
        b.rng = self.rng if rng is None else rng
        b.track_history = self.track_history
        b.n_updates, b.n_recoveries = self.n_updates, self.n_recoveries
        b._dz = self._dz
        b.roughening = self.roughening
        return b

    # ------------------------------------------------------------------ verbs
    def propagate(self, u, dt: float | None = None) -> None:
        """Euler-Maruyama step of every particle under input u (Eq. BeliefDynamics).

        ``u`` must have shape (m,) (a scalar is accepted when m = 1) and be finite; ``dt``
        (default: the problem's fine step) must be finite and > 0.  Anything else raises
        `InvalidParameterError` / `NonFiniteError` before a particle moves.
        """
        m = self.problem.m
        try:
            u = np.asarray(u, dtype=float)
        except (TypeError, ValueError):
            raise InvalidParameterError(f"input u must be an array of {m} numbers, got {u!r}") from None
        if u.shape != (m,):
            if m == 1 and u.size == 1:
                u = u.reshape(1)
            else:
                raise InvalidParameterError(f"input u must have shape ({m},), got shape {u.shape}")
        require_finite("input u", u)
        if dt is None:
            dt = self.problem.dt
        else:
            dt = _time_step(dt)
        self.X = em_step(self.problem, self.X, u, dt, self.rng)
        if self.track_history:
            self._h = _barrier(self.problem, self.X)
            np.minimum(self.xi, self._h, out=self.xi)

    def update(self, z) -> UpdateInfo:
        """Bayes weighting by p(z | x) in log space, then systematic resampling (Eq. Bayes),
        then roughening where the problem declares it (`beliefcert.resampling.roughen`).

        ``z`` must hold exactly dz finite numbers, dz being the problem's measurement
        dimension (`measurement_dim`; shape (dz,), or a scalar when dz = 1); an empty or
        wrongly sized measurement raises `InvalidParameterError` rather than being read in
        part.
        """
        try:
            z = np.asarray(z, dtype=float).ravel()
        except (TypeError, ValueError):
            raise InvalidParameterError(f"measurement z must be an array of numbers, got {z!r}") from None
        dz = self._dz
        if dz is None:
            dz = self._dz = measurement_dim(self.problem)
        if z.shape[0] != dz:
            raise wrong_dz(self.problem, dz, z.shape[0])
        require_finite("measurement z", z)
        ll = per_particle(self.problem, "log_likelihood", self.problem.log_likelihood(z, self.X),
                          (self.X.shape[0],))
        if np.isnan(ll).any():
            raise NonFiniteError(f"{self.problem.name}.log_likelihood returned NaN")
        lmax = float(ll.max())
        if lmax == math.inf:
            raise NonFiniteError(PLUS_INF.format(self.problem.name))
        self.n_updates += 1
        if lmax == -math.inf:
            self.n_recoveries += 1
            if self.track_history:
                self.xi = self._h.copy()
            return UpdateInfo(ess=0.0, recovered=True, log_evidence=-math.inf)
        w = np.exp(ll - lmax)
        sw = float(w.sum())
        ess = sw * sw / float(np.dot(w, w))
        if self.roughening > 0.0:
            # roughening (the problem's declaration): jitter the copies apart, then the walls;
            # the history state restarts at h of the jittered particles
            idx = resampling.systematic(w, self.rng)
            self.X = np.ascontiguousarray(per_particle(self.problem, "constrain", self.problem.constrain(
                resampling.roughen(np.take(self.X, idx, axis=0), self.roughening, self.rng)),
                self.X.shape), dtype=float)
            if self.track_history:
                self._h = _barrier(self.problem, self.X)
                self.xi = self._h.copy()
        elif (self.track_history and isinstance(self._h, np.ndarray) and self._h.dtype == np.float64
                and self._h.shape == w.shape):
            # xi restarts at h of the resampled particles (h was computed at propagation):
            # the indices, the rows and h gathered in one compiled pass
            self.X, self._h, self.xi = resampling.systematic_gather(w, self.rng, self.X, self._h)
        else:
            idx = resampling.systematic(w, self.rng)
            self.X = np.take(self.X, idx, axis=0)
            if self.track_history:
                self._h = np.take(self._h, idx)
                self.xi = self._h.copy()
        return UpdateInfo(ess=ess, recovered=False,
                          log_evidence=lmax + math.log(sw / w.shape[0]))

    # ------------------------------------------------------------------ summaries
    @property
    def N(self) -> int:
        return self.X.shape[0]

    @property
    def mean(self) -> np.ndarray:
        """``X.mean(axis=0)`` (compiled, the same numbers: `beliefcert.particle_stats`)."""
        return particle_stats.column_mean(self.X)

    @property
    def std(self) -> np.ndarray:
        """``X.std(axis=0)``, the empirical standard deviation of each coordinate (compiled,
        the same numbers)."""
        return particle_stats.column_std(self.X)

    @property
    def cov(self) -> np.ndarray:
        return np.atleast_2d(np.cov(self.X, rowvar=False))

    def localization_radius(self) -> float:
        """eps_hat(b) over the problem's localisation coordinates."""
        return localization_radius(self.X, self.problem.delta_l, self.problem.loc_dims, strict=False)

    def uncertainty(self) -> float:
        """R_eps(b) = eps_hat(b) - eps."""
        return self.localization_radius() - self.problem.eps

    def in_goal_set(self) -> bool:
        """b in S_b: R_eps(b) <= 0 and goal_margin(mean) >= eps."""
        return goal_test(self.problem, self.mean, self.uncertainty())

    def __repr__(self) -> str:
        return f"ParticleBelief({self.problem.name}, N={self.N}, mean={np.round(self.mean, 3)})"
