"""The reach-avoid problem contract and its conformance check.

A problem (Problem 1 of the paper) is data plus pure, vectorised functions: every function
takes *all* particles at once as an array ``X`` of shape ``(N, n)``.  Each environment in
`beliefcert.problems` is a frozen dataclass that satisfies `ReachAvoidProblem`; nothing in an
algorithm asks for an environment by name.

Conventions
-----------
* SDE (Eq. SDE): ``dx = (f(x) + g(x) u) dt + sigma dW`` with constant ``sigma`` of shape (n, q).
* Avoid set (Eq. S_a): ``h(x) < 0``; ``in_unsafe`` is the *true* avoid set used for scoring,
  ``barrier`` may over-approximate it (``h < 0`` on a superset), never under-approximate.
* Goal set ``S_g``: ``in_goal``; ``goal_margin(X)`` is a signed margin (positive inside) in the
  localisation coordinates ``loc_dims``, so ``goal_margin(mean) >= eps`` certifies that the
  eps-ball around the mean lies in ``S_g`` (the second half of the belief goal set S_b).
* Physical constraints (walls that stop the robot) are applied by ``constrain`` after each
  Euler-Maruyama step, to the true state and to every particle alike.
"""
from __future__ import annotations

import math
from dataclasses import fields, is_dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .errors import InvalidParameterError, ProblemDefinitionError


