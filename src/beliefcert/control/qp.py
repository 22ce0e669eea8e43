"""Exact, fast solver of the safety-filter QP of the belief CBF (Eq. ConformalQP, Algorithm 1).

Algorithm 1 of the paper (``../shared/paper/reach_avoid_belief_control.tex``, "Horizon BCBF
Safety Filter") ends by solving the QP of Eq. ConformalQP: stay as close as possible to the
information-gathering input ``u^IG`` while every one of the top-``p`` particles satisfies its
stochastic RCBF condition.  Each particle contributes one linear row, so with ``u_nom = u^IG``

    min_u ||u - u_nom||^2   s.t.   A u <= b   (p rows),   lo <= u <= hi   (the input set U).

``p`` is the conformal rank ``ceil((N+1)(1-delta_a))``, i.e. up to the number of particles
(8000 on the space platform), and the filter runs at up to 50 Hz; the input has m = 1 or 2
components in every environment of the paper.  The solver is therefore specialised:

* **m = 1**: closed form.  Each row is a half-line ``u <= b_i/a_i`` or ``u >= b_i/a_i``;
  intersect them with the box and clip ``u_nom`` to the interval (empty -> infeasible).
* **m = 2**: a compiled (numba) *working-set cutting-plane* method, exact up to rounding.
  The optimum of a 2-D projection onto a polygon is ``u_nom``, the projection of ``u_nom`` onto
  one constraint line, or the intersection of two lines (box edges counted as rows).  Start at
  the projection of ``u_nom`` onto the box with the clipped bounds as working set ``W`` (at most
  two rows, the optimum of the QP restricted to ``W``).  Repeatedly scan all rows for the most
  violated one in normalised distance ``(A_i u - b_i)/||A_i||``; if none is violated (up to a
  relative tolerance of 2e-12) the iterate is optimal for the full problem, because it is
  optimal for a subset of the constraints and feasible for all.  Otherwise solve the QP on the
  at most three rows ``W + {j}`` exactly by enumerating its candidates (three line
  projections, three pairwise vertices; the feasible one of least cost is the optimum) and keep
  as new ``W`` only the one or two rows that define the new iterate.  The cost strictly
  increases at every step (the old iterate is the unique optimum of the relaxation and is cut
  off), so no working set repeats and the method terminates; in practice it takes 2-6 scans of
  the ``p`` rows, i.e. O(p) work, no O(p^2).  If the three-row sub-QP has no feasible
  candidate, those three rows are a certificate that the whole problem is infeasible.
  A (never observed) iteration limit or non-finite iterate hands the problem to daqp.
  The scans run over only the rows that can matter: an exact pre-screen (one pass) leaves
  out the rows that no iterate can violate or make active (every iterate lies within a
  distance D of the start point, the normalised residual is 1-Lipschitz; checked at every
  iterate, else the solve is redone over all rows), so the iterations and the answer are
  those of the method over all rows, bit for bit (`_qp2_kernel`, `_qp2_full`).
  Implementation notes for speed: rows are normalised lazily (the scan compares
  ``r_i > v * ||A_i||`` and divides only when the running maximum improves), ``A`` is read
  through a flat view (about 2x faster than ``A[i, k]`` in numba), finiteness is checked on
  the exponent bits, and nothing of size p is allocated except the row norms.
* **m >= 3**: the dual active-set solver ``daqp`` on row-normalised data.

Why not a generic solver: ``../shared/notes/measurements.md`` measured this exact problem.
proxsuite returned "solved" with answers off by 0.4-0.6 at its default tolerance and OSQP hit
its iteration limit at p = 10k with errors near 1e-2, so first-order / proximal methods are
unfit for a safety filter; daqp and quadprog are exact (agree to 1e-15) but 2-10x slower than
a compiled 2-D method (37/58/288 us for daqp vs 6/20/192 us at p = 100/1k/10k for the numba
prototype, matrices built per call), and a Python prefilter around them does not help.  This
implementation, on the 2-core development VM (``benchmarks/bench_qp.py``, solve only, RCBF
rows of a disc obstacle): 8 / 15 / 78 us at p = 100 / 1k / 10k against 29 / 57 / 310 us for
daqp, with answers equal to 1e-12; the whole filter tick including building the rows is
38 / 61 / 219 us against 60 / 104 / 455 us.

Infeasibility (the condition of Theorem BCBFQP fails) is an expected outcome, returned as
``status="infeasible"`` with a documented fallback input, never raised.  See
`solve_safety_qp` for the exact definition of the fallback.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..errors import BeliefCertError, InvalidParameterError, NonFiniteError, require_finite

__all__ = ["QPSolution", "solve_safety_qp"]

# --- tolerances -------------------------------------------------------------------------
#: feasibility tolerance of the 2-D sub-QPs, a normalised distance relative to 1 + |u|_inf;
#: the outer scan treats a row as violated above twice this value.
FEAS_TOL = 1e-12
#: a row counts as active when |A_i u - b_i| <= ACTIVE_TOL * ||A_i|| * (1 + |u|_inf).
ACTIVE_TOL = 1e-9
#: row i is a "zero row" when ||A_i|| * R <= ZERO_ROW_TOL * |b_i| (this includes A_i = 0),
#: R = ||max(|lo|, |hi|)||_2 the radius of the box: its line lies more than 1e13 box radii
#: away, so over the box it is exactly either always satisfied (b_i > 0) or never (b_i < 0).
#: The test is per row and invariant to rescaling a row, unlike a threshold relative to
#: the largest row norm (rows of the RCBF scale like 1/h^2 and may span many decades).
ZERO_ROW_TOL = 1e-13
#: two unit normals with |sin(angle)| below this are treated as parallel (no vertex).
PARALLEL_TOL = 1e-14
#: relative slack added to the least worst violation when polishing the infeasible fallback.
FALLBACK_SLACK = 1e-9
#: iteration cap of the 2-D working-set loop (never reached in tests; then daqp takes over).
MAX_ITER_2D = 500

# kernel exit codes
_OPTIMAL = 0        # optimal
_INFEASIBLE = 1     # geometric certificate: a sub-QP of <= 3 rows (or the 1-D interval) empty
_ZERO_ROW_BAD = 2   # only zero rows with b_i < 0 are violated; u solves the QP without them
_HAND_OVER = 3      # iteration cap or non-finite iterate: solve with daqp instead
_NONFINITE = 4      # NaN or inf in the input
_BAD_BOX = 5        # lo > hi somewhere

_BIG = 1.7976931348623157e308
_EXP_MASK = 0x7FF0000000000000   # exponent bits of a float64: all set for NaN and inf


@dataclass(frozen=True)
class QPSolution:
    """Result of `solve_safety_qp`.

    Attributes
    ----------
    u : (m,) the returned input: the optimum, or the fallback when infeasible.
    status : ``"optimal"`` or ``"infeasible"`` (then ``u`` is the fallback of `solve_safety_qp`).
    active : number of rows of ``A u <= b`` (box excluded) active at ``u``, i.e. with
        ``|A_i u - b_i| <= 1e-9 * ||A_i|| * (1 + |u|_inf)``; zero rows never count.
    max_violation : ``max(0, max_i (A_i u - b_i))`` at the returned ``u`` (raw units; 0 if p = 0).
    modified : whether ``u`` differs from ``u_nom`` (clipping ``u_nom`` to the box counts).
    """

    u: np.ndarray
    status: str
    active: int
    max_violation: float
    modified: bool


# ======================================================================================
# compiled kernels (all arguments are always passed positionally: leaving out default
# arguments of a jitted function costs ~200 us per call, see measurements.md)
# ======================================================================================

@numba.njit(cache=True)
def _check_vectors(u_nom, lo, hi):
    m = u_nom.shape[0]
    chk = 0.0
    for k in range(m):
        chk += (u_nom[k] - u_nom[k]) + (lo[k] - lo[k]) + (hi[k] - hi[k])
    if chk != 0.0:          # NaN when any entry is NaN or inf
        return _NONFINITE
    for k in range(m):
        if lo[k] > hi[k]:
            return _BAD_BOX
    return _OPTIMAL


@numba.njit(cache=True)
def _any_nonfinite(x):
    """True if the contiguous 1-D float64 array x holds NaN or inf (exponent bits all set)."""
    bits = x.view(np.int64)
    bad = False
    for i in range(bits.shape[0]):
        bad |= (bits[i] & _EXP_MASK) == _EXP_MASK
    return bad


@numba.njit(cache=True)
def _box_radius(lo, hi):
    r2 = 0.0
    for k in range(lo.shape[0]):
        v = max(abs(lo[k]), abs(hi[k]))
        r2 += v * v
    return math.sqrt(r2)


@numba.njit(cache=True)
def _mark_zero_rows(nrm, b, radius):
    """Zero rows (nrm_i * radius <= ZERO_ROW_TOL |b_i|) get norm +inf, so
    the scans never select them and they never count as active.  Also returns the range of
    the norms (for the over/underflow check) and whether a zero row has b_i < 0."""
    bad = False
    lo = np.inf
    hi = 0.0
    for i in range(nrm.shape[0]):
        n = nrm[i]
        if n < lo:
            lo = n
        if n > hi:
            hi = n
        if n * radius <= ZERO_ROW_TOL * abs(b[i]):
            nrm[i] = np.inf
            if b[i] < 0.0:
                bad = True
    return bad, lo, hi


@numba.njit(cache=True)
def _qp1_kernel(A, b, u_nom, lo, hi):
    """m = 1 closed form.  Returns (u, code, active, max_violation)."""
    code = _check_vectors(u_nom, lo, hi)
    if code != _OPTIMAL:
        return 0.0, code, 0, 0.0
    a = A.reshape(-1)
    p = a.shape[0]
    if _any_nonfinite(a) or _any_nonfinite(b):
        return 0.0, _NONFINITE, 0, 0.0
    radius = _box_radius(lo, hi)
    upper_rows = np.inf     # rows a > 0:  u <= b/a
    lower_rows = -np.inf    # rows a < 0:  u >= b/a
    zero_bad = False
    for i in range(p):
        ai = a[i]
        if abs(ai) * radius <= ZERO_ROW_TOL * abs(b[i]):
            if b[i] < 0.0:
                zero_bad = True
            continue
        q = b[i] / ai
        if ai > 0.0:
            if q < upper_rows:
                upper_rows = q
        elif q > lower_rows:
            lower_rows = q
    lower = max(lo[0], lower_rows)
    upper = min(hi[0], upper_rows)
    if lower <= upper:
        u = min(max(u_nom[0], lower), upper)
        code = _OPTIMAL
    elif lower - upper <= 2.0 * FEAS_TOL * (1.0 + max(abs(lower), abs(upper))):
        u = 0.5 * (lower + upper)
        code = _OPTIMAL
    else:
        # fallback: minimise max(u - upper_rows, lower_rows - u) over [lo, hi]
        if upper_rows < np.inf and lower_rows > -np.inf:
            u = 0.5 * (lower_rows + upper_rows)
        elif upper_rows < np.inf:
            u = lo[0]
        else:
            u = hi[0]
        u = min(max(u, lo[0]), hi[0])
        code = _INFEASIBLE
    if zero_bad and code == _OPTIMAL:
        code = _ZERO_ROW_BAD
    rmax = 0.0
    active = 0
    act = ACTIVE_TOL * (1.0 + abs(u))
    for i in range(p):
        r = a[i] * u - b[i]
        if r > rmax:
            rmax = r
        if abs(a[i]) * radius > ZERO_ROW_TOL * abs(b[i]) and abs(r) <= act * abs(a[i]):
            active += 1
    return u, code, active, rmax


@numba.njit(cache=True)
def _row(Af, b, nrm, p, k, lo, hi):
    """Normalised row k as (a0, a1, c) with a.u <= c; k >= p are the 4 box rows."""
    if k < p:
        n = nrm[k]
        return Af[2 * k] / n, Af[2 * k + 1] / n, b[k] / n
    j = k - p
    if j == 0:
        return 1.0, 0.0, hi[0]
    if j == 1:
        return -1.0, 0.0, -lo[0]
    if j == 2:
        return 0.0, 1.0, hi[1]
    return 0.0, -1.0, -lo[1]


@numba.njit(cache=True)
def _sub_qp(wa0, wa1, wc, nw, un0, un1):
    """Exact projection of u_nom onto <= 3 half-planes by candidate enumeration.

    Returns (found, y0, y1, mask) where mask is a bit set of the rows defining y.
    """
    best = np.inf
    by0 = un0
    by1 = un1
    mask = 0
    # projections onto one line (only rows violated by u_nom: multiplier d > 0)
    for s in range(nw):
        d = wa0[s] * un0 + wa1[s] * un1 - wc[s]
        if d <= 0.0:
            continue
        obj = d * d
        if obj >= best:
            continue
        y0 = un0 - d * wa0[s]
        y1 = un1 - d * wa1[s]
        tol = FEAS_TOL * (1.0 + max(abs(y0), abs(y1)))
        ok = True
        for t in range(nw):
            if t != s and wa0[t] * y0 + wa1[t] * y1 - wc[t] > tol:
                ok = False
                break
        if ok:
            best = obj
            by0 = y0
            by1 = y1
            mask = 1 << s
    # vertices of two non-parallel lines
    for s in range(nw):
        for t in range(s + 1, nw):
            det = wa0[s] * wa1[t] - wa1[s] * wa0[t]
            if abs(det) <= PARALLEL_TOL:
                continue
            y0 = (wc[s] * wa1[t] - wa1[s] * wc[t]) / det
            y1 = (wa0[s] * wc[t] - wc[s] * wa0[t]) / det
            obj = (y0 - un0) ** 2 + (y1 - un1) ** 2
            if obj >= best:
                continue
            tol = FEAS_TOL * (1.0 + max(abs(y0), abs(y1)))
            ok = True
            for q in range(nw):
                if q != s and q != t and wa0[q] * y0 + wa1[q] * y1 - wc[q] > tol:
                    ok = False
                    break
            if ok:
                best = obj
                by0 = y0
                by1 = y1
                mask = (1 << s) | (1 << t)
    return best < np.inf, by0, by1, mask


@numba.njit(cache=True)
def _scan2(Af, b, nrm, x0, x1, vtol):
    """Most violated row at x: max_i (A_i x - b_i)/||A_i|| if above vtol > 0, else (vtol, -1).

    Compares r_i > v * ||A_i|| instead of dividing every residual (divisions are slow and
    only needed when the running maximum improves); zero rows carry norm +inf.
    """
    vb = vtol
    jb = -1
    for i in range(b.shape[0]):
        r = Af[2 * i] * x0 + Af[2 * i + 1] * x1 - b[i]
        if r > vb * nrm[i]:
            vb = r / nrm[i]
            jb = i
    return vb, jb


@numba.njit(cache=True, inline="always")
def _working_set(Af, b, nrm, p, u_nom, lo, hi, max_iter, check, E, s0, s1):
    """The working-set iterations of the m = 2 method over the rows ``Af`` (flat), ``b``,
    ``nrm`` (p rows; the four box rows are indexed p..p+3), from the box projection of u_nom.

    ``check``: before each iteration, test that the rows screened out by `_screen_rows` stay
    neither violated nor active at the iterate (`_screen_holds` with E, s0, s1); where that
    fails, ``held`` is False and the caller solves over all rows instead.
    Returns (u0, u1, code, active, max_viol, iters, held); code is _OPTIMAL, _INFEASIBLE or
    _HAND_OVER (the zero-row verdict is the caller's)."""
    un0 = u_nom[0]
    un1 = u_nom[1]
    wa0 = np.empty(3)
    wa1 = np.empty(3)
    wc = np.empty(3)
    widx = np.empty(3, dtype=np.int64)
    nw = 0
    x0 = un0
    x1 = un1
    if un0 > hi[0]:
        x0 = hi[0]
        widx[nw] = p + 0
        nw += 1
    elif un0 < lo[0]:
        x0 = lo[0]
        widx[nw] = p + 1
        nw += 1
    if un1 > hi[1]:
        x1 = hi[1]
        widx[nw] = p + 2
        nw += 1
    elif un1 < lo[1]:
        x1 = lo[1]
        widx[nw] = p + 3
        nw += 1
    for k in range(nw):
        wa0[k], wa1[k], wc[k] = _row(Af, b, nrm, p, widx[k], lo, hi)

    code = _HAND_OVER
    it = 0
    while it < max_iter:
        if check and not _screen_holds(E, x0, x1, s0, s1):
            return x0, x1, code, 0, 0.0, it, False
        it += 1
        # most violated row (normalised distance), box rows last
        vb, jb = _scan2(Af, b, nrm, x0, x1, 2.0 * FEAS_TOL * (1.0 + max(abs(x0), abs(x1))))
        v = x0 - hi[0]
        if v > vb:
            vb = v
            jb = p
        v = lo[0] - x0
        if v > vb:
            vb = v
            jb = p + 1
        v = x1 - hi[1]
        if v > vb:
            vb = v
            jb = p + 2
        v = lo[1] - x1
        if v > vb:
            vb = v
            jb = p + 3
        if jb < 0:
            code = _OPTIMAL
            break
        widx[nw] = jb
        wa0[nw], wa1[nw], wc[nw] = _row(Af, b, nrm, p, jb, lo, hi)
        nw += 1
        found, y0, y1, mask = _sub_qp(wa0, wa1, wc, nw, un0, un1)
        if not found:
            code = _INFEASIBLE
            break
        if not (abs(y0) <= _BIG and abs(y1) <= _BIG):
            code = _HAND_OVER
            break
        x0 = y0
        x1 = y1
        k = 0
        for s in range(nw):
            if mask & (1 << s):
                widx[k] = widx[s]
                wa0[k] = wa0[s]
                wa1[k] = wa1[s]
                wc[k] = wc[s]
                k += 1
        nw = k
    # raw max residual and active count at the returned point
    rmax = 0.0
    active = 0
    act = ACTIVE_TOL * (1.0 + max(abs(x0), abs(x1)))
    for i in range(p):
        r = Af[2 * i] * x0 + Af[2 * i + 1] * x1 - b[i]
        if r > rmax:
            rmax = r
        if abs(r) <= act * nrm[i] and nrm[i] < np.inf:
            active += 1
    return x0, x1, code, active, rmax, it, True



@numba.njit(cache=True)
def _qp2_full(A, b, u_nom, lo, hi, max_iter):
    """m = 2 working-set cutting-plane method over all rows (the reference of `_qp2_kernel`,
    which runs the same iterations on the rows that can matter).
    Returns (u0, u1, code, active, max_viol, iters)."""
    code = _check_vectors(u_nom, lo, hi)
    if code != _OPTIMAL:
        return 0.0, 0.0, code, 0, 0.0, 0
    Af = A.reshape(-1)        # flat indexing is ~2x faster than A[i, k] here
    p = b.shape[0]
    if _any_nonfinite(Af) or _any_nonfinite(b):
        return 0.0, 0.0, _NONFINITE, 0, 0.0, 0
    nrm = np.empty(p)
    for i in range(p):
        a0 = Af[2 * i]
        a1 = Af[2 * i + 1]
        nrm[i] = math.sqrt(a0 * a0 + a1 * a1)
    radius = _box_radius(lo, hi)
    zero_bad, nmin, nmax = _mark_zero_rows(nrm, b, radius)
    if nmax > 1e150 or (nmin < 1e-150 and nmin != 0.0):   # squares may over/underflow
        for i in range(p):
            nrm[i] = math.hypot(Af[2 * i], Af[2 * i + 1])
        zero_bad, nmin, nmax = _mark_zero_rows(nrm, b, radius)

    x0, x1, code, active, rmax, it, _ = _working_set(Af, b, nrm, p, u_nom, lo, hi, max_iter,
                                                     False, 0.0, 0.0, 0.0)
    if code == _OPTIMAL and zero_bad:
        code = _ZERO_ROW_BAD
    return x0, x1, code, active, rmax, it


#: candidate rows of the screened 2-D solve: those within the guaranteed travel distance of
#: the iterates (see `_qp2_kernel`) times this factor, plus the margins below
SCREEN_FACTOR = 1.01
#: relative margin (of 1 + |b_i|/||A_i|| + ||x0||_1) that covers the rounding of the
#: normalised residuals at the start point (about 1e-15) many times over
SCREEN_MARGIN = 2e-9


@numba.njit(cache=True)
def _screen_distance(u_nom, lo, hi):
    """(s0, s1, D): the start point x0 (u_nom projected onto the box) and the bound D on
    ``||x - x0||`` over the iterates of a feasible problem (`_qp2_kernel`)."""
    un0 = u_nom[0]
    un1 = u_nom[1]
    s0 = min(max(un0, lo[0]), hi[0])
    s1 = min(max(un1, lo[1]), hi[1])
    d0 = max(abs(lo[0] - un0), abs(hi[0] - un0))
    d1 = max(abs(lo[1] - un1), abs(hi[1] - un1))
    return s0, s1, math.sqrt(d0 * d0 + d1 * d1) + math.sqrt((un0 - s0) ** 2 + (un1 - s1) ** 2)


@numba.njit(cache=True)
def _screen_constants(u_nom, lo, hi):
    """The constants of the row screen for u_nom and the box, as one array
    ``[s0, s1, radius, rad2, cut, cut2, x1n, mconst]`` (`_screen_row`)."""
    s0, s1, D = _screen_distance(u_nom, lo, hi)
    radius = _box_radius(lo, hi)
    x1n = abs(s0) + abs(s1)
    xinf = max(abs(s0), abs(s1))
    thr = -(SCREEN_FACTOR * D + 4.0 * ACTIVE_TOL * (1.0 + D + xinf) + SCREEN_MARGIN * (1.0 + D + x1n))
    mconst = SCREEN_MARGIN * (1.0 + x1n)
    cut = thr - mconst
    out = np.empty(8)
    out[0] = s0
    out[1] = s1
    out[2] = radius
    out[3] = radius * radius * (1.0 - 1e-10)
    out[4] = cut
    out[5] = cut * cut * (1.0 + 1e-12)
    out[6] = x1n
    out[7] = mconst
    return out


@numba.njit(cache=True, inline="always")
def _screen_row(a0, a1, bi, s0, s1, radius, rad2, cut2, x1n, mconst, E, Ec2):
    """The screen of one row (a0, a1) u <= bi with the constants ``sc`` (`_screen_constants`).

    Returns ``(kind, n, n2, E, Ec2)`` (the constants: `_screen_constants`): kind 0 = left out (E, the largest
    ``t = s_i(x0) + margin_i`` of a left-out row, updated), 1 = kept with norm n,
    2 = a zero row (kept with norm +inf, as `_qp2_full` marks it: never picked, never
    active, its residual counts in the max violation), 3 = a zero row with b < 0.

    A row is left out when ``rm = r + SCREEN_MARGIN |b_i| < cut n`` (then t < thr), tested
    on squares without a square root (cut < 0): ``rm < 0`` and ``rm^2 > cut^2 n^2 (1 +
    1e-12)``, the factor covering the rounding of the squares.  Norms (sqrt) are taken only
    for the rows kept, for the zero-row test where it can hold (``n2 rad2 <= (ZERO_ROW_TOL
    |b|)^2``, rad2 = radius^2 (1 - 1e-10)), and where the largest left-out t may improve
    (``rm^2 < Ec2 n^2``, Ec2 = (E - mconst)^2 (1 + 1e-12): a row with ``rm^2 >= Ec2 n^2`` has
    t <= E)."""
    n2 = a0 * a0 + a1 * a1
    zb = ZERO_ROW_TOL * abs(bi)
    if not (n2 * rad2 > zb * zb):          # a zero row is possible: the exact test
        n = math.sqrt(n2)
        if n * radius <= zb:
            return (3 if bi < 0.0 else 2), np.inf, n2, E, Ec2
    rm = a0 * s0 + a1 * s1 - bi + SCREEN_MARGIN * abs(bi)
    if rm < 0.0 and rm * rm > cut2 * n2:
        if rm * rm < Ec2 * n2 or E == -np.inf:
            n = math.sqrt(n2)
            t = (a0 * s0 + a1 * s1 - bi) / n + SCREEN_MARGIN * (1.0 + abs(bi) / n + x1n)
            if t > E:
                E = t
                Ec2 = (E - mconst) * (E - mconst) * (1.0 + 1e-12) if E < mconst else 0.0
        return 0, 0.0, n2, E, Ec2
    return 1, math.sqrt(n2), n2, E, Ec2


@numba.njit(cache=True)
def _screen_rows(Af, b, sc, Ac, bc, nc):
    """One pass over the rows: norms, zero rows, normalised residual at x0 = (sc[0], sc[1]).

    Copies, in their order, the rows that can matter at an iterate within distance D of x0
    (`_screen_row`) into ``Ac`` (flat), ``bc``, ``nc`` (norms; +inf for zero rows, which are
    always kept) and returns ``(k, E, zero_bad, n2min, n2max)``: the number kept, the largest
    ``s_i(x0) + margin_i`` of a row left out (-inf if none), whether a zero row has b < 0, and
    the range of the squared norms (sqrt is monotone: the range of the norms of
    `_mark_zero_rows` is their square roots)."""
    s0, s1, radius, rad2, cut2, x1n, mconst = sc[0], sc[1], sc[2], sc[3], sc[5], sc[6], sc[7]
    k = 0
    E = -np.inf
    Ec2 = 0.0
    zero_bad = False
    n2min = np.inf
    n2max = 0.0
    for i in range(b.shape[0]):
        a0 = Af[2 * i]
        a1 = Af[2 * i + 1]
        bi = b[i]
        kind, n, n2, E, Ec2 = _screen_row(a0, a1, bi, s0, s1, radius, rad2, cut2, x1n, mconst, E, Ec2)
        if n2 < n2min:
            n2min = n2
        if n2 > n2max:
            n2max = n2
        if kind == 0:
            continue
        if kind == 3:
            zero_bad = True
        Ac[2 * k] = a0
        Ac[2 * k + 1] = a1
        bc[k] = bi
        nc[k] = n
        k += 1
    return k, E, zero_bad, n2min, n2max


@numba.njit(cache=True)
def _screen_holds(E, x0, x1, s0, s1):
    """True when no row left out by `_screen_rows` (largest ``s_i(x0) + margin_i`` = E) is
    violated or active at x = (x0, x1): ``E + ||x - (s0, s1)|| + margins < 0`` (the normalised
    residual is 1-Lipschitz; the margins cover the active tolerance and the rounding)."""
    dist = math.sqrt((x0 - s0) ** 2 + (x1 - s1) ** 2)
    ax = max(abs(x0), abs(x1))
    return E + 1.000001 * dist + 2.0 * ACTIVE_TOL * (1.0 + ax) + SCREEN_MARGIN * (1.0 + abs(x0) + abs(x1)) < 0.0


@numba.njit(cache=True)
def _qp2_kernel(A, b, u_nom, lo, hi, max_iter):
    """m = 2 working-set method, the same iterations as `_qp2_full` on the rows that can matter.

    Exact pre-screen.  Every iterate x of the working-set method solves the QP on a subset of
    the rows, so ``||x - u_nom|| <= ||u* - u_nom|| <= D_u = max over the box of ||u - u_nom||``
    (u* the optimum, in the box) when the problem is feasible; with x0 the start point (u_nom
    projected onto the box) ``||x - x0|| <= D = D_u + ||u_nom - x0||``.  A row's normalised
    residual ``s_i(x) = (A_i x - b_i)/||A_i||`` is 1-Lipschitz in x, so a row with
    ``s_i(x0) < -D`` (by a margin) is neither violated nor active at any iterate: it is never
    picked by a scan (a row is picked only when violated), never counted as active and never
    raises the max violation.  One pass over the rows computes their norms, the zero-row marks
    and ``s_i(x0)``, and copies the other rows, in their order, into compact arrays; the
    iterations then scan only those (box rows indexed after them, as in `_qp2_full`), so they
    are the same iterations with the same numbers.  Before every scan the bound is checked at
    the actual iterate (``E + ||x - x0|| + margins < 0``, E the largest
    ``s_i(x0) + margin_i`` of a screened-out row); where it fails (only possible for an
    infeasible problem) or the norms need the hypot path, the whole solve is redone by
    `_qp2_full`.  Returns (u0, u1, code, active, max_viol, iters)."""
    code = _check_vectors(u_nom, lo, hi)
    if code != _OPTIMAL:
        return 0.0, 0.0, code, 0, 0.0, 0
    Af = A.reshape(-1)
    p = b.shape[0]
    if _any_nonfinite(Af) or _any_nonfinite(b):
        return 0.0, 0.0, _NONFINITE, 0, 0.0, 0
    sc = _screen_constants(u_nom, lo, hi)
    Ac = np.empty(2 * p)
    bc = np.empty(p)
    nc = np.empty(p)
    k, E, zero_bad, n2min, n2max = _screen_rows(Af, b, sc, Ac, bc, nc)
    return _qp2_screened(A, b, u_nom, lo, hi, max_iter, sc, Ac, bc, nc, k, E, zero_bad, n2min, n2max)


@numba.njit(cache=True)
def _qp2_screened(A, b, u_nom, lo, hi, max_iter, sc, Ac, bc, nc, k, E, zero_bad, n2min, n2max):
    """`_qp2_kernel` after its screen of the rows (`_screen_rows`); u_nom, lo, hi, A and b
    are checked (finite, lo <= hi) by the caller."""
    p = b.shape[0]
    nmin = math.sqrt(n2min)
    nmax = math.sqrt(n2max)
    if nmax > 1e150 or (nmin < 1e-150 and nmin != 0.0) or 2 * k > p:
        # squares may over/underflow (hypot norms), or screening saves little
        return _qp2_full(A, b, u_nom, lo, hi, max_iter)
    x0, x1, code, active, rmax, it, held = _working_set(Ac[:2 * k], bc[:k], nc[:k], k, u_nom, lo,
                                                        hi, max_iter, True, E, sc[0], sc[1])
    if not held or code == _HAND_OVER:
        # a screened-out row could matter at an iterate, or the iteration cap / a non-finite
        # iterate (the same outcome as _qp2_full, whose iterations these are; its last
        # iterate was not checked against the screen): solve over all rows
        return _qp2_full(A, b, u_nom, lo, hi, max_iter)
    if code == _OPTIMAL and zero_bad:
        code = _ZERO_ROW_BAD
    return x0, x1, code, active, rmax, it


# ======================================================================================
# Python layer
# ======================================================================================

def _as_vector(name: str, value, m: int) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(m, float(v))
    elif v.shape != (m,):
        raise InvalidParameterError(f"{name} must have shape ({m},), got {v.shape}")
    return v if v.flags.c_contiguous else np.ascontiguousarray(v)


_F64 = np.dtype(np.float64)


def _prepare(A, b, u_nom, lo, hi):
    """Validate shapes and convert to contiguous float64 arrays (finiteness: in the kernels)."""
    # fast path: float64 arrays of the right shapes and layout pass through untouched
    if (type(A) is np.ndarray and type(b) is np.ndarray and type(u_nom) is np.ndarray
            and type(lo) is np.ndarray and type(hi) is np.ndarray
            and A.dtype is _F64 and b.dtype is _F64 and u_nom.dtype is _F64
            and lo.dtype is _F64 and hi.dtype is _F64
            and A.ndim == 2 and b.ndim == 1 and u_nom.ndim == 1
            and A.shape[0] == b.shape[0] and u_nom.shape[0] == A.shape[1] >= 1
            and lo.shape == u_nom.shape and hi.shape == u_nom.shape
            and A.flags.c_contiguous and b.flags.c_contiguous and u_nom.flags.c_contiguous
            and lo.flags.c_contiguous and hi.flags.c_contiguous):
        return A, b, u_nom, lo, hi
    u_nom = np.asarray(u_nom, dtype=np.float64)
    if u_nom.ndim == 0:
        u_nom = u_nom.reshape(1)
    if u_nom.ndim != 1 or u_nom.shape[0] < 1:
        raise InvalidParameterError(f"u_nom must be a non-empty vector, got shape {u_nom.shape}")
    m = u_nom.shape[0]
    A = np.asarray(A, dtype=np.float64)
    if A.size == 0:
        A = A.reshape(0, m)
    if A.ndim != 2 or A.shape[1] != m:
        raise InvalidParameterError(f"A must have shape (p, {m}) to match u_nom, got {A.shape}")
    b = np.asarray(b, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] != A.shape[0]:
        raise InvalidParameterError(f"b must have shape ({A.shape[0]},) to match A, got {b.shape}")
    return (np.ascontiguousarray(A), np.ascontiguousarray(b), np.ascontiguousarray(u_nom),
            _as_vector("lo", lo, m), _as_vector("hi", hi, m))


def _make(u, status, active, max_violation, modified) -> QPSolution:
    """Fast constructor of the frozen `QPSolution` (fills ``__dict__`` directly, ~1 us less
    than the generated ``__init__`` with its five ``object.__setattr__`` calls)."""
    sol = object.__new__(QPSolution)
    sol.__dict__.update(u=u, status=status, active=active, max_violation=max_violation,
                        modified=modified)
    return sol


def _raise_input_error(code, A, b, u_nom, lo, hi):
    if code == _NONFINITE:
        for name, arr in (("A", A), ("b", b), ("u_nom", u_nom), ("lo", lo), ("hi", hi)):
            require_finite(name, arr)
        raise NonFiniteError("input holds non-finite values")  # pragma: no cover
    bad = np.flatnonzero(lo > hi)
    raise InvalidParameterError(
        f"lo > hi in component(s) {bad.tolist()}: lo={lo[bad].tolist()}, hi={hi[bad].tolist()}")


def _zero_rows(A, b, lo, hi):
    """(row norms, zero-row mask) by the ZERO_ROW_TOL rule (numpy version of the kernels)."""
    norms = np.sqrt(np.einsum("ij,ij->i", A, A))
    # squaring the raw entries overflows above ~1e154 (a huge row would get norm inf and be
    # dropped as 0 <= 0) and loses precision below ~1e-150; such rows (rare) get the norm
    # scaled by their largest entry (the 2-D kernel uses hypot for the same reason)
    odd = ~((norms > 1e-150) & (norms < 1e150))
    if odd.any():
        S = A[odd]
        scale = np.abs(S).max(axis=1)
        safe = np.where(scale > 0.0, scale, 1.0)
        S = S / safe[:, None]
        norms[odd] = scale * np.sqrt(np.einsum("ij,ij->i", S, S))
    radius = float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))))
    with np.errstate(over="ignore"):
        zero = norms * radius <= ZERO_ROW_TOL * np.abs(b)
    return norms, zero


