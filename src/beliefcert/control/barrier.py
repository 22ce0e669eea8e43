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
   entries of ``sigma sigma^T``.  `rcbf_rows` gives the rows in both forms.  Where the
   barrier is a compiled geometry tree the tree's code is embedded in the rows kernel (one
   pass: field, drift, rows; `_Fused`), with the same numbers.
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
  earlier infeasible step; C stays > 0 until the next measurement resets the history).

Too few particles: with ``p > N`` (N below ``min_particles``, about (1 - delta_bar_a) /
delta_bar_a) no step could ever be certified (C = +inf), so `constraints`, `certify` and
`preview` refuse such a belief with `InvalidParameterError` stating the number of particles
needed and the smallest risk that N particles support (`select` still reports ``C = inf``).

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

import numba
import numpy as np

from ..conformal import conformal_rank
from .. import spec
from ..errors import InvalidParameterError, NonFiniteError
from ..geometry_kernel import PARALLEL_MIN as _PARALLEL_MIN
from ..problem import fast_path, marked_tree_trace, per_particle
from .qp import solve_safety_qp
from .options import MAX_GAMMA, MAX_INTERVALS, RefBCBFOptions  # noqa: F401  (re-exported)
from .types import ControlStack, SafeAction

__all__ = ["BeliefCBF", "FilterConstraints", "linear_alpha", "make_ref_bcbf", "mission_risk",
           "rcbf_rows"]

#: default slope of the class-kappa function alpha_3(h) = gamma h of Def. RCBF
DEFAULT_GAMMA = spec.DEFAULT_GAMMA
# MAX_GAMMA (largest accepted gamma) and MAX_INTERVALS (largest M of a mission risk) are
# declared with the options in `beliefcert.control.options`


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


def _min_particles(delta_bar: float) -> int:
    """The least N with ``conformal_rank(N, delta_bar) <= N`` (about (1 - delta)/delta)."""
    N = max(1, int(math.ceil((1.0 - delta_bar) / delta_bar - 1e-9)))
    while N > 1 and conformal_rank(N - 1, delta_bar) <= N - 1:
        N -= 1
    while conformal_rank(N, delta_bar) > N:
        N += 1
    return N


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


def _problem_alpha(problem, alpha):
    """``alpha`` as given, or the problem's ``cbf_gamma`` (else `DEFAULT_GAMMA`) when None
    (`beliefcert.spec.cbf_gamma`)."""
    return spec.cbf_gamma(problem, alpha)


def _as_alpha(alpha) -> Callable[[np.ndarray], np.ndarray]:
    if isinstance(alpha, (int, float)) and not isinstance(alpha, bool):
        return linear_alpha(alpha)
    if callable(alpha):
        return alpha
    raise InvalidParameterError(f"alpha must be a positive number (gamma) or a callable, got {alpha!r}")


# ------------------------------------------------------------------ rows of Eq. ConformalQP
# The rows are assembled by one compiled pass over the particles.  A kernel with run-time
# loops over n, m, q spends most of its time in loop overhead (these loops have 1-4
# iterations); the kernel is therefore generated for the problem's structure -- the
# dimensions and the sparsity patterns of G, sigma and sigma sigma^T, values passed as arrays
# -- and compiled once per structure and process (about 0.8 s), which made the rows about
# 4x faster on the space structure (micro-benchmark, 8000 particles: 35-40 vs 160 us).
_KERNELS: dict = {}


def _sum(terms: list[str]) -> str:
    return " + ".join(terms) if terms else "0.0"


