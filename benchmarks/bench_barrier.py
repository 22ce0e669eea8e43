"""Latency of one BCBF filter call (Algorithm 1): space platform, Antenna, Bumper, cvxpy.

One call of ``BeliefCBF.certify`` is what runs at 50 Hz: conformal scores and top-p
selection (rho = -xi), the barrier field of the problem, the RCBF rows (Eq. ConformalQP) and
the QP.  Each record splits the median into ``field_s`` (the barrier field alone: the
problem's ``barrier_with_trace``, else its compiled geometry tree, else ``barrier_all``),
``rows_s`` (the rows; where the field is a compiled tree, the fused kernel that computes the
field, the drift and the rows in one pass), ``select_s`` and ``qp_s``;
``filter_overhead_s = median - field_s``.  The two space records also run, interleaved call
by call (same load), the pipeline as it was before the fused kernel and the QP's row screen
(``previous_*``: field, drift(X), rows kernel, the 2-D method over all rows), with wall and
CPU medians (``cpu_median_s``), their ratios, ``same_u_as_previous`` and the load average.

``certify_antenna_N8000`` / ``certify_bumper_N8000``: the initial belief of 8000 particles,
5 filtered reference steps in; the problem as shipped (its barrier a compiled geometry tree)
beside the same call with the tree evaluated in numpy with full Hessians (``numpy_median_s``,
``ratio_numpy_vs_this``; the filtered inputs must agree: ``max_abs_u_diff_vs_numpy``).
``certify_space_tree_N8000``: the space platform as shipped (trace kernel generated from its
tree) beside the hand-written trace kernel it replaced (``handwritten_median_s``).

The belief is realistic and hard: the corridor scenario with the particles spread over the
band 0.2-0.8 m in front of the wall (x in [1.2, 1.8]), moving towards it at 6 cm/s, so the
rows of the nearest particles bind; the filter and the reference controller run for 5 fine
steps first so that the history state xi is a real running minimum.

``certify_cvxpy_space_N8000`` solves the same QP "the obvious way": a fresh cvxpy
``Problem`` (no ``Parameter``s: the number of rows p changes at every call, so a
parametrised problem could not be reused as is) with ``sum_squares(u - u_nom)``,
``A @ u <= b`` and the box, default solver; selection and rows are ours.  It runs our
``certify`` in the same process and reports ``ratio_vs_ours`` (cvxpy median / ours) and
``qp_ratio`` (cvxpy QP alone / our QP alone); ``param_*`` is the same with a parametrised
(DPP) cvxpy problem of N rows built once, the unselected rows padded as ``0 u <= 1``.

    beliefcert bench --only certify
    python benchmarks/bench_barrier.py
"""
from __future__ import annotations

import os
import time

import numba
import numpy as np

from beliefcert import ParticleBelief, make
from beliefcert.bench import measure
from beliefcert.control import qp
from beliefcert.control.barrier import BeliefCBF
from beliefcert.control.qp import solve_safety_qp
from beliefcert.control.reference import reference_input
from beliefcert.problems.space import _position_field, _smin_coefficients


def space_belief(N: int, seed: int = 0):
    """(problem, belief, filter, u_nom): N particles in front of the corridor wall, 5 steps in."""
    P = make("space")
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(1.2, 1.8, N), rng.uniform(0.4, 2.3, N),
                         0.06 + 0.005 * rng.standard_normal(N), 0.005 * rng.standard_normal(N)])
    b = ParticleBelief(P, X, rng)
    f = BeliefCBF(P)
    for _ in range(5):
        b.propagate(f.certify(b, reference_input(P, b.mean)).u)
    return P, b, f, reference_input(P, b.mean)


def _split(P, b, f, u_nom, repeat):
    """Medians of the parts of one call: the barrier field alone (the tree's compiled trace
    kernel, for scale), the rows (the fused kernel: field, drift and rows in one pass), the
    selection and the QP."""
    con = f.constraints(b)
    xi = f._history(b)
    x_p = f._threshold(xi)[0]
    return {
        "field_s": measure(lambda: f._dyn.field(b.X), repeat=repeat)["median_s"],
        "rows_s": measure(lambda: f._dyn.rows(b.X, xi, x_p, True), repeat=repeat)["median_s"],
        "select_s": measure(lambda: f._threshold(b.xi), repeat=repeat)["median_s"],
        "qp_s": measure(lambda: solve_safety_qp(con.A, con.b, u_nom, P.u_low, P.u_high),
                        repeat=repeat)["median_s"],
        "rows": int(con.A.shape[0]),
    }