def _metrics(A, b, u, lo, hi):
    """(active, max_violation) at u by the definitions of `QPSolution` (numpy version)."""
    if A.shape[0] == 0:
        return 0, 0.0
    r = A @ u - b
    norms, zero = _zero_rows(A, b, lo, hi)
    act = np.abs(r) <= ACTIVE_TOL * norms * (1.0 + np.abs(u).max())
    return int(np.count_nonzero(act & ~zero)), float(max(0.0, r.max()))


def _normalised_rows(A, b, lo, hi):
    """Row-normalised (A_hat, b_hat) of the non-zero rows and whether a zero row has b < 0."""
    if A.shape[0] == 0:
        return A, b, False
    norms, zero = _zero_rows(A, b, lo, hi)
    zero_bad = bool(np.any(zero & (b < 0.0)))
    nz = ~zero
    n = norms[nz]
    return A[nz] / n[:, None], b[nz] / n, zero_bad


def _daqp(Ah, bh, u_nom, lo, hi):
    """daqp on min 1/2 u'u - u_nom'u, lo <= u <= hi, Ah u <= bh.  Returns (x, exitflag)."""
    import daqp

    m = u_nom.shape[0]
    p = Ah.shape[0]
    H = np.eye(m)
    f = -u_nom
    bupper = np.concatenate([hi, bh])
    blower = np.concatenate([lo, np.full(p, -np.inf)])
    sense = np.zeros(m + p, dtype=np.intc)
    x, _fval, flag, _info = daqp.solve(H, f, np.ascontiguousarray(Ah), bupper, blower, sense)
    return np.asarray(x, dtype=np.float64), int(flag)


