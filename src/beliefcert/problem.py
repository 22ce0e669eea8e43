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

The contract
------------
Required (a problem without them fails `check_problem`, naming what is missing):

* the attributes and methods of `ReachAvoidProblem` (listed by `protocol_members`);
* the reference controller's gains, by structure (`reference_law`; the simulator calls the
  reference at every IG period for every controller): ``ref_gain`` for a single integrator
  (n == m, `SingleIntegratorReference`), ``kp`` and ``kd`` for a double integrator (n == 2m,
  positions then velocities, `DoubleIntegratorReference`); finite numbers >= 0.  Other
  structures have no reference law and are refused.

Optional tuning attributes (`OPTIONAL_ATTRIBUTES`, read with a default; checked where present):
``cbf_gamma`` (BCBF alpha_3(h) = gamma h, a number in (0, 1e12] or a callable; default 10),
``ig_hysteresis`` (BCLF relocalisation margin >= 0 or inf; default 0), ``roughening`` (jitter
of the belief's particles after each resampling, in units of the optimal kernel bandwidth,
`beliefcert.resampling.roughen`; a finite number >= 0, default 0: off), ``bclf_model`` (name of
the shipped BCLF checkpoint; default the problem's name), ``dz`` (measurement width; default
measured from ``measure``; must agree with it).

