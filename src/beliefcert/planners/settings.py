"""What a problem declares for the MCTS baselines (all optional): settings and a compiled kernel.

The planners run on any `ReachAvoidProblem`.  Without declarations a problem gets
`PlannerSettings()` (the defaults below: its own BCLF inputs ``ig_actions`` as the action set,
no stop action, reward ``-1 - dist(s', S_g)`` per planning step, indicator cost, gamma 0.95,
budget 0, 1000 queries, depth 10) and the generic generative model built from its contract
(`beliefcert.planners.generic`).  A problem may declare, by structure (Protocols, never by
name):

* `DeclaresPlannerSettings` ``planner_settings() -> PlannerSettings``: its action set, rewards,
  discount, budget and the planners' default budgets (the paper's settings of Lightdark and
  Antenna are declared this way by those environments);
* `DeclaresUnsafeDepth` ``unsafe_depth(X) -> (N,)``: the penetration depth into the avoid set
  for ``cost="depth"`` (default ``max(0, -barrier(X))`` on the states ``in_unsafe``, zero
  elsewhere);
* `DeclaresPlannerKernel` ``planner_kernel() -> PlannerKernel``: a compiled fast path of the
  generative model (a kernel id of `beliefcert.planners.generative` and its parameter
  vector).  It must agree with the generic model in distribution (the tests compare them
  statistically, and their deterministic parts exactly); ``--opt generative=generic`` runs
  the generic model instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InvalidParameterError

PLANNERS = ("cpomcpow", "cpft-dpw")
LEAVES = ("zero", "true-cost", "heuristic", "random")


@dataclass(frozen=True)
class PlannerSettings:
    """The tree-search view of a problem (defaults: any problem).

    Reward per planning step ``-step_penalty - w_dist * dist(s', S_g)`` with
    ``dist = max(0, -goal_margin)`` (the distance for the shipped environments' discs and
    intervals); ``goal_terminal``: entering S_g ends the search path with ``r_goal``; the
    ``stop`` action (an index into ``actions``, or None) ends it with ``r_goal`` inside S_g and
    ``r_fail`` elsewhere.  ``queries``, ``depth`` (and ``n_particles``, the outer filter size
    the settings were made for; None = the problem's) are the planners' defaults; ``leaf``
    maps a planner name to its default leaf estimator."""

    actions: np.ndarray | None = None     #: (A, m) inputs; None: the problem's ig_actions
    stop: int | None = None               #: index of the terminal stop action, or None
    step_penalty: float = 1.0
    w_dist: float = 1.0
    r_goal: float = 100.0
    r_fail: float = -100.0
    goal_terminal: bool = False
    gamma: float = 0.95
    budget: float = 0.0
    queries: int = 1_000
    depth: int = 10
    n_particles: int | None = None
    leaf: dict = field(default_factory=lambda: {"cpomcpow": "zero", "cpft-dpw": "zero"})

    def __post_init__(self):
        def bad(what, value, rule):
            raise InvalidParameterError(f"PlannerSettings: {what} must be {rule}, got {value!r}")

        for name in ("step_penalty", "w_dist", "r_goal", "r_fail"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                bad(name, v, "a finite number")
        if not 0.0 < float(self.gamma) < 1.0:
            bad("gamma", self.gamma, "in (0, 1)")
        if not float(self.budget) >= 0.0:
            bad("budget", self.budget, ">= 0")
        if int(self.queries) < 1 or int(self.depth) < 1:
            bad("queries and depth", (self.queries, self.depth), ">= 1")
        if self.n_particles is not None and int(self.n_particles) < 1:
            bad("n_particles", self.n_particles, ">= 1 or None")
        if set(self.leaf) - set(PLANNERS) or set(self.leaf.values()) - set(LEAVES):
            bad("leaf", self.leaf, f"a dict {{planner: leaf}} over {PLANNERS} and {LEAVES}")

    def action_table(self, problem) -> np.ndarray:
        """The (A, m) action table for ``problem`` (checked: finite, m columns, a valid stop)."""
        U = np.array(problem.ig_actions if self.actions is None else self.actions, dtype=float)
        if U.ndim != 2 or U.shape[1] != problem.m or U.shape[0] < 1 or not np.isfinite(U).all():
            raise InvalidParameterError(
                f"{problem.name}: planner actions must be a finite (A, m={problem.m}) array, "
                f"got shape {U.shape}")
        if self.stop is not None and not 0 <= int(self.stop) < U.shape[0]:
            raise InvalidParameterError(
                f"{problem.name}: planner stop index {self.stop} outside [0, {U.shape[0]})")
        return U

    def reward_bounds(self, problem, stop: bool) -> tuple[float, float]:
        """(R_min, R_max) of one planning step (for lambda_max): the distance to S_g is bounded
        by the diagonal of the workspace box over ``loc_dims``."""
        ext = [float(problem.bounds[d, 1] - problem.bounds[d, 0]) for d in problem.loc_dims]
        width = math.hypot(*ext)
        has_stop = stop and self.stop is not None
        r_min = min(self.r_fail if has_stop else -self.step_penalty,
                    -self.step_penalty - self.w_dist * width)
        r_max = self.r_goal if (has_stop or self.goal_terminal) else 0.0
        return float(r_min), float(r_max)


@dataclass(frozen=True)
class PlannerKernel:
    """A compiled generative model: kernel id (``beliefcert.planners.generative.KIND_*``),
    the process-noise standard deviation its transition uses and the kernel's own parameters
    (appended to the common parameter vector, in the order the kernel reads them)."""

    kind: int
    noise: float
    params: tuple


@runtime_checkable
class DeclaresPlannerSettings(Protocol):
    def planner_settings(self) -> PlannerSettings: ...


@runtime_checkable
class DeclaresUnsafeDepth(Protocol):
    def unsafe_depth(self, X: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class DeclaresPlannerKernel(Protocol):
    def planner_kernel(self) -> PlannerKernel: ...


def planner_settings(problem) -> PlannerSettings:
    """The problem's declared `PlannerSettings`, else the defaults."""
    if isinstance(problem, DeclaresPlannerSettings):
        s = problem.planner_settings()
        if not isinstance(s, PlannerSettings):
            raise InvalidParameterError(
                f"{problem.name}: planner_settings() must return a PlannerSettings, got {s!r}")
        return s
    return PlannerSettings()