def _least_violation_2d(Ah, bh, lo, hi):
    """min_{lo<=u<=hi} max_i (Ah_i u - bh_i) for m = 2 by bisection on the relaxation t.

    {Ah u <= bh + t, box} is non-empty exactly for t >= t*, and the compiled 2-D kernel decides
    that exactly; so t* is bracketed between 0 (infeasible) and the worst violation at the
    clipped centre of the box (feasible) and halved until the bracket is below 1e-12 relative,
    well inside FALLBACK_SLACK.  About 45 compiled solves: milliseconds where the LP took ~20 ms
    at p ~ 8000.  Returns (t*, u*) with u* feasible for the relaxation t*."""
    c = 0.5 * (lo + hi)
    t_hi = float(np.max(Ah @ c - bh))
    t_lo = 0.0
    u_best = c.copy()
    for _ in range(200):
        if t_hi - t_lo <= 1e-12 * (1.0 + abs(t_hi)):
            break
        t = 0.5 * (t_lo + t_hi)
        u0, u1, code, _, _, _ = _qp2_kernel(Ah, bh + t, c, lo, hi, MAX_ITER_2D)
        if code == _OPTIMAL:
            t_hi, u_best = t, np.array([u0, u1])
        elif code == _INFEASIBLE:
            t_lo = t
        else:                           # pragma: no cover - kernel hand-over: use the LP
            return None
    return t_hi, u_best