Optional fast paths (`FAST_PATHS`; used by the library when present; each is checked by
`check_problem` against the generic path to `FAST_TOL` = 1e-10, relative to 1 + the row's
largest magnitude, on the initial samples, random workspace states and, for the step, states
on the workspace's faces, at four inputs and two step sizes):

* `FusedStep` ``fused_step(X, u, dt, Z)``: against `generic_step` with the same normals Z
  (Euler-Maruyama step of Eq. SDE, then ``constrain``);
* `BarrierAll` ``barrier_all(X) -> (h, grad, hess)``: against ``barrier``, ``barrier_grad``,
  ``barrier_hess``;
* `BarrierWithTrace` ``barrier_with_trace(X) -> (h, grad, tr(sigma sigma^T hess))``: against
  ``barrier``, ``barrier_grad`` and the trace of ``barrier_hess``;
* `DriftMatrix` ``drift_matrix() -> F (n, n)``: a linear drift, against ``drift(X) = X F^T``;
* `MeasureBatch` ``measure_batch(X, rngs) -> (B, dz)``: one measurement of each of B states,
  row b from its own generator ``rngs[b]``, against ``measure(X[b:b+1], rngs[b])`` on copies of
  the same generators (the batched training environment measures B episodes at once);
* `LogLikelihoodBatch` ``log_likelihood_batch(Z, X) -> (B, N)``: the log-likelihoods of B
  beliefs X (B, N, n) of their own measurements Z (B, dz), against ``log_likelihood(Z[b],
  X[b])`` belief by belief;
* `BarrierGeometry` ``barrier_geometry() -> beliefcert.geometry.Node``: the barrier as a tree
  of geometry primitives, compiled into one kernel (`beliefcert.geometry_kernel`); its
  compiled value, gradient, trace and Hessian against the tree's numpy evaluation, and the
  problem's ``barrier`` / ``barrier_grad`` against the tree, also next to ``h = 0`` and next
  to every smooth min / max switch of the tree (`beliefcert.geometry.critical_points`).

Everything else per environment (training config, planner settings and compiled planner
kernels, plot decorations) is declared by the problem too, through the optional members of
`beliefcert.spec`, the one module that resolves them; no tool reads an environment's own
fields (``light``, ``antenna_x``, ...) or branches on its name.

`check_problem` also tests the barrier's over-approximation densely next to the boundary of
the true avoid set (bisection on ``in_unsafe`` along safe-unsafe segments, then probe points
1e-1 .. 1e-9 of the workspace inside it; `_check_over_approximation`), and that every
overridable numeric field of a dataclass problem holds the value it is built with (an
``__init__`` field that ``__post_init__`` recomputes would silently drop an override; declare
it `derived`).  `with_overrides` refuses such an ignored override too.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from . import validate
from .normals import standard_normal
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


# --------------------------------------------------------------------------- the rest of the contract
class SingleIntegratorReference(Protocol):
    """What the reference controller needs on a single integrator (n == m, G = I)."""

    ref_gain: float          #: u_ref = ref_gain (goal_center - mean[loc_dims]), saturated


class DoubleIntegratorReference(Protocol):
    """What the reference controller needs on a double integrator (n == 2m: positions, then
    velocities)."""

    kp: float                #: u_ref = kp (goal_center - mean_p) - kd mean_v, saturated
    kd: float


def reference_law(problem) -> tuple[str, tuple[str, ...]]:
    """``(law in words, the gain attributes it reads)`` of `beliefcert.control.reference_input`
    for this problem's structure; `ProblemDefinitionError` where no law applies.

    The simulator calls the reference at every IG period, for every controller, so a problem
    without its law's gains cannot be simulated at all: they are part of the required contract."""
    n, m = problem.n, problem.m
    if n == m:
        return ("the single-integrator reference law u = ref_gain (goal_center - mean) (n == m)",
                ("ref_gain",))
    if n == 2 * m:
        return ("the double-integrator reference law u = kp (goal_center - mean_p) - kd mean_v "
                "(n == 2m)", ("kp", "kd"))
    raise ProblemDefinitionError(
        f"{getattr(problem, 'name', problem)}: the reference controller has a law for single "
        f"integrators (n == m, gain ref_gain) and double integrators (n == 2m, gains kp, kd) "
        f"only; got n={n}, m={m}")


@runtime_checkable
class FusedStep(Protocol):
    """Optional fast path: the Euler-Maruyama step and the walls in one (compiled) pass.

    ``fused_step(X, u, dt, Z)`` must equal `generic_step` ``(problem, X, u, dt, Z)``
    (drift, input, ``sqrt(dt) Z sigma^T``, then ``constrain``) for the same standard normals
    ``Z`` (N, q); `em_step` uses it when present.  `check_problem` compares the two to 1e-10."""

    def fused_step(self, X: np.ndarray, u: np.ndarray, dt: float, Z: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class BarrierAll(Protocol):
    """Optional fast path: ``barrier_all(X) -> (h (N,), grad (N, n), hess (N, n, n))`` in one
    pass, equal to ``(barrier(X), barrier_grad(X), barrier_hess(X))``; the BCBF filter uses
    it when present (checked to 1e-10)."""

    def barrier_all(self, X: np.ndarray) -> tuple: ...


@runtime_checkable
class BarrierWithTrace(Protocol):
    """Optional fast path: ``barrier_with_trace(X) -> (h (N,), grad (N, n), T (N,))`` with
    ``T = tr(sigma sigma^T hess h)``, all the stochastic RCBF rows need (Def. RCBF), without
    the (N, n, n) Hessian; preferred by the BCBF filter over `BarrierAll` (checked to 1e-10
    against ``barrier``, ``barrier_grad`` and the trace of ``barrier_hess``)."""

    def barrier_with_trace(self, X: np.ndarray) -> tuple: ...


@runtime_checkable
class BarrierGeometry(Protocol):
    """Optional: ``barrier_geometry() -> beliefcert.geometry.Node``, the barrier declared as a
    tree of the library's geometry primitives.  The BCBF filter then uses the tree's compiled
    kernel (h, grad h, tr(sigma sigma^T hess h) in one pass, `beliefcert.geometry_kernel`)
    where the problem has no ``barrier_with_trace`` of its own (`GeometricBarrier` derives all
    barrier methods from it).  Checked: the compiled kernels against the tree's numpy
    evaluation, and ``barrier`` / ``barrier_grad`` against the tree, to 1e-10 on random states,
    next to ``h = 0`` and next to every smooth min / max switch (`geometry.critical_points`)."""

    def barrier_geometry(self) -> Any: ...


@runtime_checkable
class DriftMatrix(Protocol):
    """Optional: ``drift_matrix() -> F (n, n)``, a linear drift ``drift(X) == X @ F.T``.  The
    BCBF rows kernel then computes ``f(x_i)`` inline for each particle instead of calling
    ``drift`` on all of them (`beliefcert.control.barrier`; entries that are zero are skipped,
    so ``f_j = x_k F_jk`` for a single non-zero entry is the drift's own copy, bit for bit).
    Checked against ``drift`` to `FAST_TOL`."""

    def drift_matrix(self) -> np.ndarray: ...


@runtime_checkable
class MeasureBatch(Protocol):
    """Optional fast path: ``measure_batch(X, rngs) -> (B, dz)``, one measurement of each of
    the B states X (B, n), row b drawn from its own generator ``rngs[b]`` with the numbers of
    ``measure(X[b:b+1], rngs[b])[0]``.  `beliefcert.learning.vec_env.BatchedBeliefEnv` (B
    training episodes, each with its own stream) uses it in place of B one-row calls of
    ``measure``; `check_problem` compares the two on copies of the same generators."""

    def measure_batch(self, X: np.ndarray, rngs: list) -> np.ndarray: ...


@runtime_checkable
class LogLikelihoodBatch(Protocol):
    """Optional fast path: ``log_likelihood_batch(Z, X) -> (B, N)``, row b the log-likelihood
    ``log_likelihood(Z[b], X[b])`` of belief b's particles X[b] (X is (B, N, n)) of its own
    measurement Z[b] (Z is (B, dz)).  `beliefcert.learning.vec_env.BatchedBeliefEnv` weighs
    all its beliefs with it in one call (elementwise numpy on the stacked particles gives the
    per-belief numbers bit for bit; checked against the per-belief calls)."""

    def log_likelihood_batch(self, Z: np.ndarray, X: np.ndarray) -> np.ndarray: ...


#: the optional fast paths: attribute -> the Protocol that declares it
FAST_PATHS: dict[str, type] = {
    "fused_step": FusedStep,
    "barrier_all": BarrierAll,
    "barrier_with_trace": BarrierWithTrace,
    "barrier_geometry": BarrierGeometry,
    "drift_matrix": DriftMatrix,
    "measure_batch": MeasureBatch,
    "log_likelihood_batch": LogLikelihoodBatch,
}

def fast_path(problem, name: str):
    """The problem's optional fast path ``name`` (a key of `FAST_PATHS`) as a bound callable,
    or None where it declares none; the one place the library looks for one.  A declared
    member that is not callable raises `ProblemDefinitionError` (``barrier_all = None``
    counts as not declared)."""
    if name not in FAST_PATHS:
        raise InvalidParameterError(f"unknown fast path {name!r}; the fast paths are {list(FAST_PATHS)}")
    fn = getattr(problem, name, None)
    if fn is None:
        return None
    if not callable(fn):
        raise ProblemDefinitionError(
            f"{getattr(problem, 'name', type(problem).__name__)}: {name} must be a method "
            f"({FAST_PATHS[name].__name__}), got {fn!r}")
    return fn


def marked_tree_trace(problem):
    """The `beliefcert.geometry_kernel.CompiledField` of ``problem.barrier_geometry()`` where
    the problem's ``barrier_with_trace`` is marked `beliefcert.geometry.tree_trace` (it
    returns exactly that field's ``with_trace``) on its class, not replaced on the instance,
    and the problem is a frozen dataclass (the tree cannot change); else None.  The BCBF
    filter then embeds the tree's code in its rows kernel (`beliefcert.control.barrier`)."""
    if fast_path(problem, "barrier_geometry") is None or fast_path(problem, "barrier_with_trace") is None:
        return None
    from .geometry_kernel import _frozen, compiled_for

    method = getattr(type(problem), "barrier_with_trace", None)
    if (getattr(method, "compiled_tree_trace", False) is True and _frozen(problem)
            and "barrier_with_trace" not in getattr(problem, "__dict__", {})):
        return compiled_for(problem)
    return None


#: the BCBF's class-K function alpha_3(h) = DEFAULT_GAMMA h where a problem declares no
#: ``cbf_gamma`` (resolved by `beliefcert.spec.cbf_gamma`; `beliefcert.control.barrier`)
DEFAULT_GAMMA = 10.0

#: optional tuning attributes the library reads with a default: name -> (default, meaning)
OPTIONAL_ATTRIBUTES: dict[str, tuple[Any, str]] = {
    "cbf_gamma": (DEFAULT_GAMMA, "BCBF class-K function alpha_3(h) = cbf_gamma h: a number > 0 "
                                 "(at most 1e12) or a callable alpha_3; default DEFAULT_GAMMA"),
    "ig_hysteresis": (0.0, "BCLF relocalisation margin of RelocalizationGate (>= 0, inf: never "
                           "relocalise); default 0"),
    "departure_slack": (math.inf, "horizon-aware information gathering of the BCLF controllers "
                                  "(control.lyapunov.DepartureRule): seconds >= 0 of slack beyond "
                                  "the reference's travel time; default inf: off"),
    "roughening": (0.0, "particle-filter roughening after each resampling, in units of the "
                        "optimal kernel bandwidth (resampling.roughen; finite >= 0); default 0: off"),
    "bclf_model": (None, "name of the shipped BCLF checkpoint this problem uses; default the "
                         "problem's name"),
    "dz": (None, "measurement dimension; default: the width of measure() on one initial "
                 "sample (the check requires the two to agree)"),
}

def missing_members(obj, proto: type | None = None) -> list[str]:
    """The members of `protocol_members` (of ``proto``, default `ReachAvoidProblem`) that
    ``obj`` lacks, in declaration order."""
    return [m for m in protocol_members(proto or ReachAvoidProblem) if not hasattr(obj, m)]


def protocol_members(proto: type = ReachAvoidProblem) -> list[str]:
    """The attributes and methods a `ReachAvoidProblem` must have, in declaration order.

    Computed from the Protocol class itself (its annotations and its function attributes,
    base protocols included) rather than ``__protocol_attrs__``, which Python 3.11 lacks."""
    out: list[str] = []
    for klass in reversed(proto.__mro__):
        if klass is object or klass is Protocol or not getattr(klass, "_is_protocol", False):
            continue
        for name in list(klass.__dict__.get("__annotations__", {})) + [
                k for k, v in klass.__dict__.items() if callable(v) and not k.startswith("_")]:
            if name not in out:
                out.append(name)
    return out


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
    fused = fast_path(problem, "fused_step")
    Z = standard_normal(rng, (X.shape[0], sig.shape[1]))     # numpy's numbers, compiled
    Xn = fused(X, u, dt, Z) if fused is not None else generic_step(problem, X, u, dt, Z)
    return per_particle(problem, "fused_step" if fused is not None else "constrain", Xn, X.shape)


def per_particle(problem, member: str, value, shape: tuple):
    """``value``, what ``problem.<member>`` returned for a set of particles, if it has the
    shape the library reads it as: (N,) for ``barrier`` and ``log_likelihood`` (one number
    per particle), (N, n) for ``constrain`` / ``fused_step`` (the particles).  Otherwise
    `ProblemDefinitionError` naming the member and both shapes: a user's problem can pass
    `check_problem` on its sample states and still return, on a run's states, an (N, 1)
    barrier (which failed deep in the filter with a traceback) or N - 1 likelihoods (which
    silently dropped a particle at every update).  A shape check per call (~0.1 us)."""
    got = getattr(value, "shape", None)
    if got != shape:
        what = f"shape {got}" if got is not None else type(value).__name__
        raise ProblemDefinitionError(
            f"{getattr(problem, 'name', type(problem).__name__)}.{member} must return an array "
            f"of shape {shape} for {shape[0]} particles, got {what}")
    return value


def generic_step(problem: ReachAvoidProblem, X: np.ndarray, u: np.ndarray, dt: float,
                 Z: np.ndarray) -> np.ndarray:
    """The generic Euler-Maruyama step of `em_step` with given standard normals ``Z`` (N, q):
    ``constrain(X + (f(X) + g(X) u) dt + Z (sqrt(dt) sigma)^T)``.  What a `FusedStep` fast
    path must reproduce (`check_problem` compares them)."""
    noise = Z @ (problem.sigma.T * math.sqrt(dt))
    Xn = X + (problem.drift(X) + input_effect(problem, X, u)) * dt + noise
    return problem.constrain(Xn)


def clip_input(problem: ReachAvoidProblem, u) -> np.ndarray:
    """Clip an input to the box [u_low, u_high]."""
    return np.clip(np.asarray(u, dtype=float).reshape(problem.m), problem.u_low, problem.u_high)


# --------------------------------------------------------------------------- declared parameters
#: sanity bound on the magnitude of every real problem parameter: keeps squares of states and
#: products of gains far from float overflow (1e9 m, 1e9 s, ...); a larger value is refused
MAX_MAGNITUDE = 1e9
#: the most fine steps an episode may have (horizon / dt): the simulator stores the true path
MAX_STEPS = 10_000_000
#: the most particles a problem may ask for by default (a sanity bound, 8 GB per coordinate)
MAX_PARTICLES = 100_000_000
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


@dataclass(frozen=True)
class Param:
    """The documented valid values of one problem field (kept in the dataclass field's metadata).

    ``kind``: ``"real"`` (a finite float in [lo, hi], open ends as flagged, ``|v| <=``
    `MAX_MAGNITUDE`; ``inf_ok`` also admits +inf, ``nan_ok`` admits NaN as a documented
    sentinel), ``"int"``, ``"text"`` (matching ``pattern`` or one of ``choices``),
    ``"array"`` (finite, of ``shape`` whose entries may name the dimensions ``"n"``, ``"m"``,
    ``"L"`` = len(loc_dims)), ``"fixed"`` (structural: part of the environment's definition,
    an override must equal the class's value), ``"derived"`` (computed in ``__post_init__``
    from the primary fields ``source``; not an ``__init__`` argument, overrides are refused
    naming ``source``), ``"identity"`` (the environment's name: set on construction, not by an
    override).
    """

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    nan_ok: bool = False
    inf_ok: bool = False
    shape: tuple = ()
    source: tuple = ()
    choices: tuple | None = None
    pattern: str | None = None

    def describe(self) -> str:
        """The valid values in words (what `beliefcert list` and the error messages show)."""
        if self.kind == "derived":
            return f"derived from {', '.join(self.source)} (set those instead)"
        if self.kind == "fixed":
            return "fixed by the environment"
        if self.kind == "text":
            return ("one of " + ", ".join(self.choices)) if self.choices else "a name [A-Za-z0-9_.+-]"
        if self.kind == "array":
            return f"finite array of shape ({', '.join(map(str, self.shape))})"
        if self.kind == "identity":
            return "the environment's name (set on construction)"
        what = "an integer" if self.kind == "int" else "a finite number"
        text = validate._range_text(self.lo, self.hi, self.lo_open, self.hi_open, what)
        if self.kind == "real" and self.hi is None:
            text += f" (|v| <= {MAX_MAGNITUDE:g})"
        if self.inf_ok:
            text += " or inf"
        if self.nan_ok:
            text += " or nan"
        return text


def real_param(default: float, lo: float | None = None, hi: float | None = None, *,
               lo_open: bool = False, hi_open: bool = False, nan_ok: bool = False,
               inf_ok: bool = False):
    """A real problem parameter with its documented range (a dataclass ``field``)."""
    return field(default=default, metadata={"param": Param(
        "real", lo, hi, lo_open, hi_open, nan_ok=nan_ok, inf_ok=inf_ok)})


def positive(default: float, hi: float | None = None):
    """A real parameter > 0."""
    return real_param(default, 0.0, hi, lo_open=True)


def nonnegative(default: float, hi: float | None = None, *, inf_ok: bool = False):
    """A real parameter >= 0."""
    return real_param(default, 0.0, hi, inf_ok=inf_ok)


def probability(default: float, *, closed_low: bool = False):
    """A risk or probability in (0, 1) (or [0, 1) with ``closed_low``)."""
    return real_param(default, 0.0, 1.0, lo_open=not closed_low, hi_open=True)


def int_param(default: int, lo: int | None = None, hi: int | None = None):
    """An integer parameter in [lo, hi]."""
    return field(default=default, metadata={"param": Param("int", lo, hi)})


def text_param(default: str, choices: tuple | None = None):
    """A string parameter: one of ``choices``, or a plain name (letters, digits, ``_.+-``)."""
    return field(default=default, metadata={"param": Param("text", choices=choices)})


def identity(default: str):
    """The environment's name: a plain name given on construction, refused as an override
    (it selects the shipped BCLF checkpoint and the planners' settings)."""
    return field(default=default, metadata={"param": Param("identity")})


def fixed(default):
    """A structural constant of the environment (its dimensions n, m, the localisation
    coordinates): the dynamics are written for this value, so no other value is accepted."""
    return field(default=default, metadata={"param": Param("fixed")})


def array_param(factory, shape: tuple):
    """An overridable finite array field of the given shape (entries "n", "m", "L" resolve
    to the dimensions and len(loc_dims))."""
    return field(default_factory=factory, metadata={"param": Param("array", shape=tuple(shape))})


def derived(factory, *source: str):
    """A field computed in ``__post_init__`` from the primary fields ``source``.

    It is not an ``__init__`` argument (so `dataclasses.replace` recomputes it from the new
    primary values) and `with_overrides` refuses it, naming ``source``."""
    return field(default_factory=factory, init=False,
                 metadata={"param": Param("derived", source=tuple(source))})


def parameter_table(problem) -> dict[str, Param]:
    """Field name -> `Param` of a dataclass problem (fields without a declaration omitted)."""
    if not is_dataclass(problem):
        return {}
    return {f.name: f.metadata["param"] for f in fields(problem) if "param" in f.metadata}


def describe_parameters(problem) -> list[tuple[str, Any, str]]:
    """``(field, current value, valid values in words)`` for every declared field, in order
    (the documentation of a problem's parameters, generated from the declarations)."""
    return [(k, getattr(problem, k), spec.describe()) for k, spec in parameter_table(problem).items()]


def _dims(problem, shape: tuple) -> tuple:
    env = {"n": int(problem.n), "m": int(problem.m), "L": len(problem.loc_dims)}
    return tuple(env[s] if isinstance(s, str) else int(s) for s in shape)


def clean_value(problem, key: str, spec: Param, value):
    """``value`` converted to the field's type and checked against ``spec`` (else
    `InvalidParameterError` naming the environment, the field, the value and the range)."""
    label = f"{problem.name}: {key}"
    kind = spec.kind
    if kind == "real":
        if spec.nan_ok or spec.inf_ok:
            try:
                f = float(value) if not isinstance(value, bool) else None
            except (TypeError, ValueError):
                f = None
            if f is not None and ((spec.nan_ok and math.isnan(f)) or (spec.inf_ok and f == math.inf)):
                return f
        try:
            v = validate.real(label, value, lo=spec.lo, hi=spec.hi, lo_open=spec.lo_open,
                              hi_open=spec.hi_open)
        except InvalidParameterError:
            if not (spec.inf_ok or spec.nan_ok):
                raise
            raise InvalidParameterError(f"{label} must be {spec.describe()}, got {value!r}") from None
        if abs(v) > MAX_MAGNITUDE:
            raise InvalidParameterError(
                f"{label} must be {spec.describe()} with |{key}| <= {MAX_MAGNITUDE:g}, got {value!r}")
        return v
    if kind == "int":
        return validate.integer(label, value, lo=spec.lo, hi=spec.hi)
    if kind in ("text", "identity"):
        if not isinstance(value, str):
            raise InvalidParameterError(f"{label} must be {spec.describe()}, got {value!r}")
        v = value.strip()
        if spec.choices is not None:
            if v not in spec.choices:
                raise InvalidParameterError(f"{label} must be {spec.describe()}, got {value!r}")
        elif not _NAME_RE.fullmatch(v):
            raise InvalidParameterError(
                f"{label} must be a name of letters, digits and _.+- (at most 64), got {value!r}")
        return v
    if kind == "array":
        a = validate.finite_array(label, value, _dims(problem, spec.shape))
        if np.abs(a).max(initial=0.0) > MAX_MAGNITUDE:
            raise InvalidParameterError(f"{label} entries must satisfy |v| <= {MAX_MAGNITUDE:g}, got {value!r}")
        a = np.array(a, dtype=float)
        a.setflags(write=False)
        return a
    return value


def init_parameters(problem) -> None:
    """Check (and normalise) every declared field of a dataclass problem; its ``__post_init__``
    calls this first, so that direct construction (``Antenna(speed=nan)``) is checked too.

    Real and integer fields are converted (``"0.5"`` -> 0.5; a valid float or int keeps its
    exact value), fixed fields must equal the class's value.  The class then derives its
    derived fields and calls `finish_parameters`."""
    for f in fields(problem):
        spec = f.metadata.get("param")
        if spec is None or spec.kind == "derived":
            continue
        value = getattr(problem, f.name)
        if spec.kind == "fixed":
            if not _same(value, f.default):
                raise InvalidParameterError(
                    f"{problem.name}: {f.name} is fixed by the environment at {f.default!r}, got {value!r}")
            continue
        clean = clean_value(problem, f.name, spec, value)
        if clean is not value:
            object.__setattr__(problem, f.name, clean)


def finish_parameters(problem, relations: Callable[[], None] | None = None) -> None:
    """After ``__post_init__`` derived its fields: the class's cross-field rules, then the
    common ones of `validate_parameters`."""
    if relations is not None:
        relations()
    validate_parameters(problem)


def _same(a, b) -> bool:
    return type(a) is type(b) and isinstance(a, (int, str, tuple)) and a == b


def require(problem, ok: bool, field_name: str, value, rule: str) -> None:
    """Raise `InvalidParameterError` naming the environment and field unless ``ok``."""
    if not ok:
        raise InvalidParameterError(f"{problem.name}: {field_name} must be {rule}, got {value!r}")


# --------------------------------------------------------------------------- overrides
def with_overrides(problem: Any, **overrides: Any):
    """A copy of a dataclass problem with validated field overrides.

    Unknown field names raise `InvalidParameterError` listing the valid ones.  Declared fields
    (`Param` in the field metadata) are converted and checked against their documented range
    (`clean_value`); derived fields are refused naming the primary fields to set instead;
    fixed fields (dimensions, localisation coordinates) and the name are refused unless
    unchanged.  Undeclared fields of a user's dataclass are converted to the current value's
    type and must be finite.  The copy is built by `dataclasses.replace`, so its
    ``__post_init__`` re-derives the derived fields and checks the cross-field rules; then
    `validate_parameters` runs on it.
    """
    if not overrides:
        return problem
    if not is_dataclass(problem):
        raise InvalidParameterError("overrides need a dataclass problem")
    name = getattr(problem, "name", type(problem).__name__)
    table = parameter_table(problem)
    settable = {f.name: f for f in fields(problem)
                if f.init and table.get(f.name, Param("real")).kind not in ("derived", "identity")}
    clean = {}
    for key, value in overrides.items():
        spec = table.get(key)
        if spec is not None and spec.kind == "derived":
            raise InvalidParameterError(
                f"{name}: {key} is derived from {', '.join(spec.source)} and cannot be overridden "
                f"(got {_short(value)}); set {' / '.join(spec.source)} instead")
        if key == "name" and (spec is None or spec.kind != "identity") \
                and value == getattr(problem, "name", None):
            continue                         # the name it has: no change
        if key == "name" or (spec is not None and spec.kind == "identity"):
            # a user's dataclass declares no identity field; its name is its identity too
            raise InvalidParameterError(
                f"{name}: the name is the environment's identity (it selects the shipped BCLF and "
                f"the planners' settings) and cannot be overridden (got {value!r}); construct the "
                f"class with name=... or register() a new environment instead")
        if key not in settable:
            raise InvalidParameterError(
                f"{name}: unknown parameter {key!r}; valid: {', '.join(sorted(settable))}")
        cur = getattr(problem, key)
        if spec is not None and spec.kind == "fixed":
            if not _override_equal(cur, value):
                raise InvalidParameterError(
                    f"{name}: {key} is fixed by the environment at {cur!r} and cannot be "
                    f"overridden (got {value!r})")
            continue
        if spec is not None:
            clean[key] = clean_value(problem, key, spec, value)
        else:
            clean[key] = _legacy_value(name, key, cur, value)
    new = replace(problem, **clean)
    for key, value in clean.items():
        if not _holds(getattr(new, key), value):
            raise InvalidParameterError(
                f"{name}: the override {key} = {_short(value)} is ignored (the problem holds "
                f"{_short(getattr(new, key))}: its __post_init__ recomputes {key}); the class "
                f"must declare {key} derived(...) from its sources, or honour the value")
    validate_parameters(new)
    return new


def _holds(held, value) -> bool:
    """Whether a rebuilt problem's field ``held`` is the override ``value`` it was built with."""
    if isinstance(value, str) or isinstance(held, str):
        return held == value
    try:
        a, b = np.asarray(held, dtype=float), np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return held == value
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-12, atol=0.0, equal_nan=True))