def _interleaved(fa, fb, repeat):
    """Wall and CPU medians of fa and fb, called in turn (the machine is shared: same load)."""
    for _ in range(3):
        fa()
        fb()
    t = {"a": [], "b": [], "a_cpu": [], "b_cpu": []}
    for _ in range(repeat):
        for key, fn in (("a", fa), ("b", fb)):
            w, c = time.perf_counter(), time.process_time()
            fn()
            t[key].append(time.perf_counter() - w)
            t[key + "_cpu"].append(time.process_time() - c)
    return {k: float(np.median(v)) for k, v in t.items()}


def _previous_certify(P, b, u_nom):
    """certify as it ran before the fused rows kernel and the QP's row screen: the barrier
    field (its compiled trace kernel), drift(X), the rows kernel, the 2-D working-set method
    over all rows (`qp._qp2_full`).  Returns the filtered input."""
    g = BeliefCBF(P)
    g._dyn.fused = None
    lo, hi = np.ascontiguousarray(P.u_low, dtype=float), np.ascontiguousarray(P.u_high, dtype=float)

    def run():
        con = g.constraints(b)
        u0, u1, code, active, rmax, _ = qp._qp2_full(con.A, con.b, u_nom, lo, hi, qp.MAX_ITER_2D)
        return qp._finish_2d(con.A, con.b, u_nom, lo, hi, u0, u1, code, active, rmax).u

    return run


def _record(name, N, repeat):
    P, b, f, u_nom = space_belief(N)
    act = f.certify(b, u_nom)
    rec = measure(lambda: f.certify(b, u_nom), repeat=repeat, warmup=5)
    parts = _split(P, b, f, u_nom, max(5, repeat // 2))
    rec.update(name=name, N=N, p=act.p, status=act.status, active=act.active,
               bound=act.bound, **parts)
    rec["filter_overhead_s"] = rec["median_s"] - parts["field_s"]
    prev = _previous_certify(P, b, u_nom)
    ab = _interleaved(lambda: f.certify(b, u_nom), prev, repeat)
    rec.update(interleaved_median_s=ab["a"], cpu_median_s=ab["a_cpu"], previous_median_s=ab["b"],
               previous_cpu_median_s=ab["b_cpu"], ratio_previous_vs_this=ab["b"] / ab["a"],
               cpu_ratio_previous_vs_this=ab["b_cpu"] / ab["a_cpu"],
               same_u_as_previous=bool(np.array_equal(prev(), act.u)),
               loadavg_1min=os.getloadavg()[0])
    return rec


def certify_space_N8000() -> dict:
    """One certify call, space platform, N = 8000 (goal: <= 0.5 ms median, issue 11)."""
    return _record("certify_space_N8000", 8000, 200)


def certify_space_N100000() -> dict:
    """One certify call, space platform, N = 100,000 (goal: <= 4 ms median, issue 11)."""
    return _record("certify_space_N100000", 100_000, 30)


def _cvxpy_qp(A, b, u_nom, lo, hi):
    import cvxpy as cp

    u = cp.Variable(A.shape[1])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom)), [A @ u <= b, u >= lo, u <= hi])
    prob.solve()
    return u.value, prob


def _cvxpy_parametrised(N, m, lo, hi):
    """A DPP-parametrised cvxpy problem with N rows (unselected rows padded as 0 u <= 1)."""
    import cvxpy as cp

    A, b, un = cp.Parameter((N, m)), cp.Parameter(N), cp.Parameter(m)
    u = cp.Variable(m)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - un)), [A @ u <= b, u >= lo, u <= hi])
    Ap, bp = np.zeros((N, m)), np.ones(N)

    def solve(con, u_nom):
        k = con.A.shape[0]
        Ap[:k], bp[:k] = con.A, con.b
        Ap[k:], bp[k:] = 0.0, 1.0
        A.value, b.value, un.value = Ap, bp, u_nom
        prob.solve()
        return u.value

    return solve