def _least_violation(Ah, bh, lo, hi):
    """min_{lo<=u<=hi} max_i (Ah_i u - bh_i): bisection for m = 2, else an LP (scipy/HiGHS).

    Returns (t*, u*)."""
    if Ah.shape[1] == 2:
        res = _least_violation_2d(np.ascontiguousarray(Ah), np.ascontiguousarray(bh), lo, hi)
        if res is not None:
            return res
    from scipy.optimize import linprog

    p, m = Ah.shape
    c = np.zeros(m + 1)
    c[m] = 1.0
    A_ub = np.hstack([Ah, -np.ones((p, 1))])
    bounds = [(float(lo[k]), float(hi[k])) for k in range(m)] + [(None, None)]
    res = linprog(c, A_ub=A_ub, b_ub=bh, bounds=bounds, method="highs")
    if res.status != 0:  # pragma: no cover - the LP is always feasible and bounded
        raise BeliefCertError(f"least-violation LP failed: {res.message}")
    return float(res.x[m]), np.asarray(res.x[:m], dtype=np.float64)


def _project(Ah, bh, u_nom, lo, hi):
    """Exact projection of u_nom onto {Ah u <= bh, box}; (u, optimal?) via our kernels/daqp."""
    m = u_nom.shape[0]
    if m == 1:
        u, code, _, _ = _qp1_kernel(Ah, bh, u_nom, lo, hi)
        return np.array([u]), code == _OPTIMAL
    if m == 2:
        u0, u1, code, _, _, _ = _qp2_kernel(Ah, bh, u_nom, lo, hi, MAX_ITER_2D)
        if code == _OPTIMAL:
            return np.array([u0, u1]), True
        if code == _INFEASIBLE:
            return np.array([u0, u1]), False
    x, flag = _daqp(Ah, bh, u_nom, lo, hi)
    return x, flag in (1, 2)