def _short(value) -> str:
    """A one-line repr of an override value for messages (arrays as lists, at most 80 chars)."""
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value).replace("\n", " ")
    return text if len(text) <= 80 else text[:77] + "..."


def _override_equal(cur, value) -> bool:
    if isinstance(cur, tuple):
        try:
            return tuple(int(v) for v in value) == cur
        except (TypeError, ValueError):
            return False
    try:
        return validate.integer("value", value) == cur if isinstance(cur, int) else value == cur
    except InvalidParameterError:
        return False


def _legacy_value(name: str, key: str, cur, value):
    """An override of an undeclared field (a user's dataclass problem): the current type."""
    label = f"{name}: {key}"
    try:
        if isinstance(cur, bool):
            if not isinstance(value, (bool, np.bool_, int, str)):
                raise ValueError
            if isinstance(value, str):
                v = value.strip().lower()
                if v not in ("0", "1", "true", "false"):
                    raise ValueError
                return v in ("1", "true")
            return bool(value)
        if isinstance(cur, int):
            return validate.integer(label, value)
        if isinstance(cur, float):
            return validate.real(label, value)
        if isinstance(cur, np.ndarray):
            return validate.finite_array(label, value, cur.shape)
        if isinstance(cur, str) and not isinstance(value, str):
            raise ValueError
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidParameterError):
            raise
        raise InvalidParameterError(
            f"{label} needs a value like {cur!r}, got {value!r}") from exc
    return value