def _kernel_source(n: int, m: int, G_nz, sig_nz, S_nz, var_g: bool, linear: bool,
                   has_trace: bool = False) -> str:
    gf = _sum([f"grad[i, {j}] * f[i, {j}]" for j in range(n)])
    cols = sorted({c for _, c, _ in sig_nz})
    t_lines = [f"        t{c} = " + _sum([f"grad[i, {j}] * sigv[{e}]" for j, cc, e in sig_nz if cc == c])
               for c in cols]
    s2 = _sum([f"t{c} * t{c}" for c in cols])
    # with `barrier_with_trace` the problem hands over tr(sigma sigma^T hess h) itself (1-D array)
    tr = "hess[i]" if has_trace else _sum(
        [f"{'2.0 * ' if a != b_ else ''}Sv[{e}] * hess[i, {a}, {b_}]" for a, b_, e in S_nz])
    a_h = "gamma * hi" if linear else "aval[i]"
    a_n = "-gamma * hi" if linear else "aneg[i]"
    if var_g:
        a_lines = [f"        A[k, {c}] = -gG[i, {c}] * sc" for c in range(m)]
    else:
        a_lines = [f"        A[k, {c}] = -(" + _sum([f"grad[i, {j}] * Gv[{e}]" for j, cc, e in G_nz if cc == c])
                   + ") * sc" for c in range(m)]
    body = [
        "def kernel(xi, thr, h, grad, hess, f, gG, Gv, sigv, Sv, gamma, aval, aneg, scaled, A, b, index):",
        "    k = 0",
        "    nu = 0",
        "    for i in range(h.shape[0]):",
        "        if xi[i] < thr:",
        "            continue",
        "        hi = h[i]",
        f"        gf = {gf}",
        *t_lines,
        f"        s2 = {s2}",
        f"        tr = {tr}",
        "        if hi > 0.0:",
        f"            a_h = {a_h}",
        "            if scaled:",
        "                sc = 1.0",
        "                b[k] = hi * hi * a_h + gf - s2 / hi + 0.5 * tr",
        "            else:",
        "                sc = 1.0 / (hi * hi)",
        "                b[k] = a_h + (gf - s2 / hi + 0.5 * tr) * sc",
        "        else:",
        "            nu += 1",
        "            sc = 1.0",
        f"            b[k] = gf + 0.5 * tr - ({a_n})",
        *a_lines,
        "        index[k] = i",
        "        k += 1",
        "    return k, nu",
    ]
    return "\n".join(body) + "\n"


def _compiled_kernel(key, source: str):
    kern = _KERNELS.get(key)
    if kern is None:
        ns: dict = {}
        exec(compile(source, f"<beliefcert.control.barrier rows kernel {key!r}>", "exec"), ns)
        kern = _KERNELS[key] = numba.njit(nogil=True)(ns["kernel"])
    return kern