def _fallback(A, b, u_nom, lo, hi):
    """The infeasible-case input (see `solve_safety_qp`).  Returns (u, really_infeasible)."""
    Ah, bh, zero_bad = _normalised_rows(A, b, lo, hi)
    if Ah.shape[0] == 0:                 # only zero rows: the box alone is the feasible set
        return np.clip(u_nom, lo, hi), zero_bad
    t_star, u_lp = _least_violation(Ah, bh, lo, hi)
    scale = 1.0 + float(max(np.abs(lo).max(), np.abs(hi).max()))
    if t_star <= 2.0 * FEAS_TOL * scale:
        # the polygon is not empty after all (rounding at the tolerance): project onto it
        u, ok = _project(Ah, bh + max(t_star, 0.0), u_nom, lo, hi)
        return (u if ok else u_lp), zero_bad
    relax = t_star + FALLBACK_SLACK * (1.0 + abs(t_star))
    u, ok = _project(Ah, bh + relax, u_nom, lo, hi)
    return (u if ok else u_lp), True


def _solve_general(A, b, u_nom, lo, hi):
    """m >= 3 (and the 2-D hand-over): daqp on row-normalised data."""
    if not (np.isfinite(A).all() and np.isfinite(b).all() and np.isfinite(u_nom).all()
            and np.isfinite(lo).all() and np.isfinite(hi).all()):
        _raise_input_error(_NONFINITE, A, b, u_nom, lo, hi)
    if np.any(lo > hi):
        _raise_input_error(_BAD_BOX, A, b, u_nom, lo, hi)
    Ah, bh, zero_bad = _normalised_rows(A, b, lo, hi)
    x, flag = _daqp(Ah, bh, u_nom, lo, hi)
    if flag in (1, 2):          # DAQP_EXIT_OPTIMAL, DAQP_EXIT_SOFT_OPTIMAL
        return x, ("infeasible" if zero_bad else "optimal")
    if flag == -1:              # DAQP_EXIT_INFEASIBLE
        u, infeasible = _fallback(A, b, u_nom, lo, hi)
        return u, ("infeasible" if infeasible else "optimal")
    # -2 cycle, -3 unbounded, -4 iteration limit, ...: not expected for a projection
    raise BeliefCertError(f"daqp failed on the safety QP with exit flag {flag}")


