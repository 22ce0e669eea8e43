"""The generic generative model: the tree-search view of any problem, from its contract.

For planning step ``dt`` (a whole multiple ``k`` of the problem's fine step) and action a:

Transition
    ``s' = `` the simulator's own motion with ``u_a`` held for ``dt``: ``k`` Euler-Maruyama
    steps of Eq. SDE at the fine step, the walls (``constrain``) after each
    (`beliefcert.closed_loop.hold_state`, i.e. `em_step`, the problem's ``fused_step`` where
    declared); the stop action leaves the state where it is.
Observation
    ``problem.measure(s')``, one per planning step; its likelihood ``problem.log_likelihood``.
Reward, cost, terminal
    as `PlannerSettings` says, with ``dist(s', S_g) = max(0, -goal_margin(s'))``, the cost the
    indicator ``in_unsafe(s')`` (or, for ``cost="depth"``, ``unsafe_depth(s')``).

`GenericDynamics` computes all of it vectorised over rows of states (`GenerativeModel.step`
on the generic model uses it directly).  The tree searches are compiled (numba) loops; for the
generic model they call back into `GenericDynamics` from their kernels (``numba.objmode``)
with one-row arrays, through a registry of live planning calls keyed by an integer token in
the parameter vector (`session`).  The noise of those callbacks comes from the planning
call's own generator (numba's and numpy's share its state), so a seed still fixes every
action.  This is slower than a compiled kernel by the cost of the Python calls (see `make
bench`: ``*_generic_queries_per_s`` beside the compiled ones); problems whose MCTS speed
matters declare one (`beliefcert.planners.settings.DeclaresPlannerKernel`).
"""
from __future__ import annotations

import itertools
import threading
from contextlib import contextmanager

import numpy as np

from ..closed_loop import hold_state
from ..problem import generic_step, rate_steps
from .settings import DeclaresUnsafeDepth, PlannerSettings