def _fused_source(parts, n: int, m: int, G_nz, sig_nz, F_nz, cache: bool) -> str:
    """The rows kernel with the barrier tree's code embedded (`geometry_kernel.kernel_parts`).

    Per selected particle: the tree's straight-line code (h, grad h, tr(sigma sigma^T hess h)),
    the drift (inline from ``drift_matrix()`` when ``F_nz`` is not None, else read from
    ``f``), then the row by the same expressions as `_kernel_source` (linear alpha_3,
    constant G), so the rows are the same numbers as field + rows kernel, bit for bit.  Two
    functions: ``serial`` (one pass, unselected particles skipped before their field is
    computed) and ``parallel`` (``numba.prange`` over chunks of particles, each writing its
    rows from the offset ``offs[c]`` so that the rows keep the particles' order)."""
    pre, loads, body, h, g, T, _ = parts
    sig_t = sorted({c for _, c, _ in sig_nz})
    per = [*loads, *body, f"        r_h = {h}"]
    per += [f"        r_g{j} = {g[j]}" for j in range(n)]
    per.append(f"        r_tr = {T}")
    if F_nz is None:
        per += [f"        r_f{j} = f[i, {j}]" for j in range(n)]
    else:
        for j in range(n):
            t = [f"x{k} * Fv[{e}]" for jj, k, e in F_nz if jj == j]
            per.append(f"        r_f{j} = {_sum(t) if t else '0.0'}")
    per.append("        r_gf = " + _sum([f"r_g{j} * r_f{j}" for j in range(n)]))
    per += [f"        r_t{c} = " + _sum([f"r_g{j} * sigv[{e}]" for j, cc, e in sig_nz if cc == c])
            for c in sig_t]
    per += [
        "        r_s2 = " + _sum([f"r_t{c} * r_t{c}" for c in sig_t]),
        "        if want_h:",
        "            hout[k] = r_h",
        "        if r_h > 0.0:",
        "            r_ah = gamma * r_h",
        "            if scaled:",
        "                r_sc = 1.0",
        "                b[k] = r_h * r_h * r_ah + r_gf - r_s2 / r_h + 0.5 * r_tr",
        "            else:",
        "                r_sc = 1.0 / (r_h * r_h)",
        "                b[k] = r_ah + (r_gf - r_s2 / r_h + 0.5 * r_tr) * r_sc",
        "        else:",
        "            nu += 1",
        "            r_sc = 1.0",
        "            b[k] = r_gf + 0.5 * r_tr - (-gamma * r_h)",
        *[f"        A[k, {c}] = -(" + _sum([f"r_g{j} * Gv[{e}]" for j, cc, e in G_nz if cc == c])
          + ") * r_sc" for c in range(m)],
        "        index[k] = i",
        "        k += 1",
    ]
    args = "X, p, Sv, xi, thr, f, Fv, Gv, sigv, gamma, scaled, want_h, A, b, index, hout"
    src = ["# generated by beliefcert.control.barrier: BCBF rows with the barrier tree embedded",
           f"# n={n} m={m} G={G_nz!r} sigma={sig_nz!r} F={F_nz!r}",
           "import numba", "from math import exp, log, sqrt", "",
           f"@numba.njit(cache={cache}, nogil=True)", f"def serial({args}):", *pre,
           "    k = 0", "    nu = 0", "    for i in range(X.shape[0]):",
           "        if xi[i] < thr:", "            continue", *per, "    return k, nu", "", "",
           f"@numba.njit(cache={cache}, parallel=True)", f"def parallel({args}, bounds, offs, nus):", *pre,
           "    for c in numba.prange(bounds.shape[0] - 1):", "        k = offs[c]", "        nu = 0",
           "        for i in range(bounds[c], bounds[c + 1]):",
           "            if xi[i] < thr:", "                continue",
           *["    " + line for line in per], "        nus[c] = nu", "    return 0", "", "",
           "@numba.njit(cache=" + str(cache) + ", nogil=True)", "def counts(xi, thr, bounds, offs):",
           "    k = 0", "    for c in range(bounds.shape[0] - 1):", "        offs[c] = k",
           "        for i in range(bounds[c], bounds[c + 1]):",
           "            k += 1 if xi[i] >= thr else 0",
           "    offs[bounds.shape[0] - 1] = k", "    return k", ""]
    return "\n".join(src)


#: chunks per call of the parallel fused kernel (many more than threads: balance)
_CHUNKS = 64


class _Fused:
    """The rows kernel with the problem's compiled barrier tree embedded (`_fused_source`)."""

    def __init__(self, problem, cf, dyn: "_Dynamics", G_nz, sig_nz):
        from .. import geometry_kernel as gk

        n = int(problem.n)
        self.cf = cf
        F_nz = None
        self.Fv = _EMPTY1
        if fast_path(problem, "drift_matrix") is not None:
            F = np.asarray(problem.drift_matrix(), dtype=float)
            if F.shape != (n, n):
                raise InvalidParameterError(f"{problem.name}: drift_matrix() must be ({n}, {n}), got {F.shape}")
            Fj, Fk = np.nonzero(F)
            F_nz = tuple((int(j), int(k), e) for e, (j, k) in enumerate(zip(Fj, Fk)))
            self.Fv = np.ascontiguousarray(F[Fj, Fk])
        self.inline_drift = F_nz is not None
        parts = gk.kernel_parts(cf.expr, "trace", cf.S_nz)
        key = ("fused", cf.expr.structure(), cf.S_nz, n, dyn.m, G_nz, sig_nz, F_nz)
        kern = _KERNELS.get(key)
        if kern is None:
            kern = _KERNELS[key] = gk.load_source(
                lambda cache: _fused_source(parts, n, dyn.m, G_nz, sig_nz, F_nz, cache),
                ("serial", "parallel", "counts"), "BCBF rows", prefix="bcbf")
        self.serial, self.parallel, self.counts = kern


