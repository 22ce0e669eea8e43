"""Check a declared compiled planner kernel against the generic generative model.

`check_planner_kernel(problem)` raises `ProblemDefinitionError` naming the first disagreement:

* the declared parts (actions, stop, gamma, budget, reward bounds, the common parameters) are
  shared by construction and compared exactly;
* the deterministic parts on random workspace states: goal distance, goal test, the cost of
  both modes, the log-likelihood, the noise-free prediction of every action and the
  reward / cost / terminal of given transitions, to ``tol`` (1e-9, absolute), and the greedy
  leaf policy's action;
* the random parts from identical states and actions (the initial samples' mean and a few
  random workspace states): mean and variance of s', z, reward, cost and the terminal flag
  agree to within ``k`` (5) standard errors of ``n`` (4000) samples per path, the standard
  error of a variance from the samples' fourth moment.  A compiled kernel may integrate the
  SDE differently from the simulator's fine steps (one exact Gaussian step of dt, say) as long
  as the distributions agree.
"""
from __future__ import annotations

import numpy as np

from ..errors import ProblemDefinitionError
from .generative import I_ENV, I_NOISE, generative_model
from .settings import DeclaresPlannerKernel
from .tree import greedy_action


def _moments(v: np.ndarray):
    v = np.asarray(v, dtype=float)
    m = v.mean(axis=0)
    c = v - m
    var = (c ** 2).mean(axis=0)
    return m, var, (c ** 4).mean(axis=0)


def same_statistics(a: np.ndarray, b: np.ndarray, k: float = 5.0) -> str | None:
    """None when samples ``a`` and ``b`` (N, ...) have the same mean and variance to within
    ``k`` standard errors, else a sentence saying which moment differs."""
    N = min(a.shape[0], b.shape[0])
    ma, va, m4a = _moments(a)
    mb, vb, m4b = _moments(b)
    se_m = np.sqrt((va + vb) / N)
    se_v = np.sqrt(np.maximum(m4a - va ** 2, 0.0) / N + np.maximum(m4b - vb ** 2, 0.0) / N)
    if np.any(np.abs(ma - mb) > k * se_m + 1e-12):
        return f"means {np.round(ma, 6).tolist()} vs {np.round(mb, 6).tolist()} (se {np.round(se_m, 6).tolist()})"
    if np.any(np.abs(va - vb) > k * se_v + 1e-12):
        return f"variances {np.round(va, 8).tolist()} vs {np.round(vb, 8).tolist()} (se {np.round(se_v, 8).tolist()})"
    return None


def check_planner_kernel(problem, dt: float = 0.1, *, n: int = 4000, k: float = 5.0,
                         tol: float = 1e-9, seed: int = 0, starts: np.ndarray | None = None) -> None:
    """Compare the problem's compiled planner kernel with the generic model (module doc)."""
    def fail(msg):
        raise ProblemDefinitionError(f"{problem.name}: planner kernel (dt={dt}): {msg}")

    if not isinstance(problem, DeclaresPlannerKernel):
        fail("the problem declares no planner_kernel()")
    fast = generative_model(problem, dt, kernel="compiled")
    gen = generative_model(problem, dt, kernel="generic")
    if not np.array_equal(fast.actions, gen.actions):
        fail("the action tables differ")
    for attr in ("n", "dz", "dt", "gamma", "budget", "stop", "r_min", "r_max"):
        if getattr(fast, attr) != getattr(gen, attr):
            fail(f"{attr} differs: {getattr(fast, attr)} vs {getattr(gen, attr)}")
    common = [i for i in range(I_ENV) if i != I_NOISE]
    if not np.array_equal(fast.params[common], gen.params[common]):
        fail("the common parameters differ")

    rng = np.random.default_rng(seed)
    lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
    X = lo + (hi - lo) * rng.random((2000, problem.n))
    X0 = problem.sample_initial(256, rng)
    X = np.vstack([X0, X] + ([] if starts is None else [np.asarray(starts, float)]))

    def close(what, a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if a.shape != b.shape or not np.allclose(a, b, rtol=0.0, atol=tol):
            i = int(np.argmax(np.abs(a - b).reshape(len(a), -1).max(axis=1))) if a.shape == b.shape else 0
            fail(f"{what} disagrees with the generic model at state {X[i].tolist()}: "
                 f"{a[i].tolist()} vs {b[i].tolist()}")

    close("goal distance", fast.goal_distance(X), gen.goal_distance(X))
    close("goal test", fast.in_goal(X), gen.in_goal(X))
    close("cost", fast.state_cost(X), gen.state_cost(X))
    fd = generative_model(problem, dt, kernel="compiled", cost="depth")
    gd = generative_model(problem, dt, kernel="generic", cost="depth")
    close("depth cost", fd.state_cost(X), gd.state_cost(X))
    for z in problem.measure(X[:: max(1, len(X) // 8)], rng):
        close("log-likelihood", fast.log_likelihood(z, X), gen.log_likelihood(z, X))
    Y = X + 0.05 * (hi - lo) * rng.standard_normal(X.shape)
    for a in range(fast.n_actions):
        close(f"noise-free prediction of action {a}", fast.mean_next(X, a), gen.mean_next(X, a))
        for what, u, v in zip(("reward", "cost", "terminal"), fast.reward_cost(X, a, Y),
                              gen.reward_cost(X, a, Y)):
            close(f"{what} of action {a}", u, v)

    buf = np.empty(problem.n)
    ga = np.array([greedy_action(fast.kernel_kind, fast.params, fast.actions, fast.stop, x, buf)
                   for x in X[:500]])
    gg = np.array([gen.dynamics.greedy_action(x) for x in X[:500]])
    if not np.array_equal(ga, gg):
        i = int(np.argmax(ga != gg))
        fail(f"the greedy leaf policy disagrees at state {X[i].tolist()}: {ga[i]} vs {gg[i]}")

    S0 = [X0.mean(axis=0), X[256], X[257]] + ([] if starts is None else list(np.asarray(starts, float)))
    r1, r2 = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 2])
    for s0 in S0:
        S = np.repeat(np.asarray(s0, float)[None], n, axis=0)
        for a in range(fast.n_actions):
            tf, tg = fast.step(S, a, r1), gen.step(S, a, r2)
            for what, u, v in (("s'", tf.X, tg.X), ("z", tf.z, tg.z),
                               ("reward", tf.reward, tg.reward), ("cost", tf.cost, tg.cost),
                               ("terminal", tf.terminal.astype(float), tg.terminal.astype(float))):
                why = same_statistics(u, v, k)
                if why is not None:
                    fail(f"from state {np.round(s0, 6).tolist()} under action {a}, the {what} "
                         f"statistics differ: {why}")