def _solution(A, b, u, u_nom, lo, hi, status):
    active, max_violation = _metrics(A, b, u, lo, hi)
    return QPSolution(u=u, status=status, active=int(active),
                      max_violation=float(max(0.0, max_violation)),
                      modified=bool(np.any(u != u_nom)))


def _finish_2d(A, b, u_nom, lo, hi, u0, u1, code, active, rmax) -> QPSolution:
    """The `QPSolution` of a 2-D kernel result (the m = 2 branch of `solve_safety_qp`)."""
    if code == _OPTIMAL or code == _ZERO_ROW_BAD:
        return _make(np.array([u0, u1]), "optimal" if code == _OPTIMAL else "infeasible",
                     active, rmax, bool(u0 != u_nom[0] or u1 != u_nom[1]))
    if code >= _NONFINITE:
        _raise_input_error(code, A, b, u_nom, lo, hi)
    if code == _INFEASIBLE:
        u, infeasible = _fallback(A, b, u_nom, lo, hi)
        return _solution(A, b, u, u_nom, lo, hi, "infeasible" if infeasible else "optimal")
    u, status = _solve_general(A, b, u_nom, lo, hi)      # _HAND_OVER
    return _solution(A, b, u, u_nom, lo, hi, status)


def solve_safety_qp(A, b, u_nom, lo, hi) -> QPSolution:
    """Solve the BCBF safety-filter QP of Eq. ConformalQP (last step of Algorithm 1) exactly.

        min_u ||u - u_nom||^2   s.t.   A u <= b,   lo <= u <= hi

    Parameters
    ----------
    A : (p, m) float array, one row per top-p particle (p may be 0).
    b : (p,) right-hand sides.
    u_nom : (m,) nominal input (the BCLF / information-gathering input ``u^IG``).
    lo, hi : (m,) box of admissible inputs (scalars are broadcast); ``lo <= hi`` required.

    Returns
    -------
    `QPSolution`.  ``status="optimal"``: ``u`` is the exact minimiser (it agrees with
    quadprog/daqp to ~1e-12; rows are satisfied up to 2e-12 * ||A_i|| * (1 + |u|_inf)).  If
    ``u_nom`` is feasible it is returned unchanged and ``modified`` is False.

    ``status="infeasible"`` (the polygon ``{A u <= b}`` misses the box): ``u`` is the
    *least-violation fallback*: the point of the box minimising the worst normalised violation
    ``max_i (A_i u - b_i)/||A_i||`` (a distance) -- found by bisection over compiled exact 2-D
    feasibility solves for m = 2 (an LP via scipy/HiGHS for m >= 3; closed form for m = 1) -- and among those minimisers (up to a relative slack of 1e-9) the one
    closest to ``u_nom``, obtained by re-solving the projection with every row relaxed by the
    least worst violation.  Zero rows (``||A_i|| ~ 0``) are trivially satisfied when
    ``b_i >= 0``; one with ``b_i < 0`` makes the problem infeasible for every ``u``, and it is
    left out of the fallback (so ``u`` then solves the QP of the remaining rows).

    Method: closed form for m = 1, a compiled working-set cutting-plane method for m = 2,
    daqp for m >= 3; see the module docstring.

    Raises
    ------
    InvalidParameterError (a ValueError) on shape mismatch or ``lo > hi``;
    NonFiniteError (a ValueError) on NaN/inf in any input.
    """
    A, b, u_nom, lo, hi = _prepare(A, b, u_nom, lo, hi)
    m = u_nom.shape[0]
    if m == 2:
        u0, u1, code, active, rmax, _ = _qp2_kernel(A, b, u_nom, lo, hi, MAX_ITER_2D)
        return _finish_2d(A, b, u_nom, lo, hi, u0, u1, code, active, rmax)
    if m == 1:
        u1d, code, active, rmax = _qp1_kernel(A, b, u_nom, lo, hi)
        if code >= _NONFINITE:
            _raise_input_error(code, A, b, u_nom, lo, hi)
        return _make(np.array([u1d]), "optimal" if code == _OPTIMAL else "infeasible",
                     active, rmax, bool(u1d != u_nom[0]))
    u, status = _solve_general(A, b, u_nom, lo, hi)
    return _solution(A, b, u, u_nom, lo, hi, status)