class _Dynamics:
    """What the rows need from the problem, cached once per filter, and the rows kernel.

    Row i (Def. RCBF with B = 1/h, scaled by h^2), for the particles with ``xi_i >= thr``:
    ``A_i = -grad h^T g``, ``b_i = h^2 alpha_3(h) + grad h . f - |sigma^T grad h|^2 / h +
    1/2 tr(sigma sigma^T hess h)``; the recovery row where ``h <= 0``.
    """

    def __init__(self, problem, alpha):
        self.problem = problem
        n, m = int(problem.n), int(problem.m)
        self.m = m
        self.var_g = problem.G is None
        self.linear = isinstance(alpha, linear_alpha)
        self.gamma = alpha.gamma if self.linear else 0.0
        self.alpha = alpha
        sigma = np.asarray(problem.sigma, dtype=float)
        if sigma.ndim != 2 or sigma.shape[0] != n:
            raise InvalidParameterError(f"{problem.name}: sigma must be (n, q), got {sigma.shape}")
        sj, sc = np.nonzero(sigma)
        self.sigv = np.ascontiguousarray(sigma[sj, sc])
        S = sigma @ sigma.T
        Sa, Sb = np.nonzero(np.triu(S))
        self.Sv = np.ascontiguousarray(S[Sa, Sb])
        if self.var_g:
            Gj = Gc = np.zeros(0, dtype=int)
            self.Gv = _EMPTY1
        else:
            G = np.asarray(problem.G, dtype=float)
            Gj, Gc = np.nonzero(G)
            self.Gv = np.ascontiguousarray(G[Gj, Gc])
        G_nz = tuple((int(j), int(c), e) for e, (j, c) in enumerate(zip(Gj, Gc)))
        sig_nz = tuple((int(j), int(c), e) for e, (j, c) in enumerate(zip(sj, sc)))
        S_nz = tuple((int(a), int(b), e) for e, (a, b) in enumerate(zip(Sa, Sb)))
        self.has_trace = fast_path(problem, "barrier_with_trace") is not None
        #: the compiled kernel of a declared geometry tree (`beliefcert.geometry_kernel`), used
        #: where the problem has no barrier_with_trace of its own (read once per filter)
        self.geometry = None
        if not self.has_trace and fast_path(problem, "barrier_geometry") is not None:
            from ..geometry_kernel import compiled_for

            self.geometry = compiled_for(problem)
            self.has_trace = True
        key = (n, m, G_nz, sig_nz, S_nz, self.var_g, self.linear, self.has_trace)
        self.kernel = _compiled_kernel(key, _kernel_source(n, m, G_nz, sig_nz, S_nz,
                                                           self.var_g, self.linear, self.has_trace))
        self.has_field = fast_path(problem, "barrier_all") is not None
        #: the rows kernel with the compiled barrier tree embedded (`_Fused`), where the field
        #: the filter uses is exactly that tree's compiled trace kernel (a declared geometry
        #: without barrier_with_trace, or a barrier_with_trace marked `geometry.tree_trace`
        #: on a frozen dataclass), alpha_3 is linear and G constant; None otherwise
        self.fused = None
        tree = self.geometry if self.geometry is not None else marked_tree_trace(problem)
        if tree is not None and self.linear and not self.var_g and tree.S_nz is not None:
            self.fused = _Fused(problem, tree, self, G_nz, sig_nz)

    def field(self, X):
        """(h, grad h, hess h) of the problem's barrier, in one pass where it has one.

        Where the problem offers ``barrier_with_trace(X) -> (h, grad, tr(sigma sigma^T hess))``
        the third entry is that trace (N,), which spares building the (N, n, n) Hessian; a
        problem that only declares ``barrier_geometry()`` gets the same from the tree's
        compiled kernel.  Order: barrier_with_trace, barrier_geometry, barrier_all, then the
        generic barrier / barrier_grad / barrier_hess."""
        p = self.problem
        if self.geometry is not None:
            return self.geometry.with_trace(X)
        if self.has_trace:
            h, g, T = p.barrier_with_trace(X)
            return (np.ascontiguousarray(h, dtype=float), np.ascontiguousarray(g, dtype=float),
                    np.ascontiguousarray(T, dtype=float))
        if self.has_field:
            h, g, H = p.barrier_all(X)
        else:
            h, g, H = p.barrier(X), p.barrier_grad(X), p.barrier_hess(X)
        return (np.ascontiguousarray(h, dtype=float), np.ascontiguousarray(g, dtype=float),
                np.ascontiguousarray(H, dtype=float))

    def rows(self, X, xi, thr: float, scaled: bool, want_h: bool = False):
        """(A, b, index, n_unsafe, h): the rows of the particles of X with ``xi >= thr``.

        ``h``: the barrier at the particles of the rows (k,) with ``want_h``, else None."""
        if self.fused is not None:
            return self._fused_rows(X, xi, thr, scaled, want_h)
        A, b, index, nu, h = self._rows(X, xi, thr, scaled)
        return A, b, index, nu, (h[index] if want_h else None)

    def _fused_rows(self, X, xi, thr, scaled, want_h):
        fz = self.fused
        X = fz.cf._points(X)
        N = X.shape[0]
        xi = np.ascontiguousarray(xi, dtype=float)
        f = _EMPTY2 if fz.inline_drift else np.ascontiguousarray(self.problem.drift(X), dtype=float)
        A = np.empty((N, self.m))
        b = np.empty(N)
        index = np.empty(N, dtype=np.int64)
        hout = np.empty(N if want_h else 0)
        args = (X, fz.cf.p, fz.cf.Sv, xi, float(thr), f, fz.Fv, self.Gv, self.sigv, float(self.gamma),
                bool(scaled), bool(want_h), A, b, index, hout)
        if N >= _PARALLEL_MIN:
            bounds = np.linspace(0, N, _CHUNKS + 1).astype(np.int64)
            offs = np.empty(_CHUNKS + 1, dtype=np.int64)
            nus = np.zeros(_CHUNKS, dtype=np.int64)
            k = fz.counts(xi, float(thr), bounds, offs)
            fz.parallel(*args, bounds, offs, nus)
            nu = int(nus.sum())
        else:
            k, nu = fz.serial(*args)
        return A[:k], b[:k], index[:k], int(nu), (hout[:k] if want_h else None)

    def _rows(self, X, xi, thr: float, scaled: bool):
        """field + rows kernel (the path without an embedded tree); h of all particles."""
        p = self.problem
        h, grad, hess = self.field(X)
        N = h.shape[0]
        f = np.ascontiguousarray(p.drift(X), dtype=float)
        gG = (np.ascontiguousarray(np.einsum("ni,nij->nj", grad, p.input_matrix(X)))
              if self.var_g else _EMPTY2)
        if self.linear:
            aval = aneg = _EMPTY1
        else:
            aval = np.ascontiguousarray(np.broadcast_to(self.alpha(np.maximum(h, 0.0)), (N,)), dtype=float)
            aneg = np.ascontiguousarray(np.broadcast_to(self.alpha(np.abs(h)), (N,)), dtype=float)
        A = np.empty((N, self.m))
        b = np.empty(N)
        index = np.empty(N, dtype=np.int64)
        k, nu = self.kernel(xi, float(thr), h, grad, hess, f, gG, self.Gv, self.sigv, self.Sv,
                            float(self.gamma), aval, aneg, bool(scaled), A, b, index)
        return A[:k], b[:k], index[:k], int(nu), h


