"""Generative-model view of an environment for constrained tree search (Section "Baselines").

The MCTS baselines do not use the continuous-time SDE, the conformal goal set or the barrier;
they need a black-box simulator ``(s, a) -> (s', z, r, c, terminal)`` over a *discrete* action
set with a planning step ``dt`` (the paper compares dt = 1 and dt = 0.1), a discount gamma and
an expected-cost budget.  A `GenerativeModel` is that view: plain data (a kernel id, a float
parameter vector, the action table) plus numba kernels that act on one state at a time (the
tree search calls them inside compiled loops) and vectorised wrappers over particles.

Every problem has one: the *generic* model built from the problem's contract
(`beliefcert.planners.generic`: the simulator's Euler-Maruyama motion with the input held for
dt, ``measure`` / ``log_likelihood``, the unsafe set for the cost and the goal margin for the
reward; kernel id ``KIND_GENERIC``, whose kernels call back into Python).  A problem may declare
a compiled kernel instead (``planner_kernel()``, `beliefcert.planners.settings`); Lightdark and
Antenna do (``KIND_LIGHTDARK``, ``KIND_ANTENNA``), and the tests check that each agrees with the
generic model: the same transition, observation, reward and cost statistics.  The action set,
rewards, discount and budget come from the problem's `PlannerSettings` for both.

Transition (compiled kernels of the velocity environments, Lightdark and Antenna)
    ``s' = s + u_a dt + sigma sqrt(dt) w`` with the environment's own process noise: the SDE
    over one planning step in one exact Gaussian step (the generic model takes the
    simulator's fine steps; for these drift-free single integrators without walls the two
    have the same distribution).
Observation
    the environment's sensor evaluated at ``s'`` (one observation per planning step).
Reward (per planning step)
    ``r = -step_penalty - w_dist * dist(s', S_g)``: the paper's "negative distance to the goal
    set" plus the anchors' per-move penalty (-1 Lightdark, -10 Antenna).  Terminal rewards of
    the authors' scripts: the *stop* action ends the episode with +100 inside S_g and -100
    elsewhere; on Antenna reaching S_g also ends the episode with +100 ("goal reward").
Cost (per planning step), ``cost="indicator"`` (default)
    ``c = 1[s' in S_a]``.  The budgets of the comparison (0.5 Lightdark, 0 Antenna) are
    budgets on the expected discounted number of unsafe steps, so the indicator is the cost
    they were set for.  ``cost="depth"`` uses the penetration depth ``dist(s', complement of
    S_a)`` -- the "distance to the unsafe set" read the only way a cost can be read (a cost
    growing with the distance *from* S_a would reward entering it); it is zero outside S_a.

Adding an environment needs nothing here; a compiled kernel for it is one kernel branch and
its ``planner_kernel()``.  The tree algorithms never look at the environment.
"""
from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass

import numba
import numpy as np

from ..control.options import KERNELS  # noqa: F401  (the choices of the option kernel)
from ..errors import InvalidParameterError
from ..problem import rate_steps
from .generic import (GenericDynamics, cb_goal_dist, cb_in_goal, cb_loglik, cb_mean_next,
                      cb_observe, cb_propagate, cb_transition, session)
from .settings import (DeclaresPlannerKernel, PlannerKernel, PlannerSettings,
                       planner_settings)

# ----------------------------------------------------------------------------- layout
KIND_LIGHTDARK = 0   #: 1-D, z ~ N(x, (|x - light|/sqrt 2 + floor)^2), unsafe x >= light
KIND_ANTENNA = 1     #: 2-D, range sensor, wall with a corridor
KIND_TWO_PATH = 2    #: tiny constrained decision problem with a known optimum (tests, docs)
KIND_GENERIC = 3     #: any problem: callbacks into `GenericDynamics` (kernels get kind=None)

# common entries of the parameter vector P
I_DT, I_NOISE, I_RGOAL, I_RFAIL, I_STEP, I_WDIST, I_COST, I_STOP, I_GOALTERM = range(9)
I_ENV = 9            #: first kernel-specific entry (KIND_GENERIC: the live call's token)

COST_MODES = ("indicator", "depth")


