"""Latency of the BCBF safety-filter QP (Eq. ConformalQP, Algorithm 1): ours vs daqp.

Each timed call is one filter tick as the controller runs it: from the top-p particles build
the stochastic RCBF rows (B = 1/h for a disc obstacle, single integrator, Eq. ConformalQP),
then solve the QP.  ``build`` times the row construction alone, so the solver share is
``total - build``.  daqp is called the way a user would call it (H, f, stacked bounds and
sense built per call).  The two answers are checked to agree to 1e-8 before timing.

    python benchmarks/bench_qp.py            # full run, prints a table
    python benchmarks/bench_qp.py --quick    # fewer repeats
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from beliefcert.control.qp import solve_safety_qp

SIGMA = 0.1        # diffusion of dx = u dt + sigma dW
GAMMA = 1.0        # alpha_3(h) = gamma h
LO = np.full(2, -2.0)
HI = np.full(2, 2.0)


def make_particles(p: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Particles around (-2, 0) next to the unit disc obstacle at the origin and a nominal
    input pointing at the obstacle (about half of the RCBF rows violated by it)."""
    rng = np.random.default_rng(seed)
    X = np.array([-2.0, 0.0]) + 0.3 * rng.standard_normal((p, 2))
    u_nom = np.array([1.0, 0.0]) + 0.2 * rng.standard_normal(2)
    return X, u_nom


def build_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RCBF rows dB/dx g u <= alpha_3(h) - 1/2 tr(sigma^T Hess B sigma) for B = 1/h,
    h = ||x|| - 1, f = 0, g = I (Eq. ConformalQP), vectorised over the particles."""
    x0, x1 = X[:, 0], X[:, 1]
    r = np.sqrt(x0 * x0 + x1 * x1)
    h = np.maximum(r - 1.0, 0.05)                       # particles kept outside the obstacle
    inv_h2 = 1.0 / (h * h)
    s = -inv_h2 / r
    A = np.empty((X.shape[0], 2))
    A[:, 0] = x0 * s                                    # dB/dx = -n / h^2,  n = x / r
    A[:, 1] = x1 * s
    trace = inv_h2 * (2.0 / h - 1.0 / r)                # tr Hess B in 2-D
    b = GAMMA * h - (0.5 * SIGMA * SIGMA) * trace
    return A, b


def solve_ours(A, b, u_nom):
    return solve_safety_qp(A, b, u_nom, LO, HI).u


def solve_daqp(A, b, u_nom):
    import daqp

    p = b.shape[0]
    bupper = np.concatenate([HI, b])
    blower = np.concatenate([LO, np.full(p, -np.inf)])
    x, _, flag, _ = daqp.solve(np.eye(2), -u_nom, A, bupper, blower, np.zeros(p + 2, np.intc))
    if flag != 1:
        raise RuntimeError(f"daqp exit flag {flag}")
    return x


def step_ours(X, u_nom):
    return solve_ours(*build_rows(X), u_nom)


def step_daqp(X, u_nom):
    return solve_daqp(*build_rows(X), u_nom)


def _median(fn, repeats: int) -> float:
    fn()                                   # warm-up (jit compile / cache load, allocations)
    fn()
    times = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - t0
    return float(np.median(times))


def run(quick: bool = False) -> list[dict]:
    """Median wall time per filter tick for p in {100, 1000, 10000}.

    Returns records ``{"name", "median_s", "p", "solver"}``: name ``safety_qp_cbf_p{p}`` is a
    whole tick (rows + solve) with solver ``"build"`` (rows only), ``"beliefcert"`` or
    ``"daqp"``; name ``safety_qp_cbf_solve_p{p}`` is the solve alone on prebuilt rows.
    """
    records = []
    for p in (100, 1000, 10000):
        repeats = (50 if quick else 400) if p < 10000 else (20 if quick else 150)
        X, u_nom = make_particles(p)
        A, b = build_rows(X)
        u_ours, u_daqp = solve_ours(A, b, u_nom), solve_daqp(A, b, u_nom)
        if not np.allclose(u_ours, u_daqp, atol=1e-8, rtol=0):
            raise AssertionError(f"p={p}: solvers disagree: {u_ours} vs {u_daqp}")
        cases = ((f"safety_qp_cbf_p{p}", "build", lambda: build_rows(X)),
                 (f"safety_qp_cbf_p{p}", "beliefcert", lambda: step_ours(X, u_nom)),
                 (f"safety_qp_cbf_p{p}", "daqp", lambda: step_daqp(X, u_nom)),
                 (f"safety_qp_cbf_solve_p{p}", "beliefcert", lambda: solve_ours(A, b, u_nom)),
                 (f"safety_qp_cbf_solve_p{p}", "daqp", lambda: solve_daqp(A, b, u_nom)))
        for name, solver, fn in cases:
            records.append({"name": name, "median_s": _median(fn, repeats), "p": p,
                            "solver": solver})
    return records


def _qp_record(p: int) -> dict:
    """One `beliefcert bench` record: solve-only latency of ours vs daqp on p CBF rows."""
    from beliefcert.bench import measure

    X, u_nom = make_particles(p)
    A, b = build_rows(X)
    ours = measure(lambda: solve_ours(A, b, u_nom), repeat=300, warmup=3)
    daqp_s = measure(lambda: solve_daqp(A, b, u_nom), repeat=300, warmup=3)["median_s"]
    tick = measure(lambda: step_ours(X, u_nom), repeat=200, warmup=3)["median_s"]
    return dict(ours, name=f"qp_solve_cbf_p{p}", p=p, solver="beliefcert", daqp_median_s=daqp_s,
                ratio_daqp_vs_ours=daqp_s / ours["median_s"], tick_with_row_build_s=tick)


BENCHMARKS = {f"qp_solve_cbf_p{p}": (lambda p=p: _qp_record(p)) for p in (100, 1000, 10000)}


def _table(records: list[dict]) -> str:
    rows = ["| p | build rows | ours: tick | daqp: tick | ratio | ours: solve | daqp: solve | ratio |",
            "|---|---|---|---|---|---|---|---|"]
    for p in sorted({r["p"] for r in records}):
        t = {(r["name"].startswith("safety_qp_cbf_solve"), r["solver"]): r["median_s"] * 1e6
             for r in records if r["p"] == p}
        tick_o, tick_d = t[False, "beliefcert"], t[False, "daqp"]
        sol_o, sol_d = t[True, "beliefcert"], t[True, "daqp"]
        rows.append(f"| {p} | {t[False, 'build']:.1f} us | {tick_o:.1f} us | {tick_d:.1f} us"
                    f" | {tick_d / tick_o:.2f}x | {sol_o:.1f} us | {sol_d:.1f} us"
                    f" | {sol_d / sol_o:.2f}x |")
    return "\n".join(rows)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    print(_table(run(quick=parser.parse_args().quick)))
