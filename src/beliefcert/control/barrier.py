"""Belief control barrier function: the horizon safety filter (Algorithm 1, Eq. ConformalQP).

Reference: ``../shared/paper/reach_avoid_belief_control.tex``, Section "Belief Space Safety
Filter" (Eq. jointCC .. Eq. ConformalQP, Algorithm 1, Theorem BCBFQP, Assumption transition,
Proposition 1) and Section "Stochastic Control Barrier Functions" (Def. RCBF, Thm. SCBF).

One call of `BeliefCBF.certify` (at every fine step, e.g. 50 Hz):

1. **Scores** (Eq. nonconformityBCBF): ``rho_i = -xi_i`` from the belief's history state
   ``xi_i = min h(x_i(tau))`` over the current measurement interval.
2. **Conformal top-p** (Lemma 1, Algorithm 1 lines 4-6): ``p = ceil((N+1)(1 - delta_bar_a))``,
   ``C = rho_(p)`` (+inf when p > N) and the particles with ``rho_i <= C`` (ties at C are all
   kept, as in the text "all top-p particles for which rho <= C"; a tie only adds rows).
   Partial selection (``np.partition``, O(N)), no sort.
3. **Per-particle stochastic RCBF rows** (Def. RCBF with ``B = 1/h``), written as
   ``A u <= b``.  With ``dB = -grad h / h^2`` and ``d2B = 2 grad h grad h^T / h^3 - hess h / h^2``
   the condition ``dB (f + G u) + 1/2 tr(sigma^T d2B sigma) <= alpha_3(h)`` multiplied by
   ``h^2 > 0`` (same half-plane, better conditioned) reads::

       -(grad h^T G) u  <=  h^2 alpha_3(h) + grad h . f - |sigma^T grad h|^2 / h + 1/2 tr(sigma^T hess h sigma)

   computed for all selected particles at once (matrix products / einsum, no Python loop);
   ``tr(sigma^T hess sigma) = sum_ab (sigma sigma^T)_ab hess_ab`` uses only the non-zero
   entries of ``sigma sigma^T``.  `rcbf_rows` gives the rows in both forms.
4. **QP** (Eq. ConformalQP): ``min ||u - u_nom||^2`` over the input box subject to the rows,
   solved exactly by `beliefcert.control.qp.solve_safety_qp` (closed form for m = 1, compiled
   2-D working-set method for m = 2, daqp for m >= 3).

Guarantee (Theorem BCBFQP): if at every step of an interval ``I = [t_k, t_k+1)`` the QP is
feasible and ``C <= 0``, then ``Pr[x_t not in S_a for all t in I] >= 1 - delta_bar_a``, under
Assumption 1 (the resampled particles are N i.i.d. draws of the belief) and in continuous
time (the RCBF argument of Thm. SCBF; the simulator integrates with Euler-Maruyama steps).
Over M intervals Proposition 1 (with Assumption transition: a measurement update does not
turn C <= 0 into C > 0) gives ``(1 - delta_bar_a)^M``; `mission_risk` inverts it.

Statuses of the returned `SafeAction`:

* ``"inactive"``: certified, and the particle rows did not change the (box-clipped) nominal
  input -- the filter passes it through;
* ``"optimal"``: certified, the QP moved the input (the exact minimiser);
* ``"infeasible"``: no certificate at this step.  Either the QP is infeasible (then ``u`` is
  the solver's least-violation fallback: the box point minimising the worst normalised row
  violation, closest to ``u_nom`` among those), or the conformal bound is ``C > 0`` (some of the
  top-p particles already left the safe set in this interval, e.g. after a discrete jump or an
  earlier infeasible step; C stays > 0 until the next measurement resets the history), or
  ``p > N`` (too few particles for delta_bar_a, C = +inf: every particle is constrained).

Particles with ``h <= 0`` (already unsafe) cannot satisfy an RCBF: ``B = 1/h`` is undefined.
While at most ``N - p`` particles are unsafe they are never selected (their score
``rho = -xi >= -h >= 0`` ranks them last).  If selected anyway (then ``C >= 0``), their row is
replaced by the *recovery row* of a zeroing barrier, ``L h = grad h . (f + G u) +
1/2 tr(sigma^T hess h sigma) >= alpha_3(-h) > 0`` (the generator of h must push the particle
back out at rate alpha_3(|h|)), and the status is ``"infeasible"``.  When every particle is
unsafe the filter thus steers the belief out of the avoid set instead of passing ``u_nom``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..conformal import conformal_rank
from ..errors import InvalidParameterError, NonFiniteError
from .qp import solve_safety_qp
from .registry import Option
from .types import ControlStack, SafeAction

__all__ = ["BeliefCBF", "FilterConstraints", "linear_alpha", "make_ref_bcbf", "mission_risk",
           "rcbf_rows"]

#: default slope of the class-kappa function alpha_3(h) = gamma h of Def. RCBF
DEFAULT_GAMMA = 1.0


# ------------------------------------------------------------------ risk allocation
def mission_risk(delta_a: float, M: int) -> float:
    """Per-interval risk delta_bar_a = 1 - (1 - delta_a)^(1/M) (Proposition 1).

    Proposition 1 bounds the mission safety by ``(1 - delta_bar_a)^M``; setting it to
    ``1 - delta_a`` gives this value.  (The paper's text writes ``1 - delta_a^(1/M)``, a typo:
    that would be close to 1 for small delta_a.)  Computed with log1p/expm1 so that tiny
    risks keep their precision.
    """
    delta_a = float(delta_a)
    if not (0.0 < delta_a < 1.0):
        raise InvalidParameterError(f"delta_a must lie in (0, 1), got {delta_a!r}")
    if int(M) != M or int(M) < 1:
        raise InvalidParameterError(f"the number of intervals M must be a positive integer, got {M!r}")
    return float(-math.expm1(math.log1p(-delta_a) / int(M)))


# ------------------------------------------------------------------ class-kappa functions
class linear_alpha:
    """alpha_3(h) = gamma h, the class-kappa function of the reciprocal CBF of Clark (2021).

    With B = 1/h the RCBF condition then allows the (drift part of the) barrier to decrease at
    most as ``dh/dt >= -gamma h^3`` plus the Ito repulsion ``|sigma^T grad h|^2 / h``: fast far
    from the avoid set, vanishing near it.  ``gamma`` has units 1/(s [h]^2).
    """

    __slots__ = ("gamma",)

    def __init__(self, gamma: float = DEFAULT_GAMMA):
        gamma = float(gamma)
        if not (math.isfinite(gamma) and gamma > 0):
            raise InvalidParameterError(f"gamma of alpha_3 must be a positive number, got {gamma!r}")
        self.gamma = gamma

    def __call__(self, h: np.ndarray) -> np.ndarray:
        return self.gamma * h

    def __repr__(self) -> str:
        return f"linear_alpha({self.gamma!r})"


def _as_alpha(alpha) -> Callable[[np.ndarray], np.ndarray]:
    if isinstance(alpha, (int, float)) and not isinstance(alpha, bool):
        return linear_alpha(alpha)
    if callable(alpha):
        return alpha
    raise InvalidParameterError(f"alpha must be a positive number (gamma) or a callable, got {alpha!r}")


# ------------------------------------------------------------------ rows of Eq. ConformalQP
class _Dynamics:
    """Constants of the problem the rows need (cached once per filter)."""

    def __init__(self, problem):
        self.problem = problem
        self.G = None if problem.G is None else np.ascontiguousarray(problem.G, dtype=float)
        sigma = np.asarray(problem.sigma, dtype=float)
        self.sigma = sigma
        S = sigma @ sigma.T
        a, b = np.nonzero(S)
        if a.size <= problem.n:          # sparse sigma sigma^T: a few fancy-indexed columns
            self.S_idx = (a, b)
            self.S_val = S[a, b]
            self.S = None
        else:
            self.S_idx = self.S_val = None
            self.S = S
        cols = np.flatnonzero(np.any(sigma != 0.0, axis=1))
        self.sig_rows = cols             # state coordinates the noise enters
        self.sigma_r = np.ascontiguousarray(sigma[cols])
        self.has_field = callable(getattr(problem, "barrier_all", None))

    def field(self, X):
        p = self.problem
        if self.has_field:
            return p.barrier_all(X)
        return p.barrier(X), p.barrier_grad(X), p.barrier_hess(X)

    def terms(self, X, grad, hess):
        """(grad h^T G (N, m), grad h . f (N,), |sigma^T grad h|^2 (N,), tr(sigma^T hess sigma) (N,))."""
        p = self.problem
        if self.G is not None:
            gG = grad @ self.G
        else:
            gG = np.einsum("ni,nij->nj", grad, p.input_matrix(X))
        gf = np.einsum("ni,ni->n", grad, p.drift(X))
        sg = grad[:, self.sig_rows] @ self.sigma_r
        s2 = np.einsum("nq,nq->n", sg, sg)
        if self.S is None:
            a, b = self.S_idx
            tr = hess[:, a, b] @ self.S_val
        else:
            tr = np.einsum("nab,ab->n", hess, self.S)
        return gG, gf, s2, tr


def _rows(dyn: _Dynamics, X, h, grad, hess, alpha, scaled: bool):
    """(A, b, safe) of the RCBF rows; recovery rows where h <= 0 (see module docstring)."""
    gG, gf, s2, tr = dyn.terms(X, grad, hess)
    A = -gG
    safe = h > 0.0
    if safe.all():
        if scaled:       # h^2 * (Def. RCBF condition): -gG u <= h^2 a(h) + gf - s2/h + tr/2
            b = h * h * alpha(h) + gf - s2 / h + 0.5 * tr
        else:            # Def. RCBF as written: dB G u <= a(h) - dB f - 1/2 tr(sigma^T d2B sigma)
            inv2 = 1.0 / (h * h)
            A = A * inv2[:, None]
            b = alpha(h) + gf * inv2 - s2 * inv2 / h + 0.5 * tr * inv2
        return A, b, safe
    hs = np.where(safe, h, 1.0)
    rec = gf + 0.5 * tr - alpha(np.abs(h))            # recovery: -gG u <= gf + tr/2 - a(-h)
    if scaled:
        b = np.where(safe, hs * hs * alpha(hs) + gf - s2 / hs + 0.5 * tr, rec)
    else:
        inv2 = np.where(safe, 1.0 / (hs * hs), 1.0)
        A = A * inv2[:, None]
        b = np.where(safe, alpha(hs) + (gf - s2 / hs + 0.5 * tr) * inv2, rec)
    return A, b, safe


def rcbf_rows(problem, X, *, alpha=DEFAULT_GAMMA, scaled: bool = True):
    """Stochastic RCBF rows ``A u <= b`` of Eq. ConformalQP for the particles ``X`` (N, n).

    ``scaled=False``: the condition of Def. RCBF exactly as written, with ``B = 1/h``:
    ``A = dB/dx G``, ``b = alpha_3(h) - dB/dx f - 1/2 tr(sigma^T d2B/dx2 sigma)``.
    ``scaled=True`` (what the filter uses): both sides multiplied by ``h^2 > 0`` (the same
    half-plane; entries stay O(1) as h -> 0).  Rows of particles with ``h <= 0`` are the
    recovery rows ``-grad h^T G u <= grad h . f + 1/2 tr(sigma^T hess h sigma) - alpha_3(-h)``
    in both forms.  Returns ``(A (N, m), b (N,), h (N,))``.
    """
    X = np.ascontiguousarray(X, dtype=float)
    dyn = _Dynamics(problem)
    h, grad, hess = dyn.field(X)
    A, b, _ = _rows(dyn, X, h, grad, hess, _as_alpha(alpha), scaled)
    return A, b, h


# ------------------------------------------------------------------ the filter
@dataclass(frozen=True)
class FilterConstraints:
    """What the filter constrains at one step (Algorithm 1, lines 3-6 and the rows of the QP)."""

    A: np.ndarray          #: (k, m) scaled RCBF rows (recovery rows for unsafe particles)
    b: np.ndarray          #: (k,)
    index: np.ndarray      #: (k,) indices of the constrained particles in belief.X
    p: int                 #: conformal rank ceil((N+1)(1 - delta_bar_a)); k >= min(p, N) (ties)
    C: float               #: conformal bound rho_(p) of the history scores (+inf when p > N)
    n_unsafe: int          #: constrained particles with h <= 0 (recovery rows)

    @property
    def certified(self) -> bool:
        """Premise of Theorem BCBFQP at this step, except QP feasibility: C <= 0, no unsafe row."""
        return self.C <= 0.0 and self.n_unsafe == 0


class BeliefCBF:
    """The horizon BCBF safety filter (Algorithm 1): ``certify(belief, u_nominal) -> SafeAction``.

    Parameters
    ----------
    problem : ReachAvoidProblem
    delta_a_bar : per-interval avoid risk (default: ``problem.delta_a_bar``).
    delta_a, horizon_intervals : alternatively a mission risk over M intervals, converted by
        `mission_risk` (Proposition 1); M defaults to ``round(problem.horizon / meas_period)``.
    alpha : the class-kappa function alpha_3 of Def. RCBF; a number ``gamma`` means
        ``alpha_3(h) = gamma h`` (`linear_alpha`, default gamma = 1), or any vectorised callable
        ``h -> alpha_3(h)`` (strictly increasing, alpha_3(0) = 0, defined for h >= 0).

    The filter is stateless (no clock, no memory between calls); ``reset`` is a no-op.
    """

    def __init__(self, problem, *, delta_a_bar: float | None = None, delta_a: float | None = None,
                 horizon_intervals: int | None = None, alpha=DEFAULT_GAMMA):
        if delta_a_bar is not None and delta_a is not None:
            raise InvalidParameterError("give either delta_a_bar (per interval) or delta_a (mission), not both")
        if horizon_intervals is not None and delta_a is None:
            raise InvalidParameterError("horizon_intervals needs delta_a (the mission risk)")
        if delta_a is not None:
            M = horizon_intervals
            if M is None:
                M = max(1, int(round(problem.horizon / problem.meas_period)))
            dbar = mission_risk(delta_a, M)
        else:
            dbar = float(problem.delta_a_bar if delta_a_bar is None else delta_a_bar)
        if not (0.0 < dbar < 1.0):
            raise InvalidParameterError(f"delta_a_bar must lie in (0, 1), got {dbar!r}")
        self.problem = problem
        self.delta_a_bar = dbar
        self.alpha = _as_alpha(alpha)
        self._dyn = _Dynamics(problem)
        self._lo = np.ascontiguousarray(problem.u_low, dtype=float)
        self._hi = np.ascontiguousarray(problem.u_high, dtype=float)

    def __repr__(self) -> str:
        return (f"BeliefCBF({self.problem.name}, delta_a_bar={self.delta_a_bar:.4g}, "
                f"alpha={self.alpha!r})")

    def reset(self, problem, rng: np.random.Generator) -> None:
        """Nothing to reset: the filter keeps no state between calls."""

    # -------------------------------------------------------------- Algorithm 1, lines 3-6
    def _scores(self, belief) -> np.ndarray:
        xi = belief.xi
        if not getattr(belief, "track_history", True):
            # no history: pointwise scores -h(x_t) (the guarantee is then pointwise in time)
            xi = self.problem.barrier(belief.X)
        rho = np.negative(xi)
        if np.isnan(rho).any():
            raise NonFiniteError("the history state xi of the belief holds NaN")
        return rho

    def select(self, belief) -> tuple[np.ndarray | None, float, int]:
        """Conformal top-p selection on rho = -xi: ``(mask or None for all, C, p)``."""
        rho = self._scores(belief)
        N = rho.shape[0]
        p = conformal_rank(N, self.delta_a_bar)
        if p > N:
            return None, math.inf, p
        C = float(np.partition(rho, p - 1)[p - 1]) if p < N else float(rho.max())
        if C == math.inf:
            return None, C, p
        mask = rho <= C
        return mask, C, p

    def constraints(self, belief) -> FilterConstraints:
        """The top-p selection and the scaled RCBF rows of Eq. ConformalQP for a belief."""
        mask, C, p = self.select(belief)
        X = belief.X
        if mask is None:
            index = np.arange(X.shape[0])
            Xs = X
        else:
            index = np.flatnonzero(mask)
            Xs = X[index]
        h, grad, hess = self._dyn.field(Xs)
        A, b, safe = _rows(self._dyn, Xs, h, grad, hess, self.alpha, True)
        n_unsafe = int(safe.size - np.count_nonzero(safe))
        return FilterConstraints(A, b, index, p, C, n_unsafe)

    # -------------------------------------------------------------- the verb
    def certify(self, belief, u_nominal) -> SafeAction:
        """Algorithm 1: the input closest to ``u_nominal`` that satisfies the top-p RCBF rows.

        Returns a `SafeAction` with status ``"inactive"`` / ``"optimal"`` / ``"infeasible"``
        (module docstring), p = the conformal rank, bound = C, active = number of rows active
        at u, modified = whether u differs from ``u_nominal``.
        """
        con = self.constraints(belief)
        sol = solve_safety_qp(con.A, con.b, u_nominal, self._lo, self._hi)
        if sol.status != "optimal" or not con.certified:
            status = "infeasible"
        elif not sol.modified or np.array_equal(
                sol.u, np.clip(np.asarray(u_nominal, dtype=float).reshape(-1), self._lo, self._hi)):
            status = "inactive"
        else:
            status = "optimal"
        return SafeAction(u=sol.u, status=status, p=con.p, bound=con.C, active=sol.active,
                          modified=sol.modified)


# ------------------------------------------------------------------ controller stack
def make_ref_bcbf(problem, *, delta_a_bar: float | None = None, delta_a: float | None = None,
                  horizon_intervals: int | None = None, gamma: float = DEFAULT_GAMMA) -> ControlStack:
    """``ref+bcbf``: the reference controller on the belief mean behind the BCBF filter.

    The simulator runs the filter at every fine step and holds the nominal (reference) input
    between information-gathering updates (Table comparison_detailed, column u_ref + BCBF).
    """
    filt = BeliefCBF(problem, delta_a_bar=delta_a_bar, delta_a=delta_a,
                     horizon_intervals=horizon_intervals, alpha=gamma)
    return ControlStack(name="ref+bcbf", filter=filt)


make_ref_bcbf.options = {
    "delta_a_bar": Option(float, None, "per-interval avoid risk (default: the problem's, 0.01 or 0.1 on bumper)"),
    "delta_a": Option(float, None, "mission avoid risk; converted per interval by Proposition 1 "
                                   "(exclusive with delta_a_bar)"),
    "horizon_intervals": Option(int, None, "number M of measurement intervals for delta_a "
                                           "(default: horizon / meas_period)"),
    "gamma": Option(float, DEFAULT_GAMMA, "slope of the class-kappa alpha_3(h) = gamma h of the RCBF"),
}