class GenericDynamics:
    """Vectorised transition / observation / reward of a problem at planning step ``dt``."""

    def __init__(self, problem, dt: float, settings: PlannerSettings, actions: np.ndarray,
                 stop: int, cost: str):
        self.problem = problem
        self.dt = float(dt)
        self.k = rate_steps(self.dt, problem.dt, "planning dt")
        self.settings = settings
        self.actions = actions
        self.stop = int(stop)
        self.cost = cost
        self.goal_terminal = bool(settings.goal_terminal)

    # ------------------------------------------------------------------ state functions
    def goal_dist(self, X: np.ndarray) -> np.ndarray:
        return np.maximum(0.0, -self.problem.goal_margin(X))

    def in_goal(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(self.problem.in_goal(X), dtype=bool)

    def state_cost(self, X: np.ndarray) -> np.ndarray:
        p = self.problem
        unsafe = np.asarray(p.in_unsafe(X), dtype=bool)
        if self.cost == "indicator":
            return unsafe.astype(float)
        if isinstance(p, DeclaresUnsafeDepth):
            depth = np.asarray(p.unsafe_depth(X), dtype=float)
        else:
            depth = np.maximum(0.0, -p.barrier(X))
        return np.where(unsafe, depth, 0.0)

    # ------------------------------------------------------------------ the model
    def propagate(self, X: np.ndarray, a: int, rng: np.random.Generator) -> np.ndarray:
        if a == self.stop:
            return X.copy()
        return hold_state(self.problem, X, self.actions[a], self.k, rng)

    def mean_next(self, X: np.ndarray, a: int) -> np.ndarray:
        """The noise-free s' (the greedy leaf heuristic)."""
        if a == self.stop:
            return X.copy()
        Z = np.zeros((X.shape[0], self.problem.sigma.shape[1]))
        for _ in range(self.k):
            X = generic_step(self.problem, X, self.actions[a], self.problem.dt, Z)
        return X

    def greedy_action(self, s: np.ndarray) -> int:
        """The greedy leaf policy at one state s (n,): stop inside S_g (if a stop exists), else
        the move whose noise-free next state lies closest to S_g (first of equals).  All moves
        at once: the rows of the noise-free fine steps carry one action each."""
        p = self.problem
        if self.stop >= 0 and bool(self.in_goal(s[None, :])[0]):
            return self.stop
        R = np.repeat(s[None, :], self.actions.shape[0], axis=0)
        for _ in range(self.k):
            effect = np.einsum("nij,nj->ni", p.input_matrix(R), self.actions)
            R = p.constrain(R + (p.drift(R) + effect) * p.dt)
        d = self.goal_dist(R)
        if self.stop >= 0:
            d[self.stop] = np.inf
        return int(np.argmin(d))

    def transition(self, X: np.ndarray, a: int, Xn: np.ndarray):
        """(reward, cost, terminal) arrays of the transitions X --a--> Xn."""
        s = self.settings
        N = X.shape[0]
        if a == self.stop:
            r = np.where(self.in_goal(X), float(s.r_goal), float(s.r_fail))
            return r, self.state_cost(X), np.ones(N, dtype=bool)
        c = self.state_cost(Xn)
        r = -float(s.step_penalty) - float(s.w_dist) * self.goal_dist(Xn)
        if self.goal_terminal:
            term = self.in_goal(Xn)
            r = np.where(term, float(s.r_goal), r)
        else:
            term = np.zeros(N, dtype=bool)
        return r, c, term

    def observe(self, Xn: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.asarray(self.problem.measure(Xn, rng), dtype=float)

    def loglik(self, z: np.ndarray, Xn: np.ndarray) -> np.ndarray:
        return np.asarray(self.problem.log_likelihood(z, Xn), dtype=float)


# ----------------------------------------------------------------------------- live calls
_LIVE: dict[int, tuple[GenericDynamics, np.random.Generator]] = {}
_TOKENS = itertools.count(1)
_LOCK = threading.Lock()


@contextmanager
def session(dyn: GenericDynamics, params: np.ndarray, slot: int, rng: np.random.Generator):
    """Register ``(dyn, rng)`` for the compiled kernels' callbacks; yields a copy of
    ``params`` whose entry ``slot`` holds the token.  Removed on exit."""
    with _LOCK:
        token = next(_TOKENS)
        _LIVE[token] = (dyn, rng)
    P = np.array(params, dtype=np.float64)
    P[slot] = float(token)
    try:
        yield P
    finally:
        with _LOCK:
            _LIVE.pop(token, None)


def _get(token: float):
    return _LIVE[int(token)]


# The callbacks of the compiled kernels (called inside ``numba.objmode``; one state per call).
def cb_propagate(token, s, a, out):
    dyn, rng = _get(token)
    out[:] = dyn.propagate(s[None, :], int(a), rng)[0]


def cb_mean_next(token, s, a, out):
    dyn, _ = _get(token)
    out[:] = dyn.mean_next(s[None, :], int(a))[0]


def cb_greedy(token, s):
    dyn, _ = _get(token)
    return dyn.greedy_action(s)


def cb_transition(token, s, a, sp):
    dyn, _ = _get(token)
    r, c, t = dyn.transition(s[None, :], int(a), sp[None, :])
    return float(r[0]), float(c[0]), bool(t[0])


def cb_observe(token, sp, z):
    dyn, rng = _get(token)
    z[:] = dyn.observe(sp[None, :], rng)[0]


def cb_loglik(token, z, sp):
    dyn, _ = _get(token)
    return float(dyn.loglik(z, sp[None, :])[0])


def cb_goal_dist(token, s):
    dyn, _ = _get(token)
    return float(dyn.goal_dist(s[None, :])[0])


def cb_in_goal(token, s):
    dyn, _ = _get(token)
    return bool(dyn.in_goal(s[None, :])[0])