def validate_parameters(problem: ReachAvoidProblem) -> None:
    """The cross-field rules every problem obeys; raises `InvalidParameterError`.

    dt, meas_period, ig_period, horizon and eps finite and > 0; meas_period and ig_period
    whole multiples of dt; at most `MAX_STEPS` fine steps per episode; delta_l and
    delta_a_bar in (0, 1); n_particles an integer with N >= (1 - delta)/delta for both risks
    (Lemma 1, else no conformal statement is finite) and <= `MAX_PARTICLES`; u_low <= u_high
    of shape (m,); bounds (n, 2) with lower < upper; goal_center of shape (len(loc_dims),);
    loc_dims distinct coordinates in range(n); ig_actions (K, m) inside the input box; every
    array finite.
    """
    from .conformal import min_samples

    name = getattr(problem, "name", type(problem).__name__)
    check_name(name)

    def label(attr: str) -> str:
        return f"{name}: {attr}"

    def bad(msg: str) -> None:
        raise InvalidParameterError(f"{name}: {msg}")

    n = validate.integer(label("n"), problem.n, lo=1)
    m = validate.integer(label("m"), problem.m, lo=1)
    for attr in ("dt", "meas_period", "ig_period", "horizon", "eps"):
        validate.real(label(attr), getattr(problem, attr), lo=0.0, lo_open=True)
    if problem.meas_period < problem.dt - 1e-12:
        bad(f"meas_period ({problem.meas_period}) must be >= dt ({problem.dt})")
    rate_steps(problem.meas_period, problem.dt, f"{name}: meas_period")
    rate_steps(problem.ig_period, problem.dt, f"{name}: ig_period")
    if problem.horizon / problem.dt > MAX_STEPS:
        bad(f"horizon / dt = {problem.horizon / problem.dt:.3g} fine steps; at most {MAX_STEPS} "
            f"are allowed (horizon {problem.horizon!r}, dt {problem.dt!r})")
    for attr in ("delta_l", "delta_a_bar"):
        validate.real(label(attr), getattr(problem, attr), lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    need = max(min_samples(problem.delta_l), min_samples(problem.delta_a_bar))
    validate.integer(label("n_particles") + f" (Lemma 1 with delta_l={problem.delta_l:g}, "
                     f"delta_a_bar={problem.delta_a_bar:g})", problem.n_particles,
                     lo=need, hi=MAX_PARTICLES)
    lo = validate.finite_array(label("u_low"), problem.u_low)
    hi = validate.finite_array(label("u_high"), problem.u_high)
    if lo.shape != (m,) or hi.shape != (m,):
        bad(f"u_low and u_high must have shape ({m},), got {lo.shape} and {hi.shape}")
    if np.any(lo > hi):
        bad(f"u_low must be <= u_high, got {lo.tolist()} and {hi.tolist()}")
    b = validate.finite_array(label("bounds"), problem.bounds)
    if b.shape != (n, 2) or not np.all(b[:, 0] < b[:, 1]):
        bad(f"bounds must be (n, 2) = ({n}, 2) with lower < upper, got {b.tolist()}")
    loc = tuple(problem.loc_dims)
    if (len(loc) < 1 or len(set(loc)) != len(loc)
            or not all(isinstance(d, (int, np.integer)) and 0 <= d < n for d in loc)):
        bad(f"loc_dims must be distinct coordinates in range({n}), got {problem.loc_dims!r}")
    gc = validate.finite_array(label("goal_center"), problem.goal_center)
    if gc.shape != (len(loc),):
        bad(f"goal_center must have shape ({len(loc)},) (one entry per loc_dim), got {gc.shape}")
    acts = validate.finite_array(label("ig_actions"), problem.ig_actions)
    if acts.ndim != 2 or acts.shape[0] < 1 or acts.shape[1] != m:
        bad(f"ig_actions must have shape (K, {m}) with K >= 1, got {acts.shape}")
    if np.any(acts < lo - 1e-9) or np.any(acts > hi + 1e-9):
        bad("ig_actions must lie inside the input box [u_low, u_high]")


def check_name(name) -> str:
    """A problem's ``name`` is a plain name (`_NAME_RE`: letters, digits, ``_.+-``, at most
    64, not starting with a dot); returns it or raises `InvalidParameterError`.

    The name becomes part of file paths (the default checkpoint ``models/<name>.pt``, the run
    folder ``runs/train-<name>-s<seed>``), so a name such as ``../../x`` would write outside
    them; registered names obey the same rule (`beliefcert.spec.EnvSpec`)."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise InvalidParameterError(
            f"a problem's name must be a name of letters, digits and _.+- (at most 64, "
            f"starting with a letter or digit; it names the problem's files, models/<name>.pt "
            f"and runs/train-<name>-s<seed>), got {name!r}")
    return name


def rate_steps(period: float, dt: float, what: str) -> int:
    """Number of fine steps in a period; the period must be a whole multiple of dt."""
    if not (math.isfinite(period) and math.isfinite(dt) and period > 0 and dt > 0):
        raise InvalidParameterError(f"{what} ({period}) and dt ({dt}) must be finite and > 0")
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


# --------------------------------------------------------------------------- contract checks
#: agreement required between a fast path and the generic path: |fast - generic| <= FAST_TOL
#: (1 + the row's largest |generic| entry), i.e. absolute near 0 and relative for large values
FAST_TOL = 1e-10


def _agree(fast, ref) -> tuple[bool, float, int]:
    """(all rows agree to `FAST_TOL`, worst relative error, index of the worst row).  Equal
    entries agree, infinities included (a log-likelihood of -inf); the scale of a row is its
    largest finite magnitude, so an infinity elsewhere in the row hides no error."""
    fast = np.asarray(fast, dtype=float)
    ref = np.asarray(ref, dtype=float)
    if fast.shape != ref.shape:
        return False, math.inf, -1
    N = ref.shape[0]
    with np.errstate(invalid="ignore"):
        err = np.where(fast == ref, 0.0, np.abs(fast - ref)).reshape(N, -1).max(axis=1, initial=0.0)
    finite = np.where(np.isfinite(ref), np.abs(ref), 0.0)
    scale = 1.0 + finite.reshape(N, -1).max(axis=1, initial=0.0)
    rel = np.where(np.isnan(err), math.inf, err / scale)
    worst = int(np.argmax(rel)) if N else -1
    return bool(np.all(rel <= FAST_TOL)), float(rel[worst]) if N else 0.0, worst


def _check_reference(problem, fail) -> None:
    """The reference law's gains exist and are finite numbers >= 0 (see `reference_law`)."""
    try:
        law, gains = reference_law(problem)
    except ProblemDefinitionError as exc:
        fail(str(exc).split(": ", 1)[-1])
    missing = [g for g in gains if not hasattr(problem, g)]
    if missing:
        fail(f"missing the reference gain{'s' if len(missing) > 1 else ''} {', '.join(missing)}: "
             f"{law} reads {', '.join(gains)}, which this problem does not define")
    for g in gains:
        value = getattr(problem, g)
        ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
        if not ok or not math.isfinite(float(value)) or float(value) < 0:
            fail(f"the reference gain {g} must be a finite number >= 0 ({law}), got {value!r}")


def _check_optional_attributes(problem, fail, dz_measured: int) -> None:
    """The optional declarations (`OPTIONAL_ATTRIBUTES`, `beliefcert.spec`: tuning fields,
    training config, plot decorations, planner settings), where present, are valid: each is
    resolved the way the library resolves it, so the check and the use cannot disagree."""
    from . import spec
    from .planners.settings import planner_settings

    for what in (spec.cbf_gamma, spec.relocalization_margin, spec.departure_slack,
                 spec.roughening, spec.bclf_model,
                 spec.train_config,
                 spec.map_decorations, planner_settings):
        try:
            what(problem)
        except (ProblemDefinitionError, InvalidParameterError) as e:
            fail(str(e).split(": ", 1)[-1] if str(e).startswith(f"{problem.name}: ") else str(e))
    try:
        dz = spec.declared_dz(problem)
    except ProblemDefinitionError:
        dz = -1                              # not a positive integer: reported below
    if dz is not None and dz != dz_measured:
        fail(f"dz = {problem.dz!r} disagrees with measure(), which returns {dz_measured} entries "
             f"per state")


def _check_fast_paths(problem, fail, X: np.ndarray, rng: np.random.Generator) -> None:
    """Every optional fast path the problem has agrees with the generic path on ``X``."""
    declared = {}
    for attr in FAST_PATHS:
        try:
            declared[attr] = fast_path(problem, attr) is not None
        except ProblemDefinitionError as e:
            fail(str(e).split(": ", 1)[-1])
    n = problem.n
    N = X.shape[0]
    if declared["fused_step"]:
        lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
        # the states plus copies pushed onto a face of the workspace box, where walls act
        F = X.copy()
        j = rng.integers(n, size=N)
        F[np.arange(N), j] = np.where(rng.random(N) < 0.5, lo[j], hi[j])
        S = np.vstack([X, problem.constrain(F)])
        ul, uh = np.asarray(problem.u_low, float), np.asarray(problem.u_high, float)
        inputs = [ul, uh, 0.5 * (ul + uh), ul + (uh - ul) * rng.random(problem.m)]
        for dt in (problem.dt, problem.meas_period):
            for u in inputs:
                Z = rng.standard_normal((S.shape[0], problem.sigma.shape[1]))
                ref = generic_step(problem, S, u, dt, Z)
                fast = problem.fused_step(S.copy(), u.copy(), dt, Z.copy())
                ok, worst, i = _agree(fast, ref)
                if not ok:
                    fail(f"fused_step disagrees with the generic Euler-Maruyama step + constrain "
                         f"(relative error {worst:.3g} > {FAST_TOL:g} at x = {S[i].tolist()}, "
                         f"u = {u.tolist()}, dt = {dt:g})")
    if declared["drift_matrix"]:
        F = np.asarray(problem.drift_matrix(), dtype=float)
        if F.shape != (n, n) or not np.isfinite(F).all():
            fail(f"drift_matrix() must return a finite (n, n) = ({n}, {n}) matrix, got shape {F.shape}")
        ok, worst, i = _agree(X @ F.T, problem.drift(X))
        if not ok:
            fail(f"drift_matrix() disagrees with drift (X F^T vs drift(X): relative error "
                 f"{worst:.3g} > {FAST_TOL:g} at x = {X[i].tolist() if i >= 0 else '?'})")
    if declared["measure_batch"] or declared["log_likelihood_batch"]:
        _check_batched_measurement(problem, fail, X, rng, declared)
    h = problem.barrier(X)
    dh = problem.barrier_grad(X)
    needs_hess = declared["barrier_all"] or declared["barrier_with_trace"]
    d2h = problem.barrier_hess(X) if needs_hess else None
    if declared["barrier_all"]:
        out = problem.barrier_all(X)
        if not isinstance(out, tuple) and not hasattr(out, "__iter__"):
            fail("barrier_all must return (h, grad, hess)")
        out = tuple(out)
        if len(out) != 3:
            fail(f"barrier_all must return (h, grad, hess), got {len(out)} entries")
        for what, fast, ref in zip(("h", "grad", "hess"), out, (h, dh, d2h)):
            ok, worst, i = _agree(fast, ref)
            if not ok:
                fail(f"barrier_all's {what} disagrees with barrier / barrier_grad / barrier_hess "
                     f"(relative error {worst:.3g} > {FAST_TOL:g} at x = {X[i].tolist() if i >= 0 else '?'})")
    if declared["barrier_with_trace"]:
        out = tuple(problem.barrier_with_trace(X))
        if len(out) != 3:
            fail(f"barrier_with_trace must return (h, grad, trace), got {len(out)} entries")
        S = problem.sigma @ problem.sigma.T
        trace = np.einsum("ij,nji->n", S, d2h)
        for what, fast, ref in zip(("h", "grad", "tr(sigma sigma^T hess)"), out, (h, dh, trace)):
            ok, worst, i = _agree(fast, ref)
            if not ok:
                fail(f"barrier_with_trace's {what} disagrees with the generic path (barrier, "
                     f"barrier_grad, tr(sigma sigma^T barrier_hess)) (relative error {worst:.3g} "
                     f"> {FAST_TOL:g} at x = {X[i].tolist() if i >= 0 else '?'})")


def _check_batched_measurement(problem, fail, X: np.ndarray, rng: np.random.Generator,
                               declared: dict) -> None:
    """``measure_batch`` against ``measure`` row by row (each row's generator copied before
    either draws) and ``log_likelihood_batch`` against ``log_likelihood`` belief by belief, on
    4 beliefs drawn from the states ``X`` and measurements of 4 of them."""
    import copy

    B = min(4, X.shape[0])
    M = max(1, X.shape[0] // B)
    beliefs = np.stack([X[rng.permutation(X.shape[0])[:M]] for _ in range(B)])
    states = X[:B]
    seeds = [int(s) for s in rng.integers(0, 2**32, B)]
    rngs = [np.random.default_rng(s) for s in seeds]
    Z = np.stack([np.asarray(problem.measure(states[b:b + 1], copy.deepcopy(g))[0], dtype=float)
                  .ravel() for b, g in enumerate(rngs)])
    if declared["measure_batch"]:
        fast = np.asarray(problem.measure_batch(states.copy(), [copy.deepcopy(g) for g in rngs]))
        ok, worst, i = _agree(fast.reshape(Z.shape) if fast.size == Z.size else fast, Z)
        if not ok:
            fail(f"measure_batch disagrees with measure row by row on the same generators "
                 f"(shape {fast.shape}, expected {Z.shape}; relative error {worst:.3g} > "
                 f"{FAST_TOL:g} at x = {states[i].tolist() if i >= 0 else '?'})")
    if declared["log_likelihood_batch"]:
        ref = np.stack([np.asarray(problem.log_likelihood(Z[b], beliefs[b]), dtype=float)
                        for b in range(B)])
        fast = np.asarray(problem.log_likelihood_batch(Z.copy(), beliefs.copy()))
        ok, worst, i = _agree(fast, ref)
        if not ok:
            fail(f"log_likelihood_batch disagrees with log_likelihood belief by belief (shape "
                 f"{fast.shape}, expected {ref.shape}; relative error {worst:.3g} > "
                 f"{FAST_TOL:g} for the measurement z = {Z[i].tolist() if i >= 0 else '?'})")


def _check_geometry(problem, fail, X: np.ndarray, rng: np.random.Generator, n_pairs: int) -> None:
    """A declared ``barrier_geometry()``: its compiled kernels agree with its numpy evaluation
    (value, gradient, tr(sigma sigma^T hess), Hessian), and the problem's ``barrier`` and
    ``barrier_grad`` are that tree, on ``X`` plus `geometry.critical_points` (next to h = 0 and
    to every smooth min / max switch, displaced by 1e-1 .. 1e-9 of the workspace)."""
    fn = fast_path(problem, "barrier_geometry")
    if fn is None:
        return
    from . import geometry as geo

    expr = fn()
    if not isinstance(expr, geo.Node):
        fail(f"barrier_geometry() must return a beliefcert.geometry.Node, got {type(expr).__name__}")
    if expr.dim != problem.n:
        fail(f"barrier_geometry() is a field of {expr.dim} coordinates, the state has n = {problem.n}")
    lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
    scale = float(np.max(hi - lo))
    pts = np.vstack([X, geo.critical_points(expr, X, rng, n_pairs, 0.1 * scale)])
    ref = expr.field(pts)
    sigma = np.asarray(problem.sigma, dtype=float)
    cf = geo.compile_field(expr, sigma)
    h, g, T = cf.with_trace(pts)
    trace = np.einsum("ij,nji->n", sigma @ sigma.T, ref.hess)
    checks = [("value", cf.value(pts), ref.h), ("h", h, ref.h), ("grad", g, ref.grad),
              ("tr(sigma sigma^T hess)", T, trace), ("hess", cf.all(pts).hess, ref.hess)]
    for what, fast, want in checks:
        ok, worst, i = _agree(fast, want)
        if not ok:
            fail(f"the compiled kernel of barrier_geometry() disagrees with its numpy evaluation in "
                 f"the {what} (relative error {worst:.3g} > {FAST_TOL:g} at x = "
                 f"{pts[i].tolist() if i >= 0 else '?'}); please report this as a bug")
    for what, mine, want in (("barrier", problem.barrier(pts), ref.h),
                             ("barrier_grad", problem.barrier_grad(pts), ref.grad)):
        ok, worst, i = _agree(mine, want)
        if not ok:
            fail(f"{what} is not the declared barrier_geometry() (relative error {worst:.3g} > "
                 f"{FAST_TOL:g} at x = {pts[i].tolist() if i >= 0 else '?'})")


#: depths (fractions of the workspace's largest side) of the fixed shell ladder just inside
#: the true avoid set, 1e-1 down to 1e-9
_SHELL_LADDER = 10.0 ** -np.arange(1, 10)


def _check_over_approximation(problem, fail, pool: np.ndarray, rng: np.random.Generator,
                              n_pairs: int) -> None:
    """The true avoid set lies in ``{h < 0}``, tested densely next to its boundary.

    ``n_pairs`` segments join a safe and an unsafe state of ``pool`` (chosen at random);
    bisection (40 halvings) on ``in_unsafe`` finds a crossing of the boundary of the true avoid
    set on each; then points at depths ``d`` past the crossing, on the unsafe side, are tested:
    a fixed ladder ``d = scale 10^-k``, k = 1..9 (scale: the workspace's largest side), plus as
    many depths drawn log-uniformly from the same range.  Every point the problem calls unsafe
    must have ``h < 0``.  A barrier that misses a shell of width ``w`` next to the boundary
    (e.g. a disc barrier of radius 0.45 for an avoid disc of 0.5: w = 0.05) fails at every
    crossing whose segment meets the boundary at an angle theta with a ladder depth below
    ``w cos(theta)``, i.e. on all but tangential segments, whatever the seed: the check can pass
    it only if ``pool`` holds no unsafe state (an avoid set far smaller than the workspace)."""
    uns = problem.in_unsafe(pool)
    U, S = pool[uns], pool[~uns]
    if len(U) == 0 or len(S) == 0:
        return
    a = S[rng.integers(len(S), size=n_pairs)]
    b = U[rng.integers(len(U), size=n_pairs)]
    lo_t, hi_t = np.zeros(n_pairs), np.ones(n_pairs)
    d = b - a
    for _ in range(40):
        mid = 0.5 * (lo_t + hi_t)
        inside = problem.in_unsafe(a + mid[:, None] * d)
        hi_t = np.where(inside, mid, hi_t)
        lo_t = np.where(inside, lo_t, mid)
    length = np.linalg.norm(d, axis=1)
    scale = float(np.max(problem.bounds[:, 1] - problem.bounds[:, 0]))
    depths = np.concatenate([_SHELL_LADDER, 10.0 ** rng.uniform(-9, -1, len(_SHELL_LADDER))]) * scale
    t = hi_t[:, None] + depths[None, :] / np.maximum(length, 1e-300)[:, None]   # (pairs, depths)
    keep = t <= 1.0
    pts = (a[:, None, :] + t[:, :, None] * d[:, None, :])[keep]
    pts = np.vstack([pts, b])
    pts = pts[problem.in_unsafe(pts)]
    if len(pts) == 0:
        return
    h = problem.barrier(pts)
    bad = h >= 0
    if bad.any():
        i = int(np.argmax(np.where(bad, h, -np.inf)))
        fail(f"the barrier under-approximates the avoid set: h = {h[i]:.3g} >= 0 at the unsafe "
             f"state {pts[i].tolist()} (just inside the boundary of in_unsafe; {int(bad.sum())} "
             f"of {len(pts)} near-boundary unsafe states have h >= 0)")


def _check_overrides_reflected(problem, fail) -> None:
    """Every overridable numeric field of a dataclass problem holds the value it is built with.

    A field that ``__post_init__`` recomputes while it stays an ``__init__`` argument would
    silently drop an override (`with_overrides` builds the copy with `dataclasses.replace`);
    such a field must be declared `derived` (refused, naming its sources) or honoured.  Each
    field is rebuilt with a small change (+-1e-3 relative, +-1 for integers); a change the
    problem refuses (`InvalidParameterError`: out of range, cross-field rule) is skipped."""
    if not is_dataclass(problem) or isinstance(problem, type):
        return
    table = parameter_table(problem)
    for f in fields(problem):
        spec = table.get(f.name)
        if not f.init or (spec is not None and spec.kind in ("derived", "identity", "fixed", "text")):
            continue
        cur = getattr(problem, f.name)
        if isinstance(cur, (bool, np.bool_, str)) or cur is None:
            continue
        if isinstance(cur, (int, np.integer)):
            candidates = [int(cur) + 1, int(cur) - 1]
        elif isinstance(cur, (float, np.floating)):
            if not math.isfinite(float(cur)):
                continue
            step = 1e-3 * max(1.0, abs(float(cur)))
            candidates = [float(cur) + step, float(cur) - step]
        elif isinstance(cur, np.ndarray) and cur.dtype.kind == "f" and np.isfinite(cur).all():
            step = 1e-3 * np.maximum(1.0, np.abs(cur))
            candidates = [cur + step, cur - step]
        else:
            continue
        for value in candidates:
            try:
                new = replace(problem, **{f.name: value})
            except (InvalidParameterError, ProblemDefinitionError, ValueError, TypeError):
                continue
            held = getattr(new, f.name)
            if not np.allclose(np.asarray(held, dtype=float), np.asarray(value, dtype=float),
                               rtol=1e-12, atol=0.0):
                fail(f"an override of {f.name} is ignored: built with {f.name} = {_short(value)}, "
                     f"the problem holds {_short(held)} (__post_init__ recomputes it); declare it "
                     f"derived(..., sources) so that overrides are refused, or honour the value")
            break


def check_problem(problem: ReachAvoidProblem, *, n_samples: int = 256, seed: int = 0) -> None:
    """Conformance check every registered problem must pass (raises `ProblemDefinitionError`).

    Checks: the protocol is satisfied (missing members named); the reference law for the
    problem's structure exists and its gains (``ref_gain``, or ``kp`` and ``kd``) are present,
    finite and >= 0; the cross-field parameter rules (`validate_parameters`); shapes and dtypes
    of every function; finiteness; the initial sampler stays in the workspace and is
    reproducible from the seed; the gradient and Hessian of the barrier agree with central
    finite differences (away from kinks); the true avoid set is inside ``{h < 0}`` at random
    states and densely next to its boundary (`_check_over_approximation`: the barrier may
    over-approximate the avoid set, never under-approximate it); ``goal_margin > 0`` implies
    ``in_goal``; measurements have finite log-likelihood at the state that produced them;
    ``constrain`` is idempotent; the optional attributes (`OPTIONAL_ATTRIBUTES`) are valid
    where present; every optional fast path (`FAST_PATHS`) agrees with the generic path to
    `FAST_TOL` on random workspace states, the initial samples and states on the workspace's
    faces; a declared ``barrier_geometry()`` compiles to kernels that agree with its numpy
    evaluation and is the problem's barrier, also next to h = 0 and to every smooth min / max
    switch (`_check_geometry`); every overridable numeric field of a dataclass problem holds
    the value it is built with (`_check_overrides_reflected`).  Random states come from ``seed``; ``n_samples``
    sets their number (and the number of boundary segments).

    A member that raises (a user's ``sample_initial`` that fails, a ``sigma`` that is a list
    and has no ``ndim``) fails the check too: `ProblemDefinitionError` naming the exception
    and where it was raised (`_raised_in`), not the exception itself.
    """
    from .errors import BeliefCertError

    try:
        _conformance(problem, n_samples, seed)
    except BeliefCertError:
        raise
    except Exception as exc:
        raise ProblemDefinitionError(
            f"{getattr(problem, 'name', problem)}: the conformance check stopped on "
            f"{type(exc).__name__}: {exc} ({_raised_in(exc)})") from exc


def _raised_in(exc: BaseException) -> str:
    """Where ``exc`` was raised: the innermost frame outside numpy and the standard library
    (the problem's own code if it raised there, else the check that called it)."""
    import os
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    skip = (os.path.dirname(np.__file__), os.path.dirname(os.__file__))
    own = [f for f in frames if not f.filename.startswith(skip)] or frames
    if not own:
        return "no traceback"
    f = own[-1]
    return f"raised in {f.name}, {os.path.basename(f.filename)}:{f.lineno}"


def _conformance(problem, n_samples: int, seed: int) -> None:
    """The checks of `check_problem` (which turns an exception of a member into a failure)."""
    def fail(msg: str) -> None:
        raise ProblemDefinitionError(f"{getattr(problem, 'name', problem)}: {msg}")

    missing = [a for a in protocol_members() if not hasattr(problem, a)]
    if missing or not isinstance(problem, ReachAvoidProblem):
        fail(f"does not satisfy ReachAvoidProblem (missing: {', '.join(missing) or '(none)'})")
    _check_reference(problem, fail)
    try:
        validate_parameters(problem)
    except InvalidParameterError as exc:    # its messages mostly start with the name already
        text = str(exc)
        if text.startswith(f"{getattr(problem, 'name', problem)}: "):
            raise ProblemDefinitionError(text) from None
        fail(text)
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
    _check_optional_attributes(problem, fail, int(z.shape[1]))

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
    rng_b = np.random.default_rng([seed, 2])
    pool = np.vstack([Xw, lo + (hi - lo) * rng_b.random((4 * n_samples, n))])
    _check_over_approximation(problem, fail, pool, rng_b, n_samples)
    gm = problem.goal_margin(Xc)
    ig = problem.in_goal(Xc)
    if gm.shape != (Xc.shape[0],) or ig.dtype != bool:
        fail("goal_margin must be (N,) and in_goal a bool array")
    if np.any((gm > 1e-9) & ~ig):
        fail("goal_margin > 0 outside the goal set")
    _check_fast_paths(problem, fail, Xc, np.random.default_rng([seed, 3]))
    _check_geometry(problem, fail, Xc, np.random.default_rng([seed, 4]), n_samples)
    _check_overrides_reflected(problem, fail)