def certify_cvxpy_space_N8000() -> dict:
    """The same call with the QP written in cvxpy (rebuilt per call, default solver)."""
    P, b, f, u_nom = space_belief(8000)
    lo, hi = np.asarray(P.u_low), np.asarray(P.u_high)

    def cvxpy_certify():
        con = f.constraints(b)
        return _cvxpy_qp(con.A, con.b, u_nom, lo, hi)[0]

    u_cvx, prob = _cvxpy_qp(f.constraints(b).A, f.constraints(b).b, u_nom, lo, hi)
    u_ours = f.certify(b, u_nom).u
    rec = measure(cvxpy_certify, repeat=15, warmup=2, max_time=20.0)
    ours = measure(lambda: f.certify(b, u_nom), repeat=200, warmup=5)
    con = f.constraints(b)
    qp_cvx = measure(lambda: _cvxpy_qp(con.A, con.b, u_nom, lo, hi), repeat=15, warmup=1)["median_s"]
    qp_ours = measure(lambda: solve_safety_qp(con.A, con.b, u_nom, lo, hi), repeat=100)["median_s"]
    solve_p = _cvxpy_parametrised(b.N, 2, lo, hi)
    param = measure(lambda: solve_p(f.constraints(b), u_nom), repeat=15, warmup=2, max_time=20.0)
    rec.update(name="certify_cvxpy_space_N8000", N=8000, p=con.p, rows=int(con.A.shape[0]),
               solver=prob.solver_stats.solver_name, formulation="rebuilt per call, no Parameters",
               ours_median_s=ours["median_s"], ratio_vs_ours=rec["median_s"] / ours["median_s"],
               qp_cvxpy_s=qp_cvx, qp_ours_s=qp_ours, qp_ratio=qp_cvx / qp_ours,
               max_abs_u_diff=float(np.max(np.abs(np.asarray(u_cvx) - u_ours))),
               param_median_s=param["median_s"], param_ratio_vs_ours=param["median_s"] / ours["median_s"],
               param_max_abs_u_diff=float(np.max(np.abs(solve_p(con, u_nom) - u_ours))))
    return rec


# ------------------------------------------------------------------ compiled geometry trees
class _NumpyField:
    """The problem with its barrier evaluated the generic way: the numpy geometry tree with
    full Hessians as ``barrier_all`` (what Antenna and Bumper ran before the compiled trees),
    no ``barrier_with_trace`` or ``barrier_geometry``.  Everything else is the problem's."""

    barrier_with_trace = None
    barrier_geometry = None

    def __init__(self, inner):
        self._inner = inner
        self._expr = inner.barrier_geometry()

    def __getattr__(self, item):
        return getattr(self._inner, item)

    def barrier_all(self, X):
        return self._expr.field(X)


# not cache=True: numba's cache records the module's name, which differs between the bench
# harness (which loads this file under its own name) and a plain import
@numba.njit(inline="always")
def _trace_one(px, py, vx, vy, boxes, k, tau, sv2):
    """The hand-written space trace kernel the generated one replaced, one particle:
    (h, dh/dpx, dh/dpy, dh/dvx, dh/dvy, tr(sigma sigma^T hess h))."""
    a = _position_field(px, py, boxes, k)
    b = _position_field(px + tau * vx, py + tau * vy, boxes, k)
    h, p1, p2 = _smin_coefficients(a[0], b[0], k)
    # vv block: now-branch 0, ahead-branch tau^2 Hb; gradient difference -tau b_grad
    t2 = tau * tau
    h22 = (0.5 + p1) * t2 * b[3] - p2 * t2 * b[1] * b[1]
    h33 = (0.5 + p1) * t2 * b[5] - p2 * t2 * b[2] * b[2]
    return (h, 0.5 * (a[1] + b[1]) - p1 * (a[1] - b[1]), 0.5 * (a[2] + b[2]) - p1 * (a[2] - b[2]),
            (0.5 + p1) * tau * b[1], (0.5 + p1) * tau * b[2], sv2 * (h22 + h33))