@runtime_checkable
class ReachAvoidProblem(Protocol):
    """What every environment provides (attributes, then vectorised functions)."""

    name: str
    n: int                   #: state dimension
    m: int                   #: input dimension
    dt: float                #: fine (safety-filter / integration) time step [s]
    meas_period: float       #: time between measurements [s]
    ig_period: float         #: period of the information-gathering layer [s]
    horizon: float           #: episode timeout [s]
    n_particles: int         #: default number of particles
    u_low: np.ndarray        #: (m,) lower input bounds
    u_high: np.ndarray       #: (m,) upper input bounds
    sigma: np.ndarray        #: (n, q) constant diffusion
    G: np.ndarray | None     #: (n, m) constant input matrix, or None when g depends on x
    bounds: np.ndarray       #: (n, 2) workspace box used for normalisation and plots
    loc_dims: tuple          #: coordinates of the localisation score rho (Eq. localizability)
    eps: float               #: radius of the localisation ball in R_eps
    delta_l: float           #: localisation risk delta_l
    delta_a_bar: float       #: per-interval avoid risk used by the BCBF
    goal_center: np.ndarray  #: (len(loc_dims),) target of the reference controller
    ig_actions: np.ndarray   #: (K, m) discrete inputs of the learned BCLF

    def drift(self, X: np.ndarray) -> np.ndarray: ...                # (N, n)
    def input_matrix(self, X: np.ndarray) -> np.ndarray: ...         # (N, n, m)
    def measure(self, X: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...  # (N, dz)
    def log_likelihood(self, z: np.ndarray, X: np.ndarray) -> np.ndarray: ...      # (N,)
    def barrier(self, X: np.ndarray) -> np.ndarray: ...              # (N,)
    def barrier_grad(self, X: np.ndarray) -> np.ndarray: ...         # (N, n)
    def barrier_hess(self, X: np.ndarray) -> np.ndarray: ...         # (N, n, n)
    def in_goal(self, X: np.ndarray) -> np.ndarray: ...              # (N,) bool
    def goal_margin(self, X: np.ndarray) -> np.ndarray: ...          # (N,)
    def in_unsafe(self, X: np.ndarray) -> np.ndarray: ...            # (N,) bool
    def constrain(self, X: np.ndarray) -> np.ndarray: ...            # (N, n)
    def sample_initial(self, N: int, rng: np.random.Generator) -> np.ndarray: ...  # (N, n)
    def initial_state(self, rng: np.random.Generator) -> np.ndarray: ...           # (n,)


# --------------------------------------------------------------------------- dynamics
def input_effect(problem: ReachAvoidProblem, X: np.ndarray, u: np.ndarray) -> np.ndarray:
    """g(X) u for all particles, (N, n); uses the constant ``G`` when the problem has one."""
    if problem.G is not None:
        return np.broadcast_to(problem.G @ u, X.shape)
    return np.einsum("nij,j->ni", problem.input_matrix(X), u)


def em_step(problem: ReachAvoidProblem, X: np.ndarray, u: np.ndarray, dt: float,
            rng: np.random.Generator) -> np.ndarray:
    """One Euler-Maruyama step of Eq. SDE for every row of X, then the physical constraints.

    ``X_{k+1} = X_k + (f(X_k) + g(X_k) u) dt + sqrt(dt) W sigma^T`` with independent standard
    normal ``W`` per particle (Eq. BeliefDynamics: the particles are decoupled).  Only the q
    noise channels of ``sigma`` are sampled, which is what bounds the cost of this step.

    A problem may provide a fused, compiled ``fused_step(X, u, dt, Z)`` taking the standard
    normals ``Z`` of shape (N, q) (same numbers, same result, fewer passes over memory); the
    space platform does, since 8000 particles at 50 Hz is its operating point.
    """
    sig = problem.sigma
    fused = getattr(problem, "fused_step", None)
    if fused is not None:
        return fused(X, u, dt, rng.standard_normal((X.shape[0], sig.shape[1])))
    noise = rng.standard_normal((X.shape[0], sig.shape[1])) @ (sig.T * math.sqrt(dt))
    Xn = X + (problem.drift(X) + input_effect(problem, X, u)) * dt + noise
    return problem.constrain(Xn)


def clip_input(problem: ReachAvoidProblem, u) -> np.ndarray:
    """Clip an input to the box [u_low, u_high]."""
    return np.clip(np.asarray(u, dtype=float).reshape(problem.m), problem.u_low, problem.u_high)


# --------------------------------------------------------------------------- overrides
def with_overrides(problem: Any, **overrides: Any):
    """A copy of a dataclass problem with validated field overrides.

    Unknown field names raise `InvalidParameterError` listing the valid ones; numbers are
    converted to the field's current type; the result must still pass basic validation.
    """
    if not overrides:
        return problem
    if not is_dataclass(problem):
        raise InvalidParameterError("overrides need a dataclass problem")
    valid = {f.name: f for f in fields(problem)}
    clean = {}
    for key, value in overrides.items():
        if key not in valid:
            raise InvalidParameterError(
                f"{problem.name}: unknown parameter {key!r}; valid: {', '.join(sorted(valid))}")
        cur = getattr(problem, key)
        try:
            if isinstance(cur, bool):
                value = bool(value)
            elif isinstance(cur, int):
                if float(value) != int(float(value)):
                    raise ValueError
                value = int(float(value))
            elif isinstance(cur, float):
                value = float(value)
            elif isinstance(cur, np.ndarray):
                value = np.asarray(value, dtype=float).reshape(cur.shape)
        except (TypeError, ValueError) as exc:
            raise InvalidParameterError(
                f"{problem.name}: parameter {key!r} needs a value like {cur!r}, got {value!r}") from exc
        clean[key] = value
    new = replace(problem, **clean)
    validate_parameters(new)
    return new


def validate_parameters(problem: ReachAvoidProblem) -> None:
    """Cheap range checks of the common attributes; raises `InvalidParameterError`."""
    name = problem.name

    def bad(msg: str) -> None:
        raise InvalidParameterError(f"{name}: {msg}")

    for attr in ("dt", "meas_period", "ig_period", "horizon", "eps"):
        v = getattr(problem, attr)
        if not (np.isfinite(v) and v > 0):
            bad(f"{attr} must be a positive finite number, got {v!r}")
    if problem.meas_period < problem.dt - 1e-12:
        bad(f"meas_period ({problem.meas_period}) must be >= dt ({problem.dt})")
    for attr in ("delta_l", "delta_a_bar"):
        v = getattr(problem, attr)
        if not (0.0 < v < 1.0):
            bad(f"{attr} must lie in (0, 1), got {v!r}")
    if int(problem.n_particles) < 1:
        bad(f"n_particles must be >= 1, got {problem.n_particles!r}")
    if np.any(problem.u_low > problem.u_high):
        bad("u_low must be <= u_high")


def rate_steps(period: float, dt: float, what: str) -> int:
    """Number of fine steps in a period; the period must be a whole multiple of dt."""
    k = round(period / dt)
    if k < 1 or abs(k * dt - period) > 1e-9 * max(1.0, period):
        raise InvalidParameterError(f"{what} ({period}) must be a whole multiple of dt ({dt})")
    return int(k)


# --------------------------------------------------------------------------- conformance
def _fd_grad(fun, X: np.ndarray, step: float) -> np.ndarray:
    N, n = X.shape
    out = np.empty((N, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = step
        out[:, j] = (fun(X + e) - fun(X - e)) / (2 * step)
    return out


def check_problem(problem: ReachAvoidProblem, *, n_samples: int = 256, seed: int = 0) -> None:
    """Conformance check every registered problem must pass (raises `ProblemDefinitionError`).

    Checks: the protocol is satisfied; shapes and dtypes of every function; finiteness; the
    initial sampler stays in the workspace and is reproducible from the seed; the gradient and
    Hessian of the barrier agree with central finite differences (away from kinks); the true
    avoid set is inside ``{h < 0}`` (the barrier may over-approximate the avoid set, never
    under-approximate it); ``goal_margin > 0`` implies ``in_goal``; measurements have finite
    log-likelihood at the state that produced them; ``constrain`` is idempotent.
    """
    def fail(msg: str) -> None:
        raise ProblemDefinitionError(f"{getattr(problem, 'name', problem)}: {msg}")

    if not isinstance(problem, ReachAvoidProblem):
        missing = [a for a in ReachAvoidProblem.__protocol_attrs__ if not hasattr(problem, a)] \
            if hasattr(ReachAvoidProblem, "__protocol_attrs__") else []
        fail(f"does not satisfy ReachAvoidProblem (missing: {missing})")
    try:
        validate_parameters(problem)
    except InvalidParameterError as exc:
        fail(str(exc))
    n, m = problem.n, problem.m
    for attr, shape in (("u_low", (m,)), ("u_high", (m,)), ("bounds", (n, 2))):
        if np.shape(getattr(problem, attr)) != shape:
            fail(f"{attr} has shape {np.shape(getattr(problem, attr))}, expected {shape}")
    if problem.sigma.ndim != 2 or problem.sigma.shape[0] != n:
        fail(f"sigma must be (n, q), got {problem.sigma.shape}")
    if problem.G is not None and problem.G.shape != (n, m):
        fail(f"G must be (n, m) = {(n, m)}, got {problem.G.shape}")
    if problem.ig_actions.ndim != 2 or problem.ig_actions.shape[1] != m:
        fail(f"ig_actions must be (K, m), got {problem.ig_actions.shape}")
    if np.any(problem.ig_actions < problem.u_low - 1e-9) or np.any(problem.ig_actions > problem.u_high + 1e-9):
        fail("ig_actions must respect the input bounds")
    if not set(problem.loc_dims) <= set(range(n)):
        fail(f"loc_dims {problem.loc_dims} outside range({n})")
    if np.shape(problem.goal_center) != (len(problem.loc_dims),):
        fail("goal_center must have one entry per loc_dim")

    X = problem.sample_initial(n_samples, np.random.default_rng(seed))
    X2 = problem.sample_initial(n_samples, np.random.default_rng(seed))
    if X.shape != (n_samples, n) or not np.array_equal(X, X2):
        fail("sample_initial must return (N, n) and be reproducible from the generator")
    lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
    if np.any(X < lo - 1e-9) or np.any(X > hi + 1e-9):
        fail("sample_initial leaves the workspace bounds")
    x0 = problem.initial_state(np.random.default_rng(seed))
    if np.shape(x0) != (n,) or not np.isfinite(x0).all():
        fail("initial_state must return a finite (n,) state")

    rng = np.random.default_rng(seed + 1)
    # states spread over the workspace (plus the initial samples) exercise every branch
    Xw = np.vstack([X, lo + (hi - lo) * rng.random((n_samples, n))])
    f = problem.drift(Xw)
    if f.shape != Xw.shape or not np.isfinite(f).all():
        fail("drift must return finite (N, n)")
    g = problem.input_matrix(Xw)
    if g.shape != (Xw.shape[0], n, m) or not np.isfinite(g).all():
        fail("input_matrix must return finite (N, n, m)")
    if problem.G is not None and not np.allclose(g, problem.G):
        fail("input_matrix disagrees with the constant G")
    Xc = problem.constrain(Xw)
    if Xc.shape != Xw.shape or not np.allclose(problem.constrain(Xc), Xc):
        fail("constrain must return (N, n) and be idempotent")
    u = 0.5 * (problem.u_low + problem.u_high)
    Xs = em_step(problem, Xc, u, problem.dt, np.random.default_rng(seed))
    if Xs.shape != Xc.shape or not np.isfinite(Xs).all():
        fail("an Euler-Maruyama step produced non-finite states")

    z = problem.measure(Xc, rng)
    if z.ndim != 2 or z.shape[0] != Xc.shape[0] or not np.isfinite(z).all():
        fail("measure must return finite (N, dz)")
    for i in range(0, Xc.shape[0], max(1, Xc.shape[0] // 16)):
        ll = problem.log_likelihood(z[i], Xc)
        if ll.shape != (Xc.shape[0],) or np.isnan(ll).any():
            fail("log_likelihood must return (N,) without NaN")
        if not np.isfinite(ll[i]):
            fail("a measurement has zero likelihood at the state that produced it")

    h = problem.barrier(Xc)
    dh = problem.barrier_grad(Xc)
    d2h = problem.barrier_hess(Xc)
    if h.shape != (Xc.shape[0],) or dh.shape != Xc.shape or d2h.shape != (Xc.shape[0], n, n):
        fail("barrier / barrier_grad / barrier_hess have wrong shapes")
    if not (np.isfinite(h).all() and np.isfinite(dh).all() and np.isfinite(d2h).all()):
        fail("barrier functions must be finite on the workspace")
    if not np.allclose(d2h, np.swapaxes(d2h, 1, 2), atol=1e-8):
        fail("barrier_hess must be symmetric")
    scale = float(np.max(hi - lo))
    step = 1e-5 * scale
    fd = _fd_grad(problem.barrier, Xc, step)
    fd2 = np.stack([_fd_grad(lambda Y, j=j: problem.barrier_grad(Y)[:, j], Xc, step)
                    for j in range(n)], axis=1)
    # compare where the finite difference is stable (smooth region): relative tolerance
    tol_g = 1e-4 * (1.0 + np.abs(dh).max(axis=1))
    ok_g = np.abs(fd - dh).max(axis=1) <= tol_g
    tol_h = 1e-3 * (1.0 + np.abs(d2h).reshape(len(Xc), -1).max(axis=1))
    ok_h = np.abs(fd2 - d2h).reshape(len(Xc), -1).max(axis=1) <= tol_h
    if ok_g.mean() < 0.98:
        fail(f"barrier_grad disagrees with finite differences on {100 * (1 - ok_g.mean()):.1f}% of states")
    if ok_h.mean() < 0.95:
        fail(f"barrier_hess disagrees with finite differences on {100 * (1 - ok_h.mean()):.1f}% of states")

    uns = problem.in_unsafe(Xc)
    if uns.dtype != bool or uns.shape != (Xc.shape[0],):
        fail("in_unsafe must return a (N,) bool array")
    if np.any(uns & (h >= 0)):
        fail("the barrier under-approximates the avoid set (h >= 0 at an unsafe state)")
    gm = problem.goal_margin(Xc)
    ig = problem.in_goal(Xc)
    if gm.shape != (Xc.shape[0],) or ig.dtype != bool:
        fail("goal_margin must be (N,) and in_goal a bool array")
    if np.any((gm > 1e-9) & ~ig):
        fail("goal_margin > 0 outside the goal set")