_EMPTY1 = np.empty(0)
_EMPTY2 = np.empty((0, 0))


def rcbf_rows(problem, X, *, alpha=None, scaled: bool = True):
    """Stochastic RCBF rows ``A u <= b`` of Eq. ConformalQP for the particles ``X`` (N, n).

    ``scaled=False``: the condition of Def. RCBF exactly as written, with ``B = 1/h``:
    ``A = dB/dx g``, ``b = alpha_3(h) - dB/dx f - 1/2 tr(sigma^T d2B/dx2 sigma)``.
    ``scaled=True`` (what the filter uses): both sides multiplied by ``h^2 > 0`` (the same
    half-plane; entries stay O(1) as h -> 0).  Rows of particles with ``h <= 0`` are the
    recovery rows ``-grad h^T g u <= grad h . f + 1/2 tr(sigma^T hess h sigma) - alpha_3(-h)``
    in both forms.  ``alpha`` as in `BeliefCBF` (default: the problem's ``cbf_gamma``, else 10).
    Returns ``(A (N, m), b (N,), h (N,))``.
    """
    X = np.ascontiguousarray(X, dtype=float)
    dyn = _Dynamics(problem, _as_alpha(_problem_alpha(problem, alpha)))
    xi = np.zeros(X.shape[0])
    A, b, _, _, h = dyn.rows(X, xi, -math.inf, scaled, want_h=True)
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
        ``alpha_3(h) = gamma h`` (`linear_alpha`; default: the problem's ``cbf_gamma`` if it
        has one, else gamma = 10), or any vectorised callable
        ``h -> alpha_3(h)`` (strictly increasing, alpha_3(0) = 0, defined for h >= 0).

    The filter is stateless (no clock, no memory between calls); ``reset`` is a no-op.
    """

    def __init__(self, problem, *, delta_a_bar: float | None = None, delta_a: float | None = None,
                 horizon_intervals: int | None = None, alpha=None):
        if delta_a_bar is not None and delta_a is not None:
            raise InvalidParameterError("give either delta_a_bar (per interval) or delta_a (mission), not both")
        if horizon_intervals is not None and delta_a is None:
            raise InvalidParameterError("horizon_intervals needs delta_a (the mission risk)")
        M = None
        if delta_a is not None:
            M = horizon_intervals
            if M is None:
                M = max(1, int(round(problem.horizon / problem.meas_period)))
            dbar = mission_risk(delta_a, M)
        else:
            dbar = problem.delta_a_bar if delta_a_bar is None else delta_a_bar
            if isinstance(dbar, bool):
                raise InvalidParameterError(f"delta_a_bar must lie in (0, 1), got {dbar!r}")
            try:
                dbar = float(dbar)
            except (TypeError, ValueError):
                raise InvalidParameterError(f"delta_a_bar must lie in (0, 1), got {dbar!r}") from None
        if not (0.0 < dbar < 1.0):
            raise InvalidParameterError(f"delta_a_bar must lie in (0, 1), got {dbar!r}")
        self.problem = problem
        self.delta_a_bar = dbar
        self._mission = None if M is None else (float(delta_a), int(M))
        #: the fewest particles for which the conformal top-p exists (p <= N, Lemma 1); a
        #: belief with fewer is refused by `constraints` / `certify`
        self.min_particles = _min_particles(dbar)
        self.alpha = _as_alpha(_problem_alpha(problem, alpha))
        self._dyn = _Dynamics(problem, self.alpha)
        self._lo = np.ascontiguousarray(problem.u_low, dtype=float)
        self._hi = np.ascontiguousarray(problem.u_high, dtype=float)

    def __repr__(self) -> str:
        return (f"BeliefCBF({self.problem.name}, delta_a_bar={self.delta_a_bar:.4g}, "
                f"alpha={self.alpha!r})")

    def reset(self, problem, rng: np.random.Generator) -> None:
        """Nothing to reset: the filter keeps no state between calls."""

    # -------------------------------------------------------------- Algorithm 1, lines 3-6
    def _history(self, belief) -> np.ndarray:
        """xi (the scores are rho = -xi); pointwise h(x_t) if the belief keeps no history."""
        if not getattr(belief, "track_history", True):
            return np.asarray(per_particle(self.problem, "barrier", self.problem.barrier(belief.X),
                                           (belief.X.shape[0],)), dtype=float)
        xi = np.asarray(belief.xi, dtype=float)
        if np.isnan(xi).any():
            raise NonFiniteError("the history state xi of the belief holds NaN")
        return xi

    def _threshold(self, xi: np.ndarray) -> tuple[float, float, int]:
        """(x_p, C, p): the particles with xi >= x_p are the conformal top-p (Algorithm 1).

        ``rho_i = -xi_i``, ``p = ceil((N+1)(1 - delta_bar_a))``, ``C = rho_(p)`` (+inf when
        p > N: then every particle is selected).  The p-th smallest rho is minus the
        (N-p+1)-th largest xi, found by partial selection (``np.partition``, O(N)) without
        negating or sorting.
        """
        N = xi.shape[0]
        p = conformal_rank(N, self.delta_a_bar)
        if p > N:
            return -math.inf, math.inf, p
        x_p = float(np.partition(xi, N - p)[N - p]) if p < N else float(xi.min())
        return x_p, -x_p, p

    def select(self, belief) -> tuple[np.ndarray, float, int]:
        """Conformal top-p selection (Algorithm 1, lines 3-6): ``(index, C, p)``.

        ``index``: the particles with ``rho_i <= C`` in increasing order (ties at C are all
        kept; all particles when C = +inf).
        """
        xi = self._history(belief)
        x_p, C, p = self._threshold(xi)
        return np.flatnonzero(xi >= x_p), C, p

    def constraints(self, belief) -> FilterConstraints:
        """The top-p selection and the scaled RCBF rows of Eq. ConformalQP for a belief.

        When most particles are selected (p >= N/2, the usual case) the barrier is evaluated
        on all N particles and the kernel skips the others, which is cheaper than gathering
        the selected ones first.
        """
        xi = self._history(belief)
        if xi.shape[0] < self.min_particles:
            raise InvalidParameterError(self._too_few(xi.shape[0]))
        x_p, C, p = self._threshold(xi)
        X = belief.X
        if 2 * p >= X.shape[0]:
            A, b, index, nu, _ = self._dyn.rows(X, xi, x_p, True)
        else:
            sel = np.flatnonzero(xi >= x_p)
            A, b, index, nu, _ = self._dyn.rows(np.take(X, sel, axis=0), xi[sel], -math.inf, True)
            index = sel[index]
        return FilterConstraints(A, b, index, p, C, nu)

    def _too_few(self, N: int) -> str:
        """Why a belief of N particles can never be certified, and how to fix it."""
        need, d = self.min_particles, self.delta_a_bar
        d_min = 1.0 / (N + 1)
        if self._mission is not None:
            delta_a, M = self._mission
            src = f" (mission risk delta_a = {delta_a:g} over M = {M} intervals, Proposition 1)"
            fix = (f"a mission risk delta_a >= {-math.expm1(M * math.log1p(-d_min)):.4g} over M = {M}, "
                   f"fewer intervals (horizon_intervals), or the per-interval risk delta_a_bar >= {d_min:.4g}")
        else:
            src = ""
            fix = f"a per-interval risk delta_a_bar >= {d_min:.4g}"
        return (f"{self.problem.name}: the BCBF's per-interval risk delta_a_bar = {d:.4g}{src} needs "
                f"N >= {need} particles (conformal rank p = ceil((N+1)(1 - delta_a_bar)) <= N, "
                f"Lemma 1); the belief has N = {N}, so every step would be uncertified (bound "
                f"C = inf). Use at least {need} particles, or {fix}")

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
        elif not sol.modified or sol.active == 0:
            # no particle row active at the optimum: u is the box projection of u_nom
            status = "inactive"
        else:
            status = "optimal"
        return SafeAction(u=sol.u, status=status, p=con.p, bound=con.C, active=sol.active,
                          modified=sol.modified)

    def preview(self, belief, candidates) -> np.ndarray:
        """The inputs the filter would apply now to each of the candidate nominal inputs (K, m).

        One constraint build, K exact QPs; used by the BCLF conflict monitor to pick an
        information-gathering input the filter lets through.
        """
        con = self.constraints(belief)
        U = np.atleast_2d(np.asarray(candidates, dtype=float))
        return np.stack([solve_safety_qp(con.A, con.b, u, self._lo, self._hi).u for u in U])


# ------------------------------------------------------------------ controller stack
def make_ref_bcbf(problem, options: RefBCBFOptions | dict | None = None, /,
                  **values) -> ControlStack:
    """``ref+bcbf``: the reference controller on the belief mean behind the BCBF filter.

    ``options``: a `RefBCBFOptions` (or a dict), and/or its fields as keywords (validated).
    The simulator runs the filter at every fine step and holds the nominal (reference) input
    between information-gathering updates (Table comparison_detailed, column u_ref + BCBF).
    """
    o = RefBCBFOptions.build(options, **values)
    return ControlStack(name="ref+bcbf", filter=BeliefCBF(problem, **o.filter_kwargs()))