@numba.njit
def _handwritten_trace_kernel(X, boxes, k, tau, sv2, H, G, T):
    for i in range(X.shape[0]):
        H[i], G[i, 0], G[i, 1], G[i, 2], G[i, 3], T[i] = _trace_one(
            X[i, 0], X[i, 1], X[i, 2], X[i, 3], boxes, k, tau, sv2)


class _HandwrittenSpace(_NumpyField):
    """The space platform with its former hand-written trace kernel (serial, N < PARALLEL_MIN)."""

    def __init__(self, inner):
        self._inner = inner

    def barrier_with_trace(self, X):
        p = self._inner
        X = np.ascontiguousarray(X, dtype=float)
        N = X.shape[0]
        h, g, T = np.empty(N), np.empty((N, 4)), np.empty(N)
        _handwritten_trace_kernel(X, p._boxes, float(p.blend), float(p.lookahead),
                                  float(p.velocity_noise) ** 2, h, g, T)
        return h, g, T


def _belief_2d(env: str, N: int, seed: int = 0):
    """(problem, belief, u_nom): N particles of the initial belief, 5 filtered steps in."""
    P = make(env)
    rng = np.random.default_rng(seed)
    b = ParticleBelief(P, P.sample_initial(N, rng), rng)
    f = BeliefCBF(P)
    for _ in range(5):
        b.propagate(f.certify(b, reference_input(P, b.mean)).u)
    return P, b, reference_input(P, b.mean)


def _versus(name, P, b, u_nom, other, other_label, repeat):
    """certify with the problem as shipped beside ``other`` (a wrapped problem), same belief."""
    f = BeliefCBF(P)
    g = BeliefCBF(other)
    act, act_o = f.certify(b, u_nom), g.certify(b, u_nom)
    ours = measure(lambda: f.certify(b, u_nom), repeat=repeat, warmup=5)
    theirs = measure(lambda: g.certify(b, u_nom), repeat=max(5, repeat // 4), warmup=2, max_time=20.0)
    fast_field = f._dyn.field
    field_s = measure(lambda: fast_field(b.X), repeat=repeat)["median_s"]
    ours.update(name=name, N=b.N, p=act.p, status=act.status, active=act.active, field_s=field_s,
                filter_overhead_s=ours["median_s"] - field_s)
    ours[f"{other_label}_median_s"] = theirs["median_s"]
    ours[f"ratio_{other_label}_vs_this"] = theirs["median_s"] / ours["median_s"]
    ours[f"max_abs_u_diff_vs_{other_label}"] = float(np.max(np.abs(act.u - act_o.u)))
    ours[f"same_status_as_{other_label}"] = act.status == act_o.status
    return ours


def certify_antenna_N8000() -> dict:
    """One certify call on Antenna, N = 8000, compiled geometry tree (goal: <= 1 ms), beside
    the numpy tree with full Hessians in the same run (``numpy_median_s``, ratio)."""
    P, b, u = _belief_2d("antenna", 8000)
    return _versus("certify_antenna_N8000", P, b, u, _NumpyField(P), "numpy", 200)


def certify_bumper_N8000() -> dict:
    """One certify call on Bumper, N = 8000, compiled tree beside the numpy tree (ratio)."""
    P, b, u = _belief_2d("bumper", 8000)
    return _versus("certify_bumper_N8000", P, b, u, _NumpyField(P), "numpy", 200)


def certify_space_tree_N8000() -> dict:
    """certify on the space platform (its trace kernel generated from its geometry tree, as
    shipped) beside the hand-written trace kernel it replaced (``handwritten_median_s``)."""
    P, b, f, u = space_belief(8000)
    return _versus("certify_space_tree_N8000", P, b, u, _HandwrittenSpace(P), "handwritten", 200)


BENCHMARKS = {
    "certify_antenna_N8000": certify_antenna_N8000,
    "certify_bumper_N8000": certify_bumper_N8000,
    "certify_space_tree_N8000": certify_space_tree_N8000,
    "certify_space_N8000": certify_space_N8000,
    "certify_space_N100000": certify_space_N100000,
    "certify_cvxpy_space_N8000": certify_cvxpy_space_N8000,
}


if __name__ == "__main__":
    import json

    for name, fn in BENCHMARKS.items():
        print(json.dumps(fn(), default=str))