@dataclass(frozen=True, eq=False)
class Transition:
    """Vectorised result of one generative step of N states."""

    X: np.ndarray          #: (N, n) next states
    z: np.ndarray          #: (N, dz) observations of the next states
    reward: np.ndarray     #: (N,)
    cost: np.ndarray       #: (N,)
    terminal: np.ndarray   #: (N,) bool


@dataclass(frozen=True, eq=False)
class GenerativeModel:
    """A discrete-action generative model with rewards, costs and a cost budget."""

    name: str
    kind: int                #: kernel id (KIND_*)
    params: np.ndarray       #: float parameter vector P read by the kernels
    actions: np.ndarray      #: (A, m) action table (velocities for the robot environments)
    n: int                   #: state dimension
    dz: int                  #: observation dimension
    dt: float                #: planning step [s]
    gamma: float             #: discount per planning step
    budget: float            #: expected discounted cost budget tau_0
    stop: int                #: index of the terminal "stop" action, -1 if none
    r_min: float             #: smallest one-step reward (for lambda_max)
    r_max: float             #: largest one-step reward
    cost: str = "indicator"
    default_leaf: dict | None = None   #: planner name -> leaf estimator (the anchors' choice)
    #: KIND_GENERIC: the problem's transition / observation / reward (`GenericDynamics`)
    dynamics: GenericDynamics | None = None
    settings: PlannerSettings | None = None   #: what the model was built from (None: tests)

    @property
    def n_actions(self) -> int:
        return int(self.actions.shape[0])

    @property
    def generic(self) -> bool:
        return self.kind == KIND_GENERIC

    @property
    def kernel_kind(self):
        """The ``kind`` argument of the compiled kernels: the kernel id, or None for the
        generic model.  Its callbacks sit in ``if kind is None`` branches that numba prunes at
        compile time from the integer-kind specialisations, so the compiled kernels carry no
        trace of them (and the generic specialisation none of the compiled branches)."""
        return None if self.kind == KIND_GENERIC else int(self.kind)

    def lambda_max(self, tau: float) -> float:
        """(R_max - R_min) / ((1 - gamma) tau); infinite when tau = 0."""
        if tau <= 0.0:
            return math.inf
        return (self.r_max - self.r_min) / ((1.0 - self.gamma) * tau)

    def kernel_params(self, rng: np.random.Generator):
        """Context manager giving the parameter vector one planning call passes to the compiled
        search: ``params`` itself, or for the generic model a copy that names the live call
        (whose callbacks draw from ``rng``, the call's generator)."""
        if self.kind == KIND_GENERIC:
            return session(self.dynamics, self.params, I_ENV, rng)
        return nullcontext(self.params)

    # ------------------------------------------------------------------ vectorised API
    def step(self, X: np.ndarray, a: int, rng: np.random.Generator) -> Transition:
        """One planning step of every row of X under action index ``a``."""
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        a = int(a)
        if not 0 <= a < self.n_actions:
            raise InvalidParameterError(f"action index {a} outside [0, {self.n_actions})")
        if self.kind == KIND_GENERIC:
            d = self.dynamics
            Xn = d.propagate(X, a, rng)
            r, c, t = d.transition(X, a, Xn)
            return Transition(Xn, d.observe(Xn, rng), r, c, t)
        N = X.shape[0]
        Xn, Z = np.empty_like(X), np.empty((N, self.dz))
        out = np.empty((N, 3))
        _batch_step(self.kind, self.params, self.actions, X, a, rng, Xn, Z, out)
        return Transition(Xn, Z, out[:, 0].copy(), out[:, 1].copy(), out[:, 2] > 0.5)

    def mean_next(self, X: np.ndarray, a: int) -> np.ndarray:
        """The noise-free next states (the greedy leaf heuristic's prediction)."""
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        if self.kind == KIND_GENERIC:
            return self.dynamics.mean_next(X, int(a))
        out = np.empty_like(X)
        for i in range(X.shape[0]):
            mean_next(self.kind, self.params, self.actions, X[i], int(a), out[i])
        return out

    def reward_cost(self, X: np.ndarray, a: int, Xn: np.ndarray):
        """(reward, cost, terminal) arrays of given transitions X --a--> Xn."""
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        Xn = np.ascontiguousarray(Xn, dtype=np.float64).reshape(-1, self.n)
        if self.kind == KIND_GENERIC:
            return self.dynamics.transition(X, int(a), Xn)
        out = [transition(self.kind, self.params, self.actions, X[i], int(a), Xn[i])
               for i in range(X.shape[0])]
        r, c, t = (np.array(v) for v in zip(*out)) if out else (np.empty(0),) * 3
        return r.astype(float), c.astype(float), t.astype(bool)

    def log_likelihood(self, z: np.ndarray, X: np.ndarray) -> np.ndarray:
        """log p(z | s') for every row of X (constants dropped)."""
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        z = np.ascontiguousarray(z, dtype=np.float64).reshape(self.dz)
        if self.kind == KIND_GENERIC:
            return self.dynamics.loglik(z, X)
        out = np.empty(X.shape[0])
        _batch_loglik(self.kind, self.params, z, X, out)
        return out

    def goal_distance(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        if self.kind == KIND_GENERIC:
            return self.dynamics.goal_dist(X)
        return np.array([goal_dist(self.kind, self.params, X[i]) for i in range(X.shape[0])])

    def in_goal(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        if self.kind == KIND_GENERIC:
            return self.dynamics.in_goal(X)
        return np.array([in_goal(self.kind, self.params, X[i]) for i in range(X.shape[0])],
                        dtype=bool)

    def state_cost(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, self.n)
        if self.kind == KIND_GENERIC:
            return self.dynamics.state_cost(X)
        return np.array([state_cost(self.kind, self.params, X[i]) for i in range(X.shape[0])])


# ----------------------------------------------------------------------------- kernels
@numba.njit(cache=True)
def goal_dist(kind, P, s):
    """Distance of s to the goal set (0 inside)."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode(d="float64"):
            d = cb_goal_dist(tok, s)
        return d
    if kind == KIND_LIGHTDARK:
        return max(0.0, abs(s[0]) - P[I_ENV + 2])
    if kind == KIND_ANTENNA:
        d = math.hypot(s[0] - P[I_ENV + 5], s[1] - P[I_ENV + 6])
        return max(0.0, d - P[I_ENV + 7])
    return 0.0


@numba.njit(cache=True)
def in_goal(kind, P, s):
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode(g="boolean"):
            g = cb_in_goal(tok, s)
        return g
    if kind == KIND_LIGHTDARK:
        return abs(s[0]) < P[I_ENV + 2]
    if kind == KIND_ANTENNA:
        return math.hypot(s[0] - P[I_ENV + 5], s[1] - P[I_ENV + 6]) < P[I_ENV + 7]
    return False


@numba.njit(cache=True)
def state_cost(kind, P, s):
    """Cost of being at s: indicator of S_a, or the penetration depth into S_a."""
    if kind == KIND_LIGHTDARK:
        depth = s[0] - P[I_ENV]                              # x - light
    elif kind == KIND_ANTENNA:
        depth = min(s[0] - P[I_ENV + 3], abs(s[1]) - P[I_ENV + 4])
    else:
        return P[I_ENV + 2] if s[0] == 1.0 else 0.0          # two-path: the risky state
    if depth < 0.0:
        return 0.0
    return 1.0 if P[I_COST] == 0.0 else depth


@numba.njit(cache=True)
def propagate(kind, P, U, s, a, rng, out):
    """s' for state s and action index a (writes ``out``); noise from ``rng``."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode():
            cb_propagate(tok, s, a, out)
        return
    if kind == KIND_TWO_PATH:
        if s[0] == 0.0:
            out[0] = 1.0 if a == 1 else 2.0
        else:
            out[0] = s[0]
        return
    stop = int(P[I_STOP])
    n = s.shape[0]
    if a == stop:
        for i in range(n):
            out[i] = s[i]
        return
    dt = P[I_DT]
    sd = P[I_NOISE] * math.sqrt(dt)
    for i in range(n):
        out[i] = s[i] + U[a, i] * dt + sd * rng.standard_normal()


@numba.njit(cache=True)
def mean_next(kind, P, U, s, a, out):
    """Noise-free s' (used by the greedy leaf heuristic)."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode():
            cb_mean_next(tok, s, a, out)
        return
    if kind == KIND_TWO_PATH:
        out[0] = (1.0 if a == 1 else 2.0) if s[0] == 0.0 else s[0]
        return
    dt = P[I_DT]
    for i in range(s.shape[0]):
        out[i] = s[i] + (0.0 if a == int(P[I_STOP]) else U[a, i] * dt)


@numba.njit(cache=True)
def transition(kind, P, U, s, a, sp):
    """(reward, cost, terminal) of the transition s --a--> sp."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode(r="float64", c="float64", t="boolean"):
            r, c, t = cb_transition(tok, s, a, sp)
        return r, c, t
    if kind == KIND_TWO_PATH:
        if s[0] == 0.0:
            return (P[I_ENV + 1] if a == 1 else P[I_ENV]), 0.0, False
        if s[0] == 1.0:
            return P[I_ENV + 1], P[I_ENV + 2], False
        return P[I_ENV], 0.0, False
    if a == int(P[I_STOP]):
        r = P[I_RGOAL] if in_goal(kind, P, s) else P[I_RFAIL]
        return r, state_cost(kind, P, s), True
    c = state_cost(kind, P, sp)
    if P[I_GOALTERM] != 0.0 and in_goal(kind, P, sp):
        return P[I_RGOAL], c, True
    return -P[I_STEP] - P[I_WDIST] * goal_dist(kind, P, sp), c, False


@numba.njit(cache=True)
def _obs_std(kind, P, sp):
    if kind == KIND_LIGHTDARK:
        return abs(sp[0] - P[I_ENV]) / math.sqrt(2.0) + P[I_ENV + 1]
    if kind == KIND_ANTENNA:
        return math.hypot(sp[0] - P[I_ENV], sp[1] - P[I_ENV + 1]) + P[I_ENV + 2]
    return P[I_ENV + 3]


@numba.njit(cache=True)
def _obs_mean(kind, P, sp):
    if kind == KIND_ANTENNA:
        return math.hypot(sp[0] - P[I_ENV], sp[1] - P[I_ENV + 1])
    return sp[0]


@numba.njit(cache=True)
def observe(kind, P, sp, rng, z):
    """Sample the observation of state sp into z."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode():
            cb_observe(tok, sp, z)
        return
    z[0] = _obs_mean(kind, P, sp) + _obs_std(kind, P, sp) * rng.standard_normal()


@numba.njit(cache=True)
def loglik(kind, P, z, sp):
    """log p(z | sp) up to a constant."""
    if kind is None:                    # the generic model (pruned when compiled for an int)
        tok = P[I_ENV]
        with numba.objmode(v="float64"):
            v = cb_loglik(tok, z, sp)
        return v
    sd = _obs_std(kind, P, sp)
    r = (z[0] - _obs_mean(kind, P, sp)) / sd
    return -0.5 * r * r - math.log(sd)


@numba.njit(cache=True)
def _batch_step(kind, P, U, X, a, rng, Xn, Z, out):
    for i in range(X.shape[0]):
        propagate(kind, P, U, X[i], a, rng, Xn[i])
        r, c, t = transition(kind, P, U, X[i], a, Xn[i])
        observe(kind, P, Xn[i], rng, Z[i])
        out[i, 0] = r
        out[i, 1] = c
        out[i, 2] = 1.0 if t else 0.0


@numba.njit(cache=True)
def _batch_loglik(kind, P, z, X, out):
    for i in range(X.shape[0]):
        out[i] = loglik(kind, P, z, X[i])


# ----------------------------------------------------------------------------- builders
def _common(dt, noise, r_goal, r_fail, step_penalty, w_dist, cost, stop, goal_terminal):
    return [dt, noise, r_goal, r_fail, step_penalty, w_dist, float(COST_MODES.index(cost)),
            float(stop), 1.0 if goal_terminal else 0.0]


def _measurement_width(problem) -> int:
    rng = np.random.default_rng(0)           # a private generator: no episode stream is touched
    z = np.asarray(problem.measure(problem.sample_initial(1, rng), rng), dtype=float)
    if z.ndim != 2 or z.shape[0] != 1:
        raise InvalidParameterError(f"{problem.name}: measure must return (N, dz), got {z.shape}")
    return int(z.shape[1])


def generative_model(problem, dt: float = 0.1, *, cost: str = "indicator", stop: bool = True,
                     gamma: float | None = None, budget: float | None = None,
                     kernel: str = "auto") -> GenerativeModel:
    """The tree-search view of any problem with planning step ``dt``.

    Built from the problem's `PlannerSettings` (declared by ``planner_settings()``, else the
    defaults) and its contract.  ``kernel``: ``"auto"`` uses the problem's compiled kernel when
    it declares one (``planner_kernel()``, `DeclaresPlannerKernel`), else the generic model;
    ``"generic"`` always the generic model (`beliefcert.planners.generic`); ``"compiled"``
    requires a declared kernel.  ``dt`` must be a whole multiple of the problem's fine step
    (the simulator holds the planner's input for dt seconds).  ``gamma`` and ``budget``
    override the settings' values.
    """
    if cost not in COST_MODES:
        raise InvalidParameterError(f"cost must be one of {COST_MODES}, got {cost!r}")
    if kernel not in KERNELS:
        raise InvalidParameterError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    dt = float(dt)
    rate_steps(dt, problem.dt, "planning dt")
    settings = planner_settings(problem)
    U = settings.action_table(problem)
    s = int(settings.stop) if (stop and settings.stop is not None) else -1
    r_min, r_max = settings.reward_bounds(problem, bool(stop))
    compiled = isinstance(problem, DeclaresPlannerKernel) and kernel != "generic"
    if kernel == "compiled" and not compiled:
        raise InvalidParameterError(
            f"{problem.name}: declares no compiled planner kernel (planner_kernel()); use "
            f"kernel='auto' or 'generic'")
    dyn = None
    if compiled:
        pk = problem.planner_kernel()
        if not isinstance(pk, PlannerKernel):
            raise InvalidParameterError(
                f"{problem.name}: planner_kernel() must return a PlannerKernel, got {pk!r}")
        kind, noise, extra = int(pk.kind), float(pk.noise), [float(v) for v in pk.params]
    else:
        kind, noise, extra = KIND_GENERIC, 0.0, [0.0]      # extra[0]: the live call's token
        dyn = GenericDynamics(problem, dt, settings, U, s, cost)
    P = _common(dt, noise, float(settings.r_goal), float(settings.r_fail),
                float(settings.step_penalty), float(settings.w_dist), cost, s,
                bool(settings.goal_terminal)) + extra
    model = GenerativeModel(
        name=problem.name, kind=kind, params=np.array(P), actions=U, n=int(problem.n),
        dz=_measurement_width(problem), dt=dt, gamma=float(settings.gamma),
        budget=float(settings.budget), stop=s, r_min=r_min, r_max=r_max, cost=cost,
        default_leaf=dict(settings.leaf), dynamics=dyn, settings=settings)
    return _with(model, gamma, budget)


def two_path_model(*, gamma: float = 0.9, budget: float = 0.0, r_safe: float = 0.5,
                   r_greedy: float = 1.0, risky_cost: float = 1.0,
                   obs_std: float = 0.1) -> GenerativeModel:
    """A two-action problem whose constrained optimum is known (used by the tests).

    State 0 is the start; action 1 ("greedy") leads to the risky state 1 that pays
    ``r_greedy`` and costs ``risky_cost`` per step forever after, action 0 ("safe") to state 2
    that pays ``r_safe`` and costs nothing.  Both actions act the same after the first step.
    With a budget below the discounted cost of the risky path the constrained optimum at the
    start is the safe action; with a large budget it is the greedy one.
    """
    P = _common(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, "indicator", -1, False)
    P += [r_safe, r_greedy, risky_cost, obs_std]
    return GenerativeModel(
        name="two-path", kind=KIND_TWO_PATH, params=np.array(P), actions=np.array([[0.0], [1.0]]),
        n=1, dz=1, dt=1.0, gamma=gamma, budget=budget, stop=-1,
        r_min=min(r_safe, r_greedy), r_max=max(r_safe, r_greedy),
        default_leaf={"cpomcpow": "zero", "cpft-dpw": "zero"})


def _with(model: GenerativeModel, gamma, budget) -> GenerativeModel:
    from dataclasses import replace

    changes = {}
    if gamma is not None:
        if not 0.0 < float(gamma) < 1.0:
            raise InvalidParameterError(f"gamma must lie in (0, 1), got {gamma!r}")
        changes["gamma"] = float(gamma)
    if budget is not None:
        if not float(budget) >= 0.0:
            raise InvalidParameterError(f"budget must be >= 0, got {budget!r}")
        changes["budget"] = float(budget)
    return replace(model, **changes) if changes else model
